"""The world report of a teacher, a student and (optionally) a mirage mask, on both views.

:func:`evaluate_answers` runs the networks over the held-out views (:func:`load_world_views`,
full and crop), derives every answer (``teacher``, ``student``, and with a mask's gate ``gated`` and
``repair``, with the true paint as the gate ``gated_oracle`` and ``repair_oracle``: the ceilings),
scores each against the ground truth by view (:func:`~mirage_gsd.benchmark.world_truth.figures.row_report`),
the mask's quality by view, and DCS / CCS / BG R^2 of every answer on the test loop's instances
(:mod:`~mirage_gsd.benchmark.world_truth.references`). Networks and the gate are callables, so this
module knows nothing of how a model or a mask is built.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import torch

from mirage_gsd import geometry as G
from mirage_gsd.benchmark.world_truth.figures import BOOTSTRAP_DRAWS, bootstrap, entry_statistics, row_report
from mirage_gsd.benchmark.world_truth.references import dcs_rows, instance_statistics
from mirage_gsd.benchmark.world_truth.sets import IMAGE_NAMES, VIEWS, load_world_views, reference_predictions
from mirage_gsd.metrics.functional.mask_quality import group_sums, paint_sums, quality_from_sums

Network = Callable[[torch.Tensor], torch.Tensor]
#: ``images (B, 3, H, W) -> (m, m')``, each (B, 1, H, W) at the images' size
GateMap = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
#: ``true paint (B, 1, H, W) {0, 1} -> m'`` softened as the mask's gate is
Soften = Callable[[torch.Tensor], torch.Tensor]
#: ``progress(what, done, total)``: a stage's advance (a view set's images, the instances' batches)
Progress = Callable[[str, int, int | None], None]


@torch.no_grad()
def predict_disparity(network: Network, images: torch.Tensor, output: str, batch_size: int = 16) -> torch.Tensor:
    """``network``'s disparity (B, 1, H, W) float64 on ``images``, ``batch_size`` at a time, on the network's device."""
    device = next(iter(getattr(network, "parameters", lambda: iter(()))()), torch.zeros(())).device
    parts = [network(images[i : i + batch_size].to(device)).float().cpu() for i in range(0, len(images), batch_size)]
    return G.to_disparity(torch.cat(parts), output).double()


@torch.no_grad()
def answers_of(teacher: torch.Tensor, student: torch.Tensor, gate: torch.Tensor | None = None,
               oracle: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Every answer from the teacher's and the student's disparity (B, 1, H, W), a predicted gate and
    the true paint's gate (module docstring)."""
    out = {"teacher": teacher, "student": student}
    if gate is not None:
        out.update(G.gate_answers(teacher, student, gate.to(teacher.dtype)))
    if oracle is not None:
        out.update({f"{name}_oracle": value for name, value in G.gate_answers(teacher, student,
                                                                            oracle.to(teacher.dtype)).items()})
    return out


def _batched(function, images: torch.Tensor, batch_size: int):
    parts = [function(images[i : i + batch_size]) for i in range(0, len(images), batch_size)]
    return tuple(torch.cat([p[k] for p in parts]) for k in range(len(parts[0])))


@torch.no_grad()
def view_report(data: dict, teacher: Network, student: Network, output: str, gate_map: GateMap | None = None,
                soften: Soften | None = None, threshold: float = 0.5, batch_size: int = 16,
                draws: int = BOOTSTRAP_DRAWS, predictions: dict | None = None, gates: dict | None = None,
                progress: Callable[[int, int], None] | None = None) -> dict:
    """Every answer's figures against the teacher on one view set (``row_report``), the mask's quality
    on it under ``"mask_quality"``; ``predictions`` / ``gates`` (dicts) receive each answer's disparity and
    ``(m, m')`` per image for pictures; ``progress(done, total)`` hears each image kind done."""
    answers: dict[str, dict[str, torch.Tensor]] = {}
    paint, groups = None, {}
    for done, image in enumerate(IMAGE_NAMES, 1):
        t = predict_disparity(teacher, data[image], output, batch_size)
        s = predict_disparity(student, data[image], output, batch_size)
        mask = gate = oracle = None
        if gate_map is not None:
            mask, gate = _batched(gate_map, data[image], batch_size)
            if gates is not None:
                gates[image] = (mask, gate)
            if image == "paint":
                paint = paint_sums(mask, data["roi"], threshold)
            else:  # the twin's ROI is its painted objects made real; the flat control's, plain ground
                groups[image] = group_sums(mask, data["roi"])
            oracle = soften(G.mask_to_float(data["roi"], torch.float32)) if soften is not None and image == "paint" \
                else torch.zeros_like(t)
        for name, value in answers_of(t, s, gate, oracle if soften is not None else None).items():
            answers.setdefault(name, {})[image] = value.float()
        if progress is not None:
            progress(done, len(IMAGE_NAMES))
    stats = {name: entry_statistics(answer, data) for name, answer in answers.items()}
    report = row_report(stats, data["scenes"], draws)
    if paint is not None:
        report["mask_quality"] = {k: float(v) for k, v in quality_from_sums(paint, groups).items()}
    if predictions is not None:
        predictions.update(answers)
    return report


