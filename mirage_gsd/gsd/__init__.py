"""Grounded Self-Distillation, the taming method: the LightningModule (frozen teacher, LoRA
student), its loss, the LoRA set-up, the training-only paint head and the training data
(``gsd.data``: the 4:1 illusion/negative DataModule) and the mirage mask with its gated student
(``gsd.mask``). Built on the benchmark, never the reverse."""
