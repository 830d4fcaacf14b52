# Ablation: uniform loss weights: a1..a7 all 1.0
# Overlay on a recipe: python -m mirage_gsd fit --config configs/dav2_large_gsd.yaml --config configs/ablations/uniform_weights.yaml
model:
  loss:
    class_path: mirage_gsd.gsd.losses.GSDLoss
    init_args:
      mode: gsd
      weights:
        curvature: 1.0
        plane: 1.0
        bg_depth: 1.0
        bg_curvature: 1.0
        seam: 1.0
        edge: 1.0
        guard: 1.0
        gate: 0.1
        anchor: 1.0
