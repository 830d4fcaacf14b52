# Ablation: finetune the whole encoder instead of LoRA (the teacher becomes a frozen copy).
# Overlay on a recipe: python -m mirage_gsd fit --config configs/dav2_large_gsd.yaml --config configs/ablations/encoder_finetune.yaml
model:
  finetune: encoder