def instance_answers(teacher: Network, student: Network, output: str, gate_map: GateMap | None = None,
                     soften: Soften | None = None, references: bool = True):
    """``batch -> name -> {"full", "crop"}``: every answer on the test loop's two views of a batch."""
    @torch.no_grad()
    def answers(batch: dict) -> dict[str, dict[str, torch.Tensor]]:
        out: dict[str, dict[str, torch.Tensor]] = {}
        for view in VIEWS:
            images = batch[view]
            t, s = predict_disparity(teacher, images, output), predict_disparity(student, images, output)
            gate = oracle = None
            if gate_map is not None:
                gate = gate_map(images)[1]
                if soften is not None:
                    oracle = soften(G.mask_to_float(batch[f"{view}_roi"], torch.float32))
            for name, value in answers_of(t, s, gate, oracle).items():
                out.setdefault(name, {})[view] = value
        return out

    return answers


def _counted(answers, progress: Progress, what: str, total: int | None):
    done = 0

    def counted(batch: dict):
        nonlocal done
        out = answers(batch)
        done += 1
        progress(what, done, total)
        return out

    return counted


def evaluate_answers(world: Path, teacher: Network, student: Network, output: str, size: tuple[int, int] | None,
                     batches: Iterable[dict] | None = None, gate_map: GateMap | None = None, soften: Soften | None = None,
                     threshold: float = 0.5, keys: list[str] | None = None, views: tuple[str, ...] = VIEWS,
                     batch_size: int = 16, draws: int = BOOTSTRAP_DRAWS, pictures: dict | None = None,
                     progress: Progress | None = None) -> dict:
    """The whole report (module docstring) on ``world``'s held-out scenes ``keys`` (default all).

    ``views``: which view sets to score (``"full"``, ``"crop"``); ``batches``: the test loop's instances
    for the DCS / CCS rows (none: no rows). ``pictures`` (a dict) receives the full view's data, answers
    and gates for :func:`~mirage_gsd.benchmark.world_truth.panels.plot_world_examples`; ``progress``
    hears each stage (``"full views"``, ``"crop views"``, ``"instances"``). The top level
    keeps the plain student's full-view report beside the reference models, as the first report did."""
    report: dict = {"views": {}}
    for view in views:
        data = load_world_views(Path(world), size, view, keys)
        predictions, gates = {}, {}
        heard = None if progress is None else (lambda done, total, what=f"{view} views": progress(what, done, total))
        per_view = view_report(data, teacher, student, output, gate_map, soften, threshold, batch_size, draws,
                               predictions, gates, heard)
        if "mask_quality" in per_view:
            report.setdefault("mask_quality", {})[view] = per_view.pop("mask_quality")
        report["views"][view] = per_view
        if view == "full":  # the plain student against the teacher and the references, as the first report
            stats = {name: entry_statistics(answer, data)
                     for name, answer in {**{n: predictions[n] for n in ("teacher", "student")},
                                          **reference_predictions(data)}.items()}
            report.update(bootstrap(stats, draws, scenes=data["scenes"]))
            report["view_size"] = list(data["paint"].shape[-2:])
            if pictures is not None:
                pictures.update({"data": data, "predictions": predictions, "gates": gates or None})
    if batches is not None:
        answers = instance_answers(teacher, student, output, gate_map, soften)
        if progress is not None:
            answers = _counted(answers, progress, "instances", len(batches) if hasattr(batches, "__len__") else None)
        rows, scenes = instance_statistics(batches, answers)
        report["reference_rows"] = dcs_rows(rows, scenes, draws)
    return report


@torch.no_grad()
def evaluate_world(models: dict[str, tuple[Network, str]], data: dict, batch_size: int = 16, predictions: dict | None = None,
                   references: bool = True, draws: int = BOOTSTRAP_DRAWS, seed: int = 0) -> dict:
    """The figures of each ``name -> (network, output)`` on one view set ``data`` with intervals over
    scenes, the reference models beside them (``references``), and ``"selectivity"`` of a ``student``
    against a ``teacher`` among them. ``predictions`` (a dict) receives each model's disparity per image."""
    stats = {}
    for name, (network, output) in models.items():
        answer = {image: predict_disparity(network, data[image], output, batch_size).float() for image in IMAGE_NAMES}
        if predictions is not None:
            predictions[name] = answer
        stats[name] = entry_statistics(answer, data)
    if references:
        stats.update({name: entry_statistics(answer, data) for name, answer in reference_predictions(data).items()})
    return bootstrap(stats, draws, seed, scenes=data["scenes"])
