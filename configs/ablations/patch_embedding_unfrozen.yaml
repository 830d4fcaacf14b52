# Capacity (beyond the paper; docs/world_study/selective.md): the patch embedding trained in full (peft modules_to_save: a
# trainable copy, the teacher keeps the original) instead of a LoRA on it; LoRA stays on the encoder MLPs.
# dpt_dinov2 module names.
model:
  lora:
    target_modules: 'backbone\.encoder\.layer\.\d+\.mlp\.(fc1|fc2)'
    modules_to_save: [backbone.embeddings.patch_embeddings.projection]
