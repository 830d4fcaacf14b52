"""What a world-study variant reports beyond the test table, written by a test-loop callback.

:class:`StudyReport` (``world-study`` attaches it to each variant's ``test``) adds the world's
ground-truth report (:mod:`mirage_gsd.benchmark.world_truth`), selectivity with a 95% bootstrap
interval over held-out scenes and the part of DCS on the ROI's border band for teacher, student
and the ground truth (:mod:`mirage_gsd.benchmark.world_truth.study`), the world report's DCS/CCS
reference rows, and the painting-vs-twin feature gap of teacher and student
(:func:`mirage_gsd.gsd.selective.feature_gap_rows`), the selectivity diagnosis's number.
"""

from __future__ import annotations

import json
from pathlib import Path

from lightning.pytorch import Callback

from mirage_gsd.benchmark.world_truth.study import BAND_PX, BorderBandTally, border_band_rows, study_selectivity
from mirage_gsd.gsd.selective import feature_gap_rows


class StudyReport(Callback):
    """At the end of ``test``: the world's ground truth, bootstrap selectivity and the border-band
    diagnostic, written to ``<out>/study_test.json`` (``out`` defaults to the trainer's log folder)."""

    def __init__(self, world: str, out: str | None = None, batch_size: int = 16):
        self.world, self.out, self.batch_size = Path(world), out, batch_size
        self._tally = BorderBandTally()

    def on_test_start(self, trainer, pl_module) -> None:
        self._tally = BorderBandTally()

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx: int, dataloader_idx: int = 0) -> None:
        # the test step's own predictions, as scored (GSDModule.test_step returns them): no second pass
        if isinstance(outputs, dict) and {"teacher", "student"} <= set(outputs):
            self._tally.add(batch, {who: outputs[who] for who in ("teacher", "student")})

    def border_band(self, trainer, pl_module) -> dict:
        """The border-band rows of this test: from the test loop's own predictions, or from a pass of
        both networks over the test loader where the loop left none (a ``test_step`` that returns none)."""
        if self._tally.count:
            return self._tally.rows()
        return border_band_rows(trainer.datamodule.test_dataloader(),
                                {"teacher": pl_module.teacher, "student": pl_module.student})

    def on_test_end(self, trainer, pl_module) -> None:
        from mirage_gsd.benchmark.world_truth import (
            BOOTSTRAP_DRAWS,
            dcs_rows,
            evaluate_world,
            instance_statistics,
            load_world_views,
        )
        from mirage_gsd.callbacks.world_report import test_view_size

        # at the test loop's view size, as the demo's report: the native render is 2x the views the
        # student was trained and tested on
        data = load_world_views(self.world, test_view_size(trainer), "full")
        output = pl_module.student.output
        world = evaluate_world({"teacher": (pl_module.teacher, output), "student": (pl_module.student, output)},
                               data, self.batch_size, draws=BOOTSTRAP_DRAWS)
        report = {"mirage": getattr(pl_module, "last_results", {}).get("test"), "world": world,
                  "selectivity": study_selectivity(world, BOOTSTRAP_DRAWS), "border_band": self.border_band(trainer, pl_module),
                  "border_band_px": BAND_PX, "world_view_size": list(data["paint"].shape[-2:])}
        # the world report's reference rows (a tilted plane, the ground truth, the ground truth with each
        # ROI's plane: the flat answer), as the demo prints them, with 95% intervals over scenes
        rows, scenes = instance_statistics(trainer.datamodule.test_dataloader(), lambda batch: {})
        report["reference_rows"] = dcs_rows(rows, scenes, BOOTSTRAP_DRAWS)
        report["feature_gap"] = feature_gap_rows(pl_module, data, self.batch_size)
        folder = Path(self.out or trainer.log_dir or trainer.default_root_dir)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "study_test.json").write_text(json.dumps(report, indent=1))


__all__ = ["StudyReport"]
