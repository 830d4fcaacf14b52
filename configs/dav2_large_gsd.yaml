# The paper's recipe: Depth-Anything-V2-Large, LoRA r16/alpha32 on the encoder (patch embedding +
# every MLP fc1/fc2), AdamW 1e-4 / wd 0.01, grad clip 1.0, batch 8, one epoch, 4:1 illusion:negative
# batches, 640x480 views, 50% hflip, 5% jitter.
# Point the paths at your local copies (no download happens at run time unless a hub id is given):
#   python -m mirage_gsd instances --root /data/3d-mirage --val-share 0.05
#   python -m mirage_gsd fit --config configs/dav2_large_gsd.yaml
# one seed for weights init, LoRA dropout, flips and jitter: a rerun gives the same adapter
seed_everything: 1337
model:
  backbone: dpt_dinov2
  backbone_args:
    pretrained: depth-anything/Depth-Anything-V2-Large-hf   # or a local folder
  finetune: lora
  lora:
    r: 16
    alpha: 32
    dropout: 0.05
    bias: none
    include_attention: false
  loss:
    class_path: mirage_gsd.losses.GSDLoss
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
  negatives: [/data/PennFudanPed/PNGImages, /data/CamVid/701_StillsRaw_full]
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
