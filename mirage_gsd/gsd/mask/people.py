"""Real objects kept, on photographs: the real-photo analogue of the world's twins.

:func:`people_kept` runs a GSD module's teacher, plain student and (with ``model.mask``) gated
student on held-out Penn-Fudan people (:class:`~mirage_gsd.gsd.mask.data.PeopleDataset`: photos
never trained on, with their pedestrian masks) and reports each student's second-order energy
inside the pedestrians over the teacher's (the ROI energy of
:func:`mirage_gsd.metrics.functional.selectivity.roi_energy`; 1 = their relief kept) and the
mirage mask's mean and share > 0.5 there (its false positives on real people).
"""

from __future__ import annotations

from pathlib import Path

import torch

from mirage_gsd import geometry as G
from mirage_gsd.gsd.mask.data import PeopleDataset, collate_people
from mirage_gsd.metrics.functional.mask_quality import GROUP_SUMS, group_sums
from mirage_gsd.metrics.functional.selectivity import roi_energy


@torch.no_grad()
def people_kept(module, people: Path, views, batch_size: int = 8) -> dict:
    """``kept_plain`` / ``kept_gated`` (summed energies, student over teacher) and, with a mirage mask,
    ``mask_mean`` and ``mask_share`` inside the pedestrians, for ``module`` (a ``GSDModule``) on the
    people folder ``people`` rendered by ``views`` (a :class:`~mirage_gsd.scenes.views.ViewRenderer`)."""
    dataset = PeopleDataset(people, views)
    networks = {"teacher": module.teacher, "plain": module.student}
    if getattr(module, "mirage_mask", None) is not None:
        networks["gated"] = module.evaluated_student()
    output = module.student.output
    device = next(module.student.parameters()).device
    energy = dict.fromkeys(networks, 0.0)
    on_people = dict.fromkeys(GROUP_SUMS, 0.0)  # the mask's sums inside the pedestrians
    for start in range(0, len(dataset), batch_size):
        batch = collate_people([dataset[i] for i in range(start, min(start + batch_size, len(dataset)))])
        images, region = batch["full"].to(device), batch["full_people"].to(device) > 0.5
        for name, network in networks.items():
            prediction = G.to_disparity(network(images).double(), output)
            if prediction.shape[-2:] != region.shape[-2:]:
                prediction = torch.nn.functional.interpolate(prediction, region.shape[-2:], mode="bilinear")
            energy[name] += float(roi_energy(prediction, region).sum())
        if "gated" in networks:
            probability = module.mirage_mask.probability(images, region.shape[-2:]).double()
            for key, value in group_sums(probability, region).items():
                on_people[key] += float(value)
    report = {"people": len(dataset), "kept_plain": energy["plain"] / max(energy["teacher"], 1e-12)}
    if "gated" in networks:
        count = max(on_people["count"], 1.0)
        report.update(kept_gated=energy["gated"] / max(energy["teacher"], 1e-12), mask_mean=on_people["mass"] / count,
                      mask_share=on_people["above"] / count)
    return report


__all__ = ["people_kept"]
