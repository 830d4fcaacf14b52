# Ablation: Simple L1: L1 inside the ROI to one plane fitted on the whole ring, nothing else
# Overlay on a recipe: python -m mirage_gsd fit --config configs/dav2_large_gsd.yaml --config configs/ablations/simple_l1.yaml
model:
  loss:
    class_path: mirage_gsd.gsd.losses.GSDLoss
    init_args:
      mode: simple_l1
      weights:
        curvature: 0.0
        plane: 1.0
        bg_depth: 0.0
        bg_curvature: 0.0
        seam: 0.0
        edge: 0.0
        guard: 0.0
        gate: 0.0
        anchor: 0.0
