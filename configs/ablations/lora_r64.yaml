# Beyond the paper: LoRA rank 64 (alpha 128, the paper's alpha/r = 2) on the paper's targets (student capacity).
# Overlay on a recipe: python -m mirage_gsd fit --config configs/quickstart.yaml --config configs/ablations/lora_r64.yaml
model:
  lora:
    r: 64
    alpha: 128
    dropout: 0.05
