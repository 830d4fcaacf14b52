"""The LightningCLI of ``fit`` / ``validate`` / ``test`` / ``predict``: the parser, its defaults and its
one-line errors (``cli``), the mirage mask's task (``mask_cli``)."""
