"""Selectivity on painting/twin pairs: flatten the paint, keep the real twin (beyond the paper; docs/world_study/selective.md).

A painting and its real twin (Mirage World: same camera and layout, the painted objects real) get
the ROI energy :func:`roi_energy` (``mean_ROI |L(z)|`` of a prediction normalized by its own
background median / mean absolute deviation, the world report's measure) from the student and the
teacher. Over the instances seen, with ratios of summed energies (= ratios of means):

- ``paint_kept = E_S(paintings) / E_T(paintings)`` (0: the paint flattened),
- ``twin_kept = E_S(twins) / E_T(twins)`` (1: the twins' relief kept),
- ``selective = paint_kept + |1 - twin_kept|``, lower is better: 0 for the ideal student, 1 for the
  teacher itself and for a student that flattens both alike; where ``twin_kept <= 1`` it is
  ``1 - selectivity`` (selectivity = paint drop - twin drop), and it also charges a student that
  inflates the twins' energy. :class:`mirage_gsd.metrics.selectivity.SelectivityScore` accumulates the four
  sums as synced state, so ``val/selective`` can be a checkpoint monitor (``--checkpoint.monitor=val/selective``,
  mode min). This module is the functional half (torch only).
"""

from __future__ import annotations

import torch

from mirage_gsd import geometry as G

ENERGIES = ("paint_student", "paint_teacher", "twin_student", "twin_teacher")


def roi_energy(prediction: torch.Tensor, roi: torch.Tensor) -> torch.Tensor:
    """Second-order energy inside ``roi`` of a background-normalized prediction: (B, 1, H, W) -> (B,).

    Example: a tilted plane has no energy in its ROI, whatever its scale.

    >>> ramp = torch.arange(32.0).repeat(32, 1)[None, None]
    >>> roi = torch.zeros(1, 1, 32, 32, dtype=torch.bool)
    >>> roi[..., 14:18, 14:18] = True
    >>> print(round(float(roi_energy(ramp, roi)), 4), round(float(roi_energy(100 * ramp + 7, roi)), 4))
    0.0 0.0
    """
    background = G.background_mask(roi, 4)
    flat = prediction.flatten(1)
    keep = background.flatten(1)
    # background median and mean absolute deviation, batched with masked entries pushed aside
    values = torch.where(keep, flat, torch.full_like(flat, float("nan")))
    median = values.nanmedian(dim=1).values
    mad = (values - median[:, None]).abs().nanmean(dim=1).clamp_min(1e-6)
    z = (prediction - median.view(-1, 1, 1, 1)) / mad.view(-1, 1, 1, 1)
    return G.masked_mean(G.second_order(z), roi)


def selectivity_scores(sums: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``paint_kept``, ``twin_kept``, ``selective`` and ``selectivity_pp`` from the summed energies (module docstring).

    Example: a student that keeps a quarter of the paintings' energy and all of the twins'.

    >>> sums = {"paint_student": 1.0, "paint_teacher": 4.0, "twin_student": 3.0, "twin_teacher": 3.0}
    >>> scores = selectivity_scores({name: torch.tensor(value) for name, value in sums.items()})
    >>> {name: round(float(value), 4) for name, value in scores.items()}
    {'paint_kept': 0.25, 'twin_kept': 1.0, 'selective': 0.25, 'selectivity_pp': 75.0}
    """
    paint_kept = sums["paint_student"] / sums["paint_teacher"].clamp_min(1e-12)
    twin_kept = sums["twin_student"] / sums["twin_teacher"].clamp_min(1e-12)
    return {"paint_kept": paint_kept, "twin_kept": twin_kept, "selective": paint_kept + (1.0 - twin_kept).abs(),
            "selectivity_pp": 100.0 * (twin_kept - paint_kept)}


__all__ = ["ENERGIES", "roi_energy", "selectivity_scores"]
