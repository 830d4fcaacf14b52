"""``python -m mirage_gsd``: the only place that reads argparse or LightningCLI arguments.
:mod:`.main` dispatches the commands; :mod:`.lightning` is the LightningCLI for fit/validate/test/predict."""

from mirage_gsd.cli.main import main

__all__ = ["main"]
