# The paper's recipe: Depth-Anything-V2-Large, LoRA r16/alpha32 on the encoder (patch embedding +
# every MLP fc1/fc2), AdamW 1e-4 / wd 0.01, grad clip 1.0, batch 8, one epoch, 4:1 illusion:negative
# batches, 640x480 views, 50% hflip, 5% jitter.
# Point the paths at your local copies (no download happens at run time unless a hub id is given):
#   python -m mirage_gsd instances --root /data/3d-mirage --val-share 0.05
#   python -m mirage_gsd fit --config configs/dav2_large_gsd.yaml
# one seed for weights init, LoRA dropout, flips and jitter: a rerun gives the same adapter
seed_everything: 1337
# GPU memory (`python bench/memory.py`: tensors saved for backward at 480x640 under 16/bf16
# autocast, DAv2-L, random weights, encoder extrapolated per layer from 4 and 8 layers): 2.63 GiB
# per image per view plus 0.63 GiB per forward, 1.3 GiB of weights. Estimated peaks for batch 8:
#   both views' graphs held (view_backward: joint)           44.6 GiB   80 GB cards only
#   view_backward: sequential (the default below)             22.9 GiB   fits 40 GB (same gradients)
#   + backbone_args.gradient_checkpointing: true               7.8 GiB   24 GB cards (encoder runs twice)
#   joint + trainer.accumulate_grad_batches: 2, batch_size: 4 23.6 GiB   fits 40 GB, effective batch 8
# Estimates leave out allocator fragmentation and backward's transient buffers: keep ~15% spare.
model:
  backbone: dpt_dinov2
  backbone_args:
    pretrained: depth-anything/Depth-Anything-V2-Large-hf   # or a local folder
    gradient_checkpointing: false   # true recomputes the encoder's layers in backward (see above)
  view_backward: sequential   # crop view's backward before the full view runs: one view's graph held
  # the test table prints the paper's rows beside the measured ones, with measured / paper
  # (mirage_gsd/assets/paper/taming.csv: DCS 994.6 -> 58.64, CCS x1e-4 14.66 -> 1.91, BG R^2 0.9395)
  paper_rows: {teacher: dav2l_teacher, student: dav2l_gsd}
  finetune: lora
  lora:
    r: 16
    alpha: 32
    dropout: 0.05
    bias: none
    include_attention: false
  loss:
    class_path: mirage_gsd.gsd.losses.GSDLoss
    init_args:
      weights:
        curvature: 1.0      # a1
        plane: 0.4          # a2
        bg_depth: 1.0       # a3
        bg_curvature: 0.5   # a4
        seam: 0.3           # a5
        edge: 0.8           # a6
        guard: 0.3          # a7
        gate: 0.1
        anchor: 1.0
        crop_view: 1.0
        full_view: 1.0
      planes: 3
  optimizer:
    class_path: torch.optim.AdamW
    init_args:
      lr: 1.0e-4
      weight_decay: 0.01
data:
  root: /data/3d-mirage
  manifest: /data/3d-mirage/instances.jsonl
  negatives: [/data/negatives]   # `python -m mirage_gsd data negatives --out /data/negatives` (pennfudan/, camvid/)
  batch_size: 8
  num_workers: 4
  full_size: [480, 640]
  crop_size: [480, 640]
  negative_ratio: 4
  hflip: 0.5
  jitter: 0.05
trainer:
  max_epochs: 1
  gradient_clip_val: 1.0
  precision: 16-mixed
  default_root_dir: runs/dav2_large_gsd
