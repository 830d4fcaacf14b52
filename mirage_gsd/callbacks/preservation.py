"""The preservation benchmarks in the Lightning test loop: one ``test`` reports the 3D-Mirage scores
and what the taming cost on ordinary depth (the benchmarks' readers and table are
:mod:`mirage_gsd.benchmark.preservation`)."""

from __future__ import annotations

from typing import Any

import torch
from lightning.pytorch.callbacks import Callback
from torch import Tensor

from mirage_gsd.benchmark.preservation import (
    PreservationBenchmark,
    build_benchmark,
    print_preservation,
    readable_batches,
    say_skipped,
)

__all__ = ["PreservationCallback"]


class PreservationCallback(Callback):
    """Score the student and the teacher on preservation benchmarks when the test loop ends.

    Args:
        benchmarks: specs for :func:`build_benchmark`, each optionally with ``label`` (the
            table's name, default ``name``), ``limit`` (first N items) and ``metric`` (keyword
            arguments of the benchmark's metric, e.g. ``{alignment: none}``).

    The benchmarks are read when the callback is built, so a wrong folder fails before a run.
    At ``on_test_end`` each one runs through ``pl_module.student`` and ``pl_module.teacher``
    (items sharded over ranks, the metrics sync), the results go to :attr:`results` and, through
    ``pl_module.add_to_table``, into the module's test table under ``preservation`` (written again
    to ``mirage_test.json``), and a table is printed:
    ``{label: {"teacher": {...}, "student": {...}, "delta_pct": {...}, "n": items, "skipped": k}}``.
    An unreadable item (a truncated image, a wrong-size map) is named on stderr, left out and
    counted in ``skipped``; ``n`` counts the items scored.
    """

    def __init__(self, benchmarks: list[dict[str, Any]]) -> None:
        super().__init__()
        self.specs = [dict(spec) for spec in benchmarks]
        self.benchmarks = [build_benchmark(spec) for spec in self.specs]
        self.labels = [str(spec.get("label") or spec["name"]) for spec in self.specs]
        if len(set(self.labels)) != len(self.labels):
            raise ValueError(f"preservation benchmark labels must differ, got {self.labels}; set 'label'")
        self.results: dict[str, dict] = {}

    def _evaluate(self, trainer, pl_module, label: str, benchmark: PreservationBenchmark, spec: dict) -> dict:
        from mirage_gsd.console import relative_change

        nets = {"teacher": pl_module.teacher, "student": pl_module.student}
        output = getattr(pl_module.student, "output", "disparity")
        limit = spec.get("limit")
        count = len(benchmark) if limit is None else min(int(limit), len(benchmark))
        metrics = {who: benchmark.metric(output=output, **dict(spec.get("metric") or {})).to(pl_module.device) for who in nets}
        skipped: list[str] = []
        with torch.no_grad():
            for batch in readable_batches(benchmark, range(trainer.global_rank, count, trainer.world_size), skipped):
                batch = {k: v.to(pl_module.device) if isinstance(v, Tensor) else v for k, v in batch.items()}
                for who, net in nets.items():
                    metrics[who].update(net(batch["image"]), batch)
        say_skipped(label, skipped, count)  # each rank names the items of its own shard
        unreadable = int(trainer.strategy.reduce(torch.tensor(float(len(skipped)), device=pl_module.device),
                                                 reduce_op="sum"))
        values = {who: {key: float(value) for key, value in metric.compute().items()} for who, metric in metrics.items()}
        delta = {key: relative_change(values["student"][key], values["teacher"][key]) for key in values["student"]}
        return {**values, "delta_pct": delta, "n": count - unreadable, "skipped": unreadable}

    def on_test_end(self, trainer, pl_module) -> None:
        self.results = {
            label: self._evaluate(trainer, pl_module, label, benchmark, spec)
            for label, benchmark, spec in zip(self.labels, self.benchmarks, self.specs, strict=True)
        }
        if "test" in getattr(pl_module, "last_results", {}) and hasattr(pl_module, "add_to_table"):
            pl_module.add_to_table("test", "preservation", self.results)
        flat = {
            f"test/preservation/{label}/{who}/{key}": value
            for label, result in self.results.items() for who in ("teacher", "student") for key, value in result[who].items()
        }
        for logger in trainer.loggers:
            logger.log_metrics(flat, step=trainer.global_step)
        if trainer.is_global_zero:
            print_preservation(self.results)
