# Ablation: no HKR: only the preservation terms (the student should stay the teacher)
# Overlay on a recipe: python -m mirage_gsd fit --config configs/dav2_large_gsd.yaml --config configs/ablations/no_hkr.yaml
model:
  loss:
    class_path: mirage_gsd.gsd.losses.GSDLoss
    init_args:
      mode: gsd
      weights:
        curvature: 0.0
        plane: 0.0
        bg_depth: 1.0
        bg_curvature: 0.5
        seam: 0.3
        edge: 0.8
        guard: 0.3
        gate: 0.0
        anchor: 0.0
