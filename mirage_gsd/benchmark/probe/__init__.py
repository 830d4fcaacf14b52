"""Probe several models on the same 3D-Mirage instances in one run (the ``probe`` and ``plot`` commands).

The parts, each with one reason to change, import one way (each only from those before it):

- :mod:`.errors`: :class:`ProbeError`, the one error of a probe input (``"<file>: <problem>"``);
- :mod:`.entries`: the ``models.yaml`` schema and reader (:func:`read_models`, :class:`ModelEntry`);
- :mod:`.models`: an entry's network (:func:`load_model`), and the callables for the kinds the
  benchmark cannot build itself (:data:`CheckpointLoader`, :data:`TruthWriter`);
- :mod:`.cache`: each model's predictions in the score layout under ``OUT/cache/<name>/``
  (:func:`predict_missing`), so an interrupted probe resumes;
- :mod:`.tables`: ``table.md`` / ``table.csv`` and the terminal table;
- :mod:`.plots`: the probe's figures and the ``plot`` command's;
- :mod:`.runner`: :func:`run_probe`, which takes those steps in order.

Heavy imports (torch, the backbones, matplotlib, rich, jsonargparse) happen inside the functions
that need them so that ``python -m mirage_gsd --help`` stays fast.
"""

from mirage_gsd.benchmark.probe.cache import CACHE_META, expected_files, predict_missing
from mirage_gsd.benchmark.probe.entries import (
    DEFAULT_EXPORT_BACKBONE,
    DEFAULT_HOW_TO_MAKE,
    OWN_KEYS,
    PAPER_KEYS,
    SAFE_NAME,
    ModelEntry,
    read_models,
)
from mirage_gsd.benchmark.probe.errors import ProbeError
from mirage_gsd.benchmark.probe.models import (
    MODEL_SEED,
    CheckpointLoader,
    TruthWriter,
    load_model,
    probe_pretrained_setting,
)
from mirage_gsd.benchmark.probe.plots import draw_mask_figures, draw_probe_plots, scores_for_plot
from mirage_gsd.benchmark.probe.runner import DEFAULT_SIZE, run_probe
from mirage_gsd.benchmark.probe.tables import PROBE_KEYS, not_run_lines, print_probe_table, write_tables

__all__ = [
    "CACHE_META", "DEFAULT_EXPORT_BACKBONE", "DEFAULT_HOW_TO_MAKE", "DEFAULT_SIZE", "MODEL_SEED", "OWN_KEYS",
    "PAPER_KEYS", "PROBE_KEYS", "SAFE_NAME", "CheckpointLoader", "ModelEntry", "ProbeError", "TruthWriter",
    "draw_mask_figures", "draw_probe_plots", "expected_files", "load_model", "not_run_lines", "predict_missing",
    "print_probe_table", "probe_pretrained_setting", "read_models", "run_probe", "scores_for_plot", "write_tables",
]
