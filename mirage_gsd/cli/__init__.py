"""``python -m mirage_gsd``, the command line. :mod:`.main` is the dispatcher and the top-level
flags; :mod:`.commands` holds every other command's flags and handler, and the one-line error rule.
Only this package reads argparse. ``fit``, ``validate``, ``test`` and ``predict`` are handed on
to the LightningCLI (:mod:`mirage_gsd.experiments.lightning.cli`), which parses their arguments
and configs itself (jsonargparse)."""

from mirage_gsd.cli.main import main

__all__ = ["main"]
