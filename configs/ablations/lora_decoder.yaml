# Capacity (beyond the paper; docs/world_study/selective.md): LoRA on the DPT neck and head convolutions too (the paper's
# targets, patch embedding + encoder MLPs, plus every neck/head Conv2d; the neck's ConvTranspose2d
# resize layers are left out: peft has no LoRA for them). dpt_dinov2 module names.
model:
  lora:
    target_modules: 'backbone\.embeddings\.patch_embeddings\.projection|backbone\.encoder\.layer\.\d+\.mlp\.(fc1|fc2)|neck\.(convs\.\d+|reassemble_stage\.layers\.\d+\.projection|fusion_stage\.layers\.\d+\.(projection|residual_layer\d\.convolution\d))|head\.conv\d'
