"""Keep the teacher's paint-versus-real feature gap (beyond the paper; docs/world_study/selective.md).

Diagnosis (world study): at the DPT head's first convolution, the teacher's features on a painting
and on its real twin differ by 19.3% (relative) inside the ROI on the held-out pairs, and a student
trained without a term that keeps that gap loses part of it (the paired variant keeps 76%, 14.1%):
the depth decoder can tell the two apart less well. The feature level is the one the
paint probe uses (:meth:`~backbones.base.DepthBackbone.probe_features`): the fused neck's features,
the last many-channel map before the depth decoding, at about half the processed input size (the
encoder's 10x14 token grid is too coarse for a ROI of a few tokens).

- :class:`FeatureTap` keeps that module's output of the forward passes run inside ``capturing(key)``
  (the LoRA teacher is the student with its adapters off, so one hook sees both networks).
- :func:`feature_gap_stats`: per painting/twin pair, ``gap = mean_ROI ||f(paint) - f(twin)||`` (channel
  L2 per pixel, the ROI at the feature map's size, only feature pixels wholly inside it) and the
  relative gap ``gap / mean_ROI ||f(twin)||``.
- :func:`feature_gap_hinge`: ``mean_pairs relu(share - gap_S / gap_T)``: zero once the student keeps at
  least ``share`` of the teacher's gap, positive below; its gradient pushes the two images' student
  features apart, in opposite directions.
- :func:`feature_gap_rows`: the gap of a module's teacher and student on the world's held-out pairs
  and the share the student keeps (the world study's report).
"""

from __future__ import annotations

import contextlib

import torch
import torch.nn.functional as F
from torch import nn

from mirage_gsd import geometry as G


class FeatureTap:
    """Captures a module's output (B, C, h, w) under a key, only for calls inside :meth:`capturing`."""

    def __init__(self, module: nn.Module):
        self._capturing: str | None = None
        self._features: dict[str, torch.Tensor] = {}
        self._handle = module.register_forward_hook(self._hook)

    def _hook(self, module, inputs, output) -> None:
        if self._capturing is not None:
            self._features[self._capturing] = output

    @contextlib.contextmanager
    def capturing(self, key: str):
        self._capturing = key
        self._features.pop(key, None)
        try:
            yield
        finally:
            self._capturing = None

    def take(self, key: str) -> torch.Tensor:
        if key not in self._features:
            raise RuntimeError(f"FeatureTap: no features captured for {key!r}")
        return self._features.pop(key)

    def remove(self) -> None:
        self._handle.remove()


def roi_at(roi: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """A ROI (B, 1, H, W) at a feature map's ``size``: feature pixels wholly inside it, float {0, 1} (B, 1, h, w)."""
    inside = F.interpolate((roi > 0.5).float(), size=size, mode="area")
    return (inside > 0.999).float()


def feature_gap_stats(paint: torch.Tensor, twin: torch.Tensor, roi: torch.Tensor) -> dict[str, torch.Tensor]:
    """Painting/twin feature gap per pair.

    Args: ``paint``, ``twin`` (P, C, h, w) feature maps of each pair's two images; ``roi`` (P, 1, H, W)
    the painting's ROI at any size. Returns (P,) each: ``gap`` (mean ROI channel-L2 distance),
    ``relative`` (gap over the twin's mean feature norm there) and ``valid`` (a ROI at the feature size).
    """
    if paint.ndim != 4 or paint.shape != twin.shape or roi.shape[0] != paint.shape[0]:
        raise ValueError(f"feature_gap_stats: paint {tuple(paint.shape)}, twin {tuple(twin.shape)}, roi {tuple(roi.shape)}")
    paint, twin = paint.float(), twin.float()
    mask = roi_at(roi, tuple(paint.shape[-2:])).flatten(1)  # (P, h * w)
    distance = ((paint - twin).square().sum(1) + 1e-12).sqrt()  # an exact zero would have no gradient
    norm = (twin.square().sum(1) + 1e-12).sqrt()
    gap = G.flat_masked_mean(distance.flatten(1), mask)
    level = G.flat_masked_mean(norm.flatten(1), mask)
    return {"gap": gap, "relative": gap / level.clamp_min(1e-12), "valid": mask.sum(1) > 0}


def feature_gap_hinge(student_gap: torch.Tensor, teacher_gap: torch.Tensor, valid: torch.Tensor,
                      share: float = 0.5) -> torch.Tensor:
    """``mean over valid pairs of relu(share - gap_S / gap_T)``: a scalar, 0 without a valid pair."""
    valid = valid & (teacher_gap > 1e-8)
    kept = student_gap / teacher_gap.detach().clamp_min(1e-8)
    shortfall = torch.relu(share - kept) * valid.to(kept.dtype)
    return shortfall.sum() / valid.sum().clamp_min(1).to(kept.dtype)


@torch.no_grad()
def feature_gap_rows(module, data: dict, batch_size: int = 16) -> dict | None:
    """The painting-vs-twin feature gap of ``module``'s teacher and student (a ``GSDModule``) on the
    world's held-out pairs (:func:`~mirage_gsd.benchmark.world_truth.load_world_views` data: ``paint``,
    ``twin`` images and the paint's ``roi``), the world study's selectivity diagnosis.

    Returns ``{"teacher": {...}, "student": {...}, "kept": gap_S / gap_T}`` with each network's mean
    ``gap`` and ``relative`` gap over the valid pairs (:func:`feature_gap_stats`), or ``None`` where
    the backbone names no probe features."""
    probe_features = getattr(module.student, "probe_features", None)  # a network that is no DepthBackbone names none
    named = probe_features() if probe_features is not None else None
    if named is None:
        return None
    tap = FeatureTap(named[0])
    values = {who: {"gap": [], "relative": []} for who in ("teacher", "student")}
    try:
        for start in range(0, len(data["paint"]), batch_size):
            roi = data["roi"][start : start + batch_size]
            for who, net in (("teacher", module.teacher), ("student", module.student)):
                features = {}
                for view in ("paint", "twin"):
                    with tap.capturing(view):
                        net(data[view][start : start + batch_size])
                    features[view] = tap.take(view)
                stats = feature_gap_stats(features["paint"], features["twin"], roi)
                for key in ("gap", "relative"):
                    values[who][key].append(stats[key][stats["valid"]])
    finally:
        tap.remove()
    rows = {who: {key: float(torch.cat(v).mean()) for key, v in keys.items()} for who, keys in values.items()}
    rows["kept"] = rows["student"]["gap"] / max(rows["teacher"]["gap"], 1e-12)
    return rows


__all__ = ["FeatureTap", "feature_gap_hinge", "feature_gap_rows", "feature_gap_stats", "roi_at"]
