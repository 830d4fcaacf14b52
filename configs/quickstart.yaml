# Quickstart on Mirage World (what `make demo` runs through `python -m mirage_gsd demo`).
# The demo fills in the paths (world folder, teacher weights, run folder); after `make demo` (which
# rendered data/world) the same run by hand is
#   python -m mirage_gsd fit --config configs/quickstart.yaml
# The teacher is the shipped mirage_gsd/assets/world_teacher (found from any directory, recorded so
# in checkpoints); a teacher the demo had to train (a world other than its default) is in
# data/world_teacher: add --model.backbone_args.pretrained=data/world_teacher.
# It is the paper's recipe (LoRA r16/alpha32 on the encoder, the paper's loss weights, AdamW, clip
# 1.0, batch 8, 4:1 negatives, hflip, jitter) scaled to a laptop CPU: 96x128 views of a world
# rendered at 192x256 (crops cut from native pixels, never upsampled), a small teacher with 14-px
# patches processed at 196 px (DPT's rule: the 96x128 view becomes 140x196, a 10x14 token grid, where
# 98 px gave 98x126 and 7x9 tokens), one crop per scene, one epoch, a higher learning rate.
# one seed for weights init, LoRA dropout, flips and jitter: a rerun gives the same adapter
seed_everything: 1337
model:
  backbone: dpt_dinov2
  backbone_args:
    pretrained: mirage_gsd/assets/world_teacher
    input_size: 196
  finetune: lora
  lora:
    r: 16
    alpha: 32
    dropout: 0.05
  optimizer:
    class_path: torch.optim.AdamW
    init_args:
      lr: 3.0e-3
      weight_decay: 0.01
data:
  root: data/world/scenes
  manifest: data/world/instances.jsonl
  negatives: [data/world/negatives, data/world/train_twins]
  batch_size: 8
  full_size: [96, 128]
  crop_size: [96, 128]
  crops_per_scene: 1
  negative_ratio: 4
  hflip: 0.5
  jitter: 0.05
trainer:
  accelerator: cpu
  max_epochs: 1
  gradient_clip_val: 1.0
  val_check_interval: 1.0
  log_every_n_steps: 10
  default_root_dir: runs/quickstart
  enable_model_summary: false
