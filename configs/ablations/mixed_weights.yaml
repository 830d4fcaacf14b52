# Ablation: mixed loss weights: HKR and NKP emphasis swapped around the paper's defaults
# Overlay on a recipe: python -m mirage_gsd fit --config configs/dav2_large_gsd.yaml --config configs/ablations/mixed_weights.yaml
model:
  loss:
    class_path: mirage_gsd.gsd.losses.GSDLoss
    init_args:
      mode: gsd
      weights:
        curvature: 0.5
        plane: 0.8
        bg_depth: 0.5
        bg_curvature: 1.0
        seam: 0.5
        edge: 0.4
        guard: 0.6
        gate: 0.1
        anchor: 1.0
