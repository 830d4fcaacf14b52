# The mirage mask on Mirage World: where a depth model is likely fooled by paint.
#   python -m mirage_gsd fit  --config configs/mask_world.yaml
#   python -m mirage_gsd test --config configs/mask_world.yaml --ckpt_path runs/mask_world/checkpoints/mask-*.ckpt
# (after `make demo`, which renders data/world with its manifest). A small U-Net on RGB at the
# world's 96x128 views (93,473 parameters at widths 16/32/48), balanced BCE, the full and the crop
# view in turn (one a step); every painting meets its own real twin and its flat control in the
# same batch (all 0 but the painting's ROI), 4 such batches to 1 of negatives; 10% of the negative
# images are held out for the false-positive figures. The gate (threshold, dilation, blur) is
# chosen on the validation scenes at every validation and stored in the checkpoint. Widths 12/24/32 at
# lr 3e-3 was the first run (docs/world_study/mask.md): lower IoU, lower selectivity. object_weight 4:
# a negative pixel on a real object (a twin's, a scene's own) weighs 4x another negative pixel; the
# masks trained without it fired on the twins' objects (mean m 0.37-0.58), which cost the gated
# student most of the twins' relief (docs/world_study/mask.md, "Second round").
seed_everything: 1337
# the mask's classes make this the mirage mask's task (best checkpoint: the highest val/mask_iou, mask-*.ckpt)
model:
  class_path: mirage_gsd.gsd.mask.module.MaskModule
  init_args:
    widths: [16, 32, 48]
    views: alternate
    object_weight: 4.0
    input_size: [96, 128]
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 1.0e-3
        weight_decay: 1.0e-4
data:
  class_path: mirage_gsd.gsd.mask.data.MaskDataModule
  init_args:
    root: data/world/scenes
    manifest: data/world/instances.jsonl
    # the twins come paired with their paintings; the world's negatives are the rest of the zeros
    negatives: [data/world/negatives]
    batch_size: 24
    full_size: [96, 128]
    crop_size: [96, 128]
    crops_per_scene: 1
    negative_ratio: 4
    hflip: 0.5
    jitter: 0.05
    paired_twins: true
    val_twins: true
    flats: true
    held_out_negatives: 0.1
    depth: null
trainer:
  accelerator: cpu
  max_epochs: 6
  gradient_clip_val: 1.0
  val_check_interval: 1.0
  check_val_every_n_epoch: 2
  log_every_n_steps: 10
  default_root_dir: runs/mask_world
  enable_model_summary: false
