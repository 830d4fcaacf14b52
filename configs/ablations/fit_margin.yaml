# Beyond the paper: fit the ring planes (and the gate's residuals) only on ring pixels 3 px from the ROI,
# past a blurred teacher's hallucination leaking into the ring's inner pixels (a candidate cause of the student's remaining DCS; docs/world_study.md, "What held the student up").
# Overlay on a recipe: python -m mirage_gsd fit --config configs/quickstart.yaml --config configs/ablations/fit_margin.yaml
model:
  loss:
    class_path: mirage_gsd.gsd.losses.GSDLoss
    init_args:
      mode: gsd
      fit_margin: 2
      weights:
        curvature: 1.0
        plane: 0.4
        bg_depth: 1.0
        bg_curvature: 0.5
        seam: 0.3
        edge: 0.8
        guard: 0.3
        gate: 0.1
        anchor: 1.0
