# Probe on Mirage World's test split: reference rows, the teacher, the GSD student and an ablation, one table.
# After `make demo` and an ablation run, e.g.
#   python -m mirage_gsd fit --config configs/quickstart.yaml --config configs/ablations/no_nkp.yaml \
#       --trainer.default_root_dir=runs/ablation_no_nkp
# run:
#   python -m mirage_gsd probe --manifest data/world/instances.jsonl --models configs/probe_world.yaml \
#       --size 96 128 --out probe/world
# The two ground_truth rows say how far a model is from a flat answer: the true disparity, and the
# true disparity with each ROI replaced by its plane (what perfect de-hallucination would score).
# Paths are relative to this file's folder.
- name: teacher
  kind: plugin
  backbone: dpt_dinov2
  args: {pretrained: ../mirage_gsd/assets/world_teacher}
- name: gsd_student
  kind: checkpoint
  path: ../runs/quickstart/checkpoints/final.ckpt
  who: student
- name: no_nkp
  kind: checkpoint
  path: ../runs/ablation_no_nkp/checkpoints/final.ckpt
  who: student
- name: ground_truth
  kind: ground_truth
- name: ground_truth_plane
  kind: ground_truth
  args: {plane: true}
