# The paper's transfer recipe for Marigold (paper: one epoch, DCS -44%, CCS -40%, from the one-step LCM
# teacher at DCS 2009, not Table 1's 1427: see paper_rows below): LoRA r16/alpha32
# on every Linear and Conv2d of the U-Net but its timestep-embedding layers (time_embedding.* and
# each resnet's time_emb_proj): the unet_diffusion adapter's own targets, so model.lora.target_modules
# stays unset. That set is what gives the paper's 16.2M: on Marigold's U-Net (Stable Diffusion 2's,
# 8 input channels; random init, tests/experiments/test_paper_configs.py) it is 16,223,424 LoRA parameters,
# 1.87% of 865,922,244, while literally every Linear and Conv2d (timestep embedding included) would
# be 17,063,104 (17.1M). With one fixed timestep those layers see a constant input: an adapter there
# is only a bias change. The VAE stays frozen.
# Everything else is configs/dav2_large_gsd.yaml's recipe (tests/experiments/test_paper_configs.py checks they
# agree): the paper's loss weights, AdamW 1e-4 / wd 0.01, clip 1.0, batch 8, one epoch, 4:1
# illusion:negative batches, 640x480 views, 50% hflip, 5% jitter.
# Base model: the adapter runs Marigold in ONE denoising step, so it takes a one-step checkpoint:
# the LCM distillation below (or prs-eth/marigold-depth-v1-1, DDIM with "trailing" spacing). Not
# prs-eth/marigold-depth-v1-0: its DDIM "leading" spacing puts a single step at t = 1 (see
# configs/probe_paper.yaml).
# Point the paths at your local copies (no download happens at run time unless a hub id is given):
#   python -m mirage_gsd instances --root /data/3d-mirage --val-share 0.05
#   python -m mirage_gsd fit --config configs/marigold_gsd.yaml
#   python -m mirage_gsd test --config configs/marigold_gsd.yaml --ckpt_path runs/marigold_gsd/checkpoints/gsd-*.ckpt
# one seed for weights init, LoRA dropout, flips and jitter: a rerun gives the same adapter
seed_everything: 1337
# GPU memory: not measured at batch 8. bench/real_size.py (batch 1, 480x640 views processed at 768,
# bf16 on the CPU): sequential views with gradient checkpointing peaked at 13.6 GiB RSS; sequential
# views without checkpointing were killed for memory there (other jobs held ~8 GB). Hence both below.
model:
  backbone: unet_diffusion
  backbone_args:
    pretrained: prs-eth/marigold-depth-lcm-v1-0   # or a local folder in diffusers layout
    gradient_checkpointing: true   # recomputes the U-Net's blocks in backward
  view_backward: sequential   # crop view's backward before the full view runs: one view's graph held
  # Marigold predicts affine-invariant depth in [0, 1] (0 near) with an unknown shift: 1 / depth is
  # not disparity (and near 0 the 1e-3 clamp turns it into a wall of 1000), so the loss runs on the
  # output as it is; its ring planes are then fits in affine depth, an approximation.
  loss_space: native
  # The paper's rows beside the measured ones in the test table, with measured / paper: the
  # transfer table's "Marigold teacher (LCM single step)", DCS 2009 / CCS x1e-4 77.5, and its GSD
  # student, 1127 / 46.9 (mirage_gsd/assets/paper/taming.csv). That is the setting this config
  # reproduces: the LCM model in one step, as the adapter runs it. Table 1's Marigold row (DCS 1427,
  # CCS 46.96) is Marigold under its own inference setting, which this one-step adapter does not run.
  paper_rows: {teacher: marigold_lcm_teacher, student: marigold_gsd}
  finetune: lora
  lora:
    r: 16
    alpha: 32
    dropout: 0.05
    bias: none
    include_attention: false   # no effect here: the U-Net's attention projections are targets anyway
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
  default_root_dir: runs/marigold_gsd
