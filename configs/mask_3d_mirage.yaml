# The mirage mask on the real 3D-Mirage data: the train split's ROIs are the positives (nested real
# objects cut out of them are 0), the negatives (Penn-Fudan, CamVid) are all 0, 10% of them held out
# for the false-positive figures; there are no twins or flat controls, so batches are the 4:1
# illusion:negative batches GSD trains on. The gate is chosen on the manifest's val split.
#   python -m mirage_gsd instances --root /data/3d-mirage --val-share 0.05
#   python -m mirage_gsd fit  --config configs/mask_3d_mirage.yaml
#   python -m mirage_gsd test --config configs/mask_3d_mirage.yaml --ckpt_path runs/mask_3d_mirage/checkpoints/mask-*.ckpt
# then gate a GSD student with it:
#   python -m mirage_gsd test --config configs/dav2_large_gsd.yaml --ckpt_path runs/dav2_large_gsd/checkpoints/gsd-*.ckpt \
#       --model.mask runs/mask_3d_mirage/checkpoints/mask-*.ckpt
# Not yet measured: no session of this project has had the data or a GPU.
seed_everything: 1337
# the mask's classes make this the mirage mask's task (best checkpoint: the highest val/mask_iou, mask-*.ckpt)
model:
  class_path: mirage_gsd.gsd.mask.module.MaskModule
  init_args:
    widths: [16, 32, 48]
    input_size: [192, 256]   # the network's own resolution; views are resized to it and m back to theirs
    views: both
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 3.0e-3
        weight_decay: 1.0e-4
data:
  class_path: mirage_gsd.gsd.mask.data.MaskDataModule
  init_args:
    root: /data/3d-mirage
    manifest: /data/3d-mirage/instances.jsonl
    negatives: [/data/negatives]   # `python -m mirage_gsd data negatives --out /data/negatives`
    batch_size: 16
    num_workers: 4
    full_size: [480, 640]
    crop_size: [480, 640]
    crops_per_scene: 4
    negative_ratio: 4
    hflip: 0.5
    jitter: 0.05
    held_out_negatives: 0.1
    depth: null
trainer:
  max_epochs: 20
  gradient_clip_val: 1.0
  precision: 16-mixed
  check_val_every_n_epoch: 2
  default_root_dir: runs/mask_3d_mirage
