# Ablation: no NKP: flatten the ROI with nothing holding the rest of the image
# Overlay on a recipe: python -m mirage_gsd fit --config configs/dav2_large_gsd.yaml --config configs/ablations/no_nkp.yaml
model:
  loss:
    class_path: mirage_gsd.gsd.losses.GSDLoss
    init_args:
      mode: gsd
      weights:
        curvature: 1.0
        plane: 0.4
        bg_depth: 0.0
        bg_curvature: 0.0
        seam: 0.0
        edge: 0.0
        guard: 0.0
        gate: 0.1
        anchor: 1.0
