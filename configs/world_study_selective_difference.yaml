# Beyond the paper (world only; docs/world_study/selective.md): paired twins, the objects term at 0.5 and the paired
# difference term at 3.0 (GSDWeights.difference: the student's twin-minus-painting difference held to
# the teacher's twin relief minus the painting's ring plane, in z and in L(z), on the painting's ROI).
# Overlay: python -m mirage_gsd fit --config configs/quickstart.yaml --config configs/world_study_selective_difference.yaml
data:
  paired_twins: true
model:
  loss:
    class_path: mirage_gsd.gsd.losses.GSDLoss
    init_args:
      mode: gsd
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
        objects: 0.5
        difference: 3.0
