# The quickstart as it was for the first world (144x192 renders, views at 144x192, 3 epochs), frozen so
# that world-study measurements on that world stay comparable while configs/quickstart.yaml moves on.
# LightningCLI's default seed (0) made explicit; the teacher shipped for it (dce1662), extracted with
# mkdir -p data/world_teacher_v1; for f in config.json model.safetensors preprocessor_config.json teacher.json; do
#   git show dce1662:mirage_gsd/assets/world_teacher/$f > data/world_teacher_v1/$f; done
seed_everything: 0
model:
  backbone: dpt_dinov2
  backbone_args:
    pretrained: data/world_teacher_v1
    input_size: 98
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
  full_size: [144, 192]
  crop_size: [144, 192]
  crops_per_scene: 1
  negative_ratio: 4
  hflip: 0.5
  jitter: 0.05
trainer:
  accelerator: cpu
  max_epochs: 3
  gradient_clip_val: 1.0
  val_check_interval: 0.5
  log_every_n_steps: 10
  default_root_dir: runs/quickstart
  enable_model_summary: false
