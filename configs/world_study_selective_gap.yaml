# Beyond the paper (world only; docs/world_study/selective.md): keep the teacher's painting-vs-twin feature gap at the DPT
# head's first convolution: a hinge, zero once the student keeps half the teacher's gap (mirage_gsd/gsd/selective.py).
# Needs paired batches (data.paired_twins). Overlay on configs/world_study_selective_difference.yaml.
model:
  feature_gap: 1.0
  feature_gap_share: 0.5
