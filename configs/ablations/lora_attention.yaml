# Beyond the paper: LoRA on the attention projections too, not only patch embedding + MLPs (student capacity).
# Overlay on a recipe: python -m mirage_gsd fit --config configs/quickstart.yaml --config configs/ablations/lora_attention.yaml
model:
  lora:
    r: 16
    alpha: 32
    dropout: 0.05
    include_attention: true
