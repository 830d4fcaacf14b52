"""Helpers the geometry tests share, as fixtures (tests take them by name: no conftest import)."""

import numpy as np
import pytest
import torch

torch.set_num_threads(1)


def masked_values(x, mask, i):
    """The values of sample ``i`` of ``x`` (B, 1, H, W) under its mask, as a numpy vector."""
    return x[i, 0].detach().numpy()[mask[i, 0].numpy().astype(bool)]


def blob_masks(batch=2, height=24, width=30):
    """(B, 1, H, W) bool masks: a block and a corner piece touching the border, then sparse specks."""
    rng = np.random.default_rng(5)
    masks = np.zeros((batch, 1, height, width), bool)
    masks[0, 0, 5:12, 8:20] = True
    masks[0, 0, 0:3, 26:30] = True  # touching the border
    masks[1, 0] = rng.random((height, width)) < 0.03
    return masks


@pytest.fixture(name="masked_values")
def masked_values_fixture():
    """The :func:`masked_values` helper."""
    return masked_values


@pytest.fixture(name="blob_masks")
def blob_masks_fixture():
    """The :func:`blob_masks` helper."""
    return blob_masks
