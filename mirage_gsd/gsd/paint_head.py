"""A training-only paint-vs-real probe on the student's features (beyond the paper: plain GSD flattens paintings and their real twins alike).

GSD alone learns "flatten what looks like an object": a painting and its real twin look alike to
the student, so both are flattened (selectivity near 0 in the world study). The world's paint
carries cues a small CNN separates at 100% (texture through the paint, an outline, no cast
shadow); this probe asks the student's own features to separate them too. A 1x1 convolution on
the feature map the backbone names (:meth:`~backbones.base.DepthBackbone.probe_features`) gives a
logit per pixel, trained with a balanced binary cross-entropy on two labels:

- **paint** (1): the ROI of an illusion image (the painted surface);
- **real** (0): the real-object mask of the image (``<view>_objects``: a paired twin's objects and
  the real objects of the painted scene itself, :mod:`mirage_gsd.gsd.data.paired`).

Pixels with neither label are ignored. Its gradient reaches the student's LoRA through the
features, so the depth head can use what separates paint from real. The probe is not part of the
student: exports, the test loop and inference never see it (no added inference cost), and with
``model.paint_probe: 0`` (the default, the paper's recipe) it does not exist.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from mirage_gsd.gsd.selective import FeatureTap


class PaintProbe(nn.Module):
    """Per-pixel paint-vs-real logits from a backbone feature map, captured by a forward hook.

    ``features``: the module whose output (B, C, h, w) is probed; ``channels``: its C. Only calls
    made inside :meth:`capturing` are kept (the LoRA teacher is the same network with its adapters
    off, so its forward passes the same module).
    """

    def __init__(self, features: nn.Module, channels: int):
        super().__init__()
        self.classifier = nn.Conv2d(channels, 1, kernel_size=1)
        # the tap holds no module: the hooked one belongs to the student
        self._tap = FeatureTap(features)

    def capturing(self, key: str):
        """Keep the feature map of the forward pass run inside this block under ``key`` (a view)."""
        return self._tap.capturing(key)

    def take(self, key: str) -> torch.Tensor:
        """The feature map captured under ``key`` (once)."""
        return self._tap.take(key)

    def loss(self, features: torch.Tensor, roi: torch.Tensor, objects: torch.Tensor,
             is_negative: torch.Tensor) -> torch.Tensor:
        """Balanced BCE: mean over paint pixels + mean over real pixels, halved (0 where a class is absent).

        ``roi``, ``objects`` (B, 1, H, W) at the view's size; ``is_negative`` (B,): no paint there.
        """
        logits = F.interpolate(self.classifier(features), size=roi.shape[-2:], mode="bilinear", align_corners=False)
        logits = logits.float()
        paint = (roi > 0.5) & ~is_negative.view(-1, 1, 1, 1).to(roi.device)
        real = (objects > 0.5) & ~paint
        total = logits.new_zeros(())
        for mask, target in ((paint, 1.0), (real, 0.0)):
            if mask.any():
                values = logits[mask]
                total = total + 0.5 * F.binary_cross_entropy_with_logits(values, torch.full_like(values, target))
        return total


__all__ = ["PaintProbe"]
