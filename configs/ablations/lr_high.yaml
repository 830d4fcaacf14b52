# Learning rate: 3x the quickstart's 3e-3 (the paper's 1e-4 is for DAv2-L over a full epoch of 3D-Mirage).
# Overlay on a recipe: python -m mirage_gsd fit --config configs/quickstart.yaml --config configs/ablations/lr_high.yaml
model:
  optimizer:
    class_path: torch.optim.AdamW
    init_args:
      lr: 1.0e-2
      weight_decay: 0.01
