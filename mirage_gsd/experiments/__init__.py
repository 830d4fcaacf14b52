"""Runs that compose the packages below: the LightningCLI of ``fit`` / ``validate`` / ``test`` /
``predict`` (``lightning_cli``) and the mirage mask's (``mask_cli``), the quickstart demo (``demo``),
the world study of GSD variants (``world_study``), the world teacher's training (``world_teacher``),
a mask's gate chosen for its student (``mask_gate``) and the mask study (``mask_study``). Their
place among the layers is in docs/design.md."""
