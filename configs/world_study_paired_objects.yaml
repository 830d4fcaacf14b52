# Beyond the paper (world only): paired twins, and the teacher kept on every real-object pixel
# (GSDWeights.objects: mean_obj |z - z_T| + mean_obj |L(z) - L(z_T)| in NKP).
# Overlay: python -m mirage_gsd fit --config configs/quickstart.yaml --config configs/world_study_paired_objects.yaml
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
        objects: 1.0
