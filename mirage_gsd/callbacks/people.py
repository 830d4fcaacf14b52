"""Real objects kept, on photographs: the real-photo analogue of the world's twins.

:class:`RealPeopleKept` is a ``test`` callback. On the held-out Penn-Fudan people (``data negatives
--masks DIR``: photos never trained on, with their pedestrian masks) it reports the student's
second-order energy inside the pedestrians over the teacher's (``kept``: 1 = their relief kept, the
ROI energy of :func:`mirage_gsd.metrics.selectivity.roi_energy`), for the plain student and, with
``model.mask``, for the gated one, and the mirage mask's mean and share > 0.5 there (its false
positives on real people). Writes ``mirage_people_test.json`` beside the test table.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from lightning.pytorch import Callback
from lightning.pytorch.utilities import rank_zero_only

from mirage_gsd.gsd.mask.data import PeopleDataset, collate_people
from mirage_gsd.metrics.functional.selectivity import roi_energy
from mirage_gsd.scenes.views import ViewRenderer


def _disparity(prediction: torch.Tensor, output: str) -> torch.Tensor:
    return 1.0 / prediction.clamp_min(1e-3) if output == "depth" else prediction


@torch.no_grad()
def people_kept(module, people: Path, views: ViewRenderer, batch_size: int = 8) -> dict:
    """``kept_plain`` / ``kept_gated`` (summed energies, student over teacher) and the mask's figures."""
    dataset = PeopleDataset(people, views)
    networks = {"teacher": module.teacher, "plain": module.student}
    if getattr(module, "mirage_mask", None) is not None:
        networks["gated"] = module.evaluated_student()
    output = module.student.output
    device = next(module.student.parameters()).device
    energy = dict.fromkeys(networks, 0.0)
    mass = above = count = 0.0
    for start in range(0, len(dataset), batch_size):
        batch = collate_people([dataset[i] for i in range(start, min(start + batch_size, len(dataset)))])
        images, region = batch["full"].to(device), batch["full_people"].to(device) > 0.5
        for name, network in networks.items():
            prediction = _disparity(network(images).double(), output)
            if prediction.shape[-2:] != region.shape[-2:]:
                prediction = torch.nn.functional.interpolate(prediction, region.shape[-2:], mode="bilinear")
            energy[name] += float(roi_energy(prediction, region).sum())
        if "gated" in networks:
            probability = module.mirage_mask.probability(images, region.shape[-2:]).double()
            mass += float((probability * region).sum())
            above += float(((probability > 0.5) & region).sum())
            count += float(region.sum())
    report = {"people": len(dataset), "kept_plain": energy["plain"] / max(energy["teacher"], 1e-12)}
    if "gated" in networks:
        report.update(kept_gated=energy["gated"] / max(energy["teacher"], 1e-12), mask_mean=mass / max(count, 1.0),
                      mask_share=above / max(count, 1.0))
    return report


class RealPeopleKept(Callback):
    """At the end of ``test``, :func:`people_kept` on ``people`` (module docstring).

    Attach in a config: ``trainer.callbacks: [{class_path: mirage_gsd.callbacks.people.RealPeopleKept,
    init_args: {people: /data/people}}]``; the views are the data module's full view size.
    """

    def __init__(self, people: str, batch_size: int = 8):
        self.people, self.batch_size = Path(people), batch_size
        self.report: dict | None = None

    def on_test_end(self, trainer, pl_module) -> None:
        views = getattr(getattr(trainer, "datamodule", None), "eval_views", None) or ViewRenderer()
        self.report = people_kept(pl_module, self.people, views, self.batch_size)
        self._write(trainer, pl_module, self.report)

    @rank_zero_only
    def _write(self, trainer, pl_module, report: dict) -> None:
        folder = Path(getattr(pl_module, "results_dir", None) or trainer.log_dir or trainer.default_root_dir)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "mirage_people_test.json").write_text(json.dumps(report, indent=1))
        gated = (f", gated {report['kept_gated']:.0%}; mirage mask on them: mean {report['mask_mean']:.3f}, "
                 f"{report['mask_share']:.1%} above 0.5") if "kept_gated" in report else ""
        print(f"real people kept ({report['people']} held-out photos, student / teacher energy inside them): "
              f"plain {report['kept_plain']:.0%}{gated}")


__all__ = ["RealPeopleKept", "people_kept"]
