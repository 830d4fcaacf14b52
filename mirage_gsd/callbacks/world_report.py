"""Mirage World's ground-truth report in the test loop (the computations:
:mod:`mirage_gsd.benchmark.world_truth`)."""

from __future__ import annotations

import json
from pathlib import Path

from lightning.pytorch import Callback
from lightning.pytorch.utilities import rank_zero_only

from mirage_gsd.benchmark.world_truth import BOOTSTRAP_DRAWS, VIEWS, evaluate_answers, held_out_scene_keys
from mirage_gsd.benchmark.world_truth.panels import plot_world_examples
from mirage_gsd.benchmark.world_truth.table import report_lines


def test_view_size(trainer) -> tuple[int, int] | None:
    """The (h, w) of the trainer's data module's evaluation views (its ``ViewRenderer``), so world
    figures are made at the test loop's size; ``None`` (the native render) without a data module."""
    views = getattr(getattr(trainer, "datamodule", None), "eval_views", None)
    return tuple(views.full_size) if views is not None else None


class WorldGroundTruth(Callback):
    """At the end of ``test``, add Mirage World's ground-truth report and the DCS/CCS reference rows.

    Attach in a config: ``trainer.callbacks: [{class_path: mirage_gsd.callbacks.world_report.WorldGroundTruth,
    init_args: {world: data/world}}]``. Writes ``mirage_world_test.json`` and ``mirage_world_examples.png``
    beside the test table and prints the report. The views are the data module's (``full_size``) so
    every figure is at the test loop's size; ``views`` lists the view sets scored (the full views and
    the crop views: the twins and flat controls cut with their paintings' boxes).

    ``mask`` (a mirage mask checkpoint or ``mirage_mask/`` folder) adds the rows the mask makes from the
    module's teacher and plain student: ``gated`` (the student inside the mask's gate) and ``repair``
    (the teacher with a ring-plane fill there), their oracles on the true paint, and the mask's quality
    by view. With ``model.mask`` set on the module instead, the student rows are the module's gated student.
    """

    def __init__(self, world: str, batch_size: int = 16, limit: int | None = None, draws: int = BOOTSTRAP_DRAWS,
                 mask: str | None = None, views: list[str] | None = None):
        self.world = Path(world)
        self.batch_size, self.limit, self.draws = batch_size, limit, draws
        self.mask_source = mask
        self.views = tuple(views or VIEWS)
        self.report: dict | None = None

    def on_test_end(self, trainer, pl_module) -> None:
        # after the module's own epoch end, so its DCS/CCS table is there to join
        mask = None
        if self.mask_source is not None:
            from mirage_gsd.gsd.mask.network import load_mask_network

            mask = load_mask_network(self.mask_source, option="WorldGroundTruth.mask").to(pl_module.device)
        datamodule = getattr(trainer, "datamodule", None)
        pictures: dict = {}
        # the networks as the test loop called them: its answers on the test instances come back from their memos
        networks = pl_module.evaluation_networks()
        report = evaluate_answers(
            self.world, networks["teacher"], networks["student"], pl_module.student.output,
            test_view_size(trainer), datamodule.test_dataloader() if datamodule is not None else None,
            gate_map=None if mask is None else mask.gate_map, soften=None if mask is None else mask.gate.soften,
            threshold=0.5 if mask is None else mask.gate.threshold, keys=held_out_scene_keys(self.world)[: self.limit],
            views=self.views, batch_size=self.batch_size, draws=self.draws, pictures=pictures)
        if mask is not None:
            report["mirage_mask"] = {"source": str(self.mask_source), "gate": mask.gate.__dict__}
        table = getattr(pl_module, "last_results", {}).get("test")
        if table is not None:
            report["mirage"] = table
        self.report = report
        self._write(trainer, report, pictures, None if mask is None else mask.gate.threshold)
        print_world_table(report)

    @rank_zero_only
    def _write(self, trainer, report: dict, pictures: dict, threshold: float | None) -> None:
        folder = Path(trainer.log_dir or trainer.default_root_dir)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "mirage_world_test.json").write_text(json.dumps(report, indent=1))
        if pictures:
            plot_world_examples(pictures["data"], pictures["predictions"], folder / "mirage_world_examples.png",
                                gates=pictures.get("gates"), threshold=threshold)


def print_world_table(report: dict) -> None:
    """The report's lines on the console (the test loop has printed its DCS/CCS table)."""
    from rich.console import Console

    console = Console()
    for line in report_lines(report):
        console.print(line, highlight=False, markup=False, soft_wrap=True)
