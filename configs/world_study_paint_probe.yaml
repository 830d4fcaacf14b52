# Beyond the paper (world only): paired twins with the objects term, plus a training-only paint-vs-real
# probe on the student's features (mirage_gsd/gsd/paint_head.py; not in the student or its exports).
# Overlay: python -m mirage_gsd fit --config configs/quickstart.yaml --config configs/world_study_paired_objects.yaml \
#     --config configs/world_study_paint_probe.yaml
data:
  paired_twins: true
model:
  paint_probe: 1.0
