"""The functional half of the metrics: pure tensor functions (torch only, no torchmetrics import),
one module per score, as torchmetrics keeps ``functional/`` beside its classes.

- :mod:`~mirage_gsd.metrics.functional.mirage`: DCS, CCS and background preservation (BG R^2);
- :mod:`~mirage_gsd.metrics.functional.depth`: ground-truth depth/disparity metrics after alignment;
- :mod:`~mirage_gsd.metrics.functional.selectivity`: the painting/twin ROI energies.

The ``Metric`` classes that accumulate them (``DCSCCS``, ``DepthMetrics``, ``SelectivityScore``, ...)
sit one level up, in ``mirage_gsd.metrics.<score>``, and share these functions' private halves so the
two cannot drift. The Mirage scores are re-exported here, so ``from mirage_gsd.metrics.functional
import dcs_ccs`` reads as it always did.
"""

from mirage_gsd.metrics.functional.mirage import (
    MEAN_QUANTILE,
    MIN_ROI_PIXELS,
    TOP_SHARE,
    aggregate_background,
    aggregate_dcs_ccs,
    background_preservation,
    dcs_ccs,
    instance_background,
    instance_dcs_ccs,
)

__all__ = [
    "MEAN_QUANTILE",
    "MIN_ROI_PIXELS",
    "TOP_SHARE",
    "aggregate_background",
    "aggregate_dcs_ccs",
    "background_preservation",
    "dcs_ccs",
    "instance_background",
    "instance_dcs_ccs",
]
