"""Grounded Self-Distillation, the taming method: the LightningModule (frozen teacher, LoRA
student), its loss, the LoRA set-up, the checkpoint format, the training-only paint head and the
training data (``gsd.data``: the 4:1 illusion/negative DataModule) and the mirage mask with its
gated student (``gsd.mask``). It stands beside the benchmark, not on it: neither imports the other
(the layers are in docs/design.md)."""
