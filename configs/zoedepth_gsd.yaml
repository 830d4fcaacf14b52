# The paper's transfer recipe for ZoeDepth (paper: DCS 589 -> 335): Intel/zoedepth-nyu-kitti
# (BEiT-L/16 at 384, NYU + KITTI metric heads, depth in metres), LoRA r16/alpha32 on the encoder's
# patch embedding and, in each of its 24 layers, the attention-output projection and both MLP
# linears: the zoedepth adapter's own targets (backbones/zoedepth.py, LORA_TARGET_PATTERN), so
# model.lora.target_modules stays unset. Everything else is configs/dav2_large_gsd.yaml's recipe
# (tests/experiments/test_paper_configs.py checks they agree): the paper's loss weights, AdamW 1e-4 / wd 0.01,
# clip 1.0, batch 8, one epoch, 4:1 illusion:negative batches, 640x480 views, 50% hflip, 5% jitter.
# LoRA parameters on ZoeDepth's architecture (random init, tests/experiments/test_paper_configs.py):
# 4,747,264 = 16 x (768 + 1024) for the patch embedding + 24 x 16 x (2 x 1024 + 2 x (1024 + 4096)),
# 1.38% of the model's 345,073,307.
# Point the paths at your local copies (no download happens at run time unless a hub id is given):
#   python -m mirage_gsd instances --root /data/3d-mirage --val-share 0.05
#   python -m mirage_gsd fit --config configs/zoedepth_gsd.yaml
#   python -m mirage_gsd test --config configs/zoedepth_gsd.yaml --ckpt_path runs/zoedepth_gsd/checkpoints/gsd-*.ckpt
# one seed for weights init, LoRA dropout, flips and jitter: a rerun gives the same adapter
seed_everything: 1337
# GPU memory: not measured for ZoeDepth at batch 8 (bench/real_size.py: one fit step at batch 1,
# 480x640, joint views, bf16 on the CPU peaked at 9.0 GiB RSS). The ViT-L-sized encoder makes it
# comparable to DAv2-L (configs/dav2_large_gsd.yaml's table): sequential views, and
# backbone_args.gradient_checkpointing: true if a 24-40 GB card runs out.
model:
  backbone: zoedepth
  backbone_args:
    pretrained: Intel/zoedepth-nyu-kitti   # or a local folder
    gradient_checkpointing: false   # true recomputes the BEiT layers in backward
  view_backward: sequential   # crop view's backward before the full view runs: one view's graph held
  loss_space: disparity   # metric depth -> 1 / depth: ground planes are affine in disparity
  # the test table prints the paper's transfer rows beside the measured ones, with measured / paper
  # (mirage_gsd/assets/paper/taming.csv: DCS 589.27 -> 335.12, CCS x1e-4 15.05 -> 11.36)
  paper_rows: {teacher: zoedepth_teacher, student: zoedepth_gsd}
  finetune: lora
  lora:
    r: 16
    alpha: 32
    dropout: 0.05
    bias: none
    include_attention: false   # true adds q/k/v (beyond the paper)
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
  default_root_dir: runs/zoedepth_gsd
