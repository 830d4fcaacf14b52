# Ablation: finetune the decoder (neck + head) instead of LoRA on the encoder (teacher = frozen copy).
# Overlay on a recipe: python -m mirage_gsd fit --config configs/dav2_large_gsd.yaml --config configs/ablations/decoder_finetune.yaml
model:
  finetune: decoder
