"""Every op's shape check on entry, check_map itself, and batched calls equal per-sample calls."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mirage_gsd import geometry as G

MAP = torch.rand(2, 1, 12, 14)
MASK = torch.rand(2, 1, 12, 14) > 0.5
BAD = torch.rand(2, 12, 14)  # (B, H, W): the channel axis is missing

SHAPE_CALLS = {
    "second_differences": lambda: G.second_differences(BAD),
    "second_order": lambda: G.second_order(BAD),
    "masked_count": lambda: G.masked_count(BAD > 0.5),
    "masked_mean.x": lambda: G.masked_mean(BAD, MASK),
    "masked_std.x": lambda: G.masked_std(BAD, MASK),
    "masked_quantile.x": lambda: G.masked_quantile(BAD, MASK, 0.5),
    "masked_quantile.mask": lambda: G.masked_quantile(MAP, BAD > 0.5, 0.5),
    "top_share_sum": lambda: G.top_share_sum(BAD, MASK),
    "mean_above_quantile": lambda: G.mean_above_quantile(BAD, MASK),
    "top_sum_and_upper_mean.mask": lambda: G.top_sum_and_upper_mean(MAP, BAD > 0.5),
    "quantile_normalize.x": lambda: G.quantile_normalize(BAD, MASK),
    "quantile_normalize.mask": lambda: G.quantile_normalize(MAP, BAD > 0.5),
    "dilate": lambda: G.dilate(BAD > 0.5, 3),
    "background_mask": lambda: G.background_mask(BAD > 0.5),
    "boundary_masks": lambda: G.boundary_masks(BAD > 0.5),
    "edge_seam.ring": lambda: G.edge_seam(BAD > 0.5, MAP),
    "edge_seam.response": lambda: G.edge_seam(MASK, BAD),
    "masked_smooth.x": lambda: G.masked_smooth(BAD, MASK),
    "background_zstats.x": lambda: G.background_zstats(BAD, MASK),
    "background_zstats.background": lambda: G.background_zstats(MAP, BAD > 0.5),
    "resample_to_crop": lambda: G.resample_to_crop(BAD, torch.tensor([[0, 0, 4, 4]] * 2), torch.tensor([[8, 8]] * 2), (3, 3)),
    "fit_planes.z": lambda: G.fit_planes(BAD, MAP),
    "fit_planes.weights": lambda: G.fit_planes(MAP, BAD),
}

# a (B, H, W) mask next to a good map: flatten(1) gives the same length, so only a check catches it
MASK_ONLY_CALLS = {
    "masked_mean.mask": (lambda: G.masked_mean(MAP, BAD > 0.5), r"\(B, 1, H, W\)"),
    "masked_std.mask": (lambda: G.masked_std(MAP, BAD > 0.5), r"\(B, 1, H, W\)"),
    "masked_smooth.mask": (lambda: G.masked_smooth(MAP, BAD > 0.5), r"\(B, 1, H, W\)"),
}


@pytest.mark.parametrize("name", sorted(SHAPE_CALLS))
def test_functions_reject_a_map_without_channel_axis(name):
    with pytest.raises(ValueError, match=r"\(B, 1, H, W\)|\(B, K, H, W\)"):
        SHAPE_CALLS[name]()


def test_check_map_refuses_integer_maps_only_when_asked():
    G.check_map(torch.ones(1, 1, 2, 2, dtype=torch.long), "depth")  # shape only: the losses' masks may be ints
    with pytest.raises(ValueError, match=r"^depth must be a float tensor, got torch.int64$"):
        G.check_map(torch.ones(1, 1, 2, 2, dtype=torch.long), "depth", floating=True)
    with pytest.raises(ValueError, match=r"^depth must be a \(B, 1, H, W\) tensor, got \(1, 2, 2\)$"):
        G.check_map(torch.ones(1, 2, 2), "depth", floating=True)


@pytest.mark.parametrize("name", sorted(MASK_ONLY_CALLS))
def test_functions_reject_a_mask_without_channel_axis(name):
    call, message = MASK_ONLY_CALLS[name]
    with pytest.raises(ValueError, match=message):
        call()


def _per_sample_equal(batched, single_calls):
    for i, single in enumerate(single_calls):
        for got, want in zip(batched, single, strict=True):
            np.testing.assert_allclose(got[i : i + 1].numpy(), want.numpy(), rtol=1e-12, atol=1e-12)


def test_batched_calls_equal_per_sample_calls(blob_masks):
    rng = np.random.default_rng(13)
    x = torch.from_numpy(rng.normal(size=(3, 1, 18, 21)))
    masks = torch.from_numpy(blob_masks(3, 18, 21))
    masks[2, 0, 2:9, 3:15] = True
    sample = lambda t, i: t[i : i + 1]

    def ops(x, m):
        parts = G.boundary_masks(m)
        edge, seam = G.edge_seam(parts["ring"], G.second_order(x))
        mu, sigma = G.background_zstats(x, parts["background"])
        top, upper = G.top_sum_and_upper_mean(G.second_order(x), m)
        return (G.second_order(x), G.masked_quantile(x, m, [0.1, 0.5, 0.9]), top, upper,
                G.quantile_normalize(x, m), parts["ring"], parts["guard"], edge, seam,
                G.masked_smooth(x, seam), mu, sigma, G.masked_mean(x, m), G.masked_std(x, m),
                G.fit_planes(x, torch.cat([parts["ring"], seam], 1).double()))

    batched = ops(x, masks)
    _per_sample_equal(batched, [ops(sample(x, i), sample(masks, i)) for i in range(3)])

    boxes = torch.tensor([[2, 1, 30, 20], [0, 0, 40, 30], [10, 5, 21, 18]])
    sizes = torch.tensor([[42, 36], [40, 30], [21, 18]])
    out = G.resample_to_crop(x, boxes, sizes, (5, 7))
    for i in range(3):
        single = G.resample_to_crop(sample(x, i), boxes[i : i + 1], sizes[i : i + 1], (5, 7))
        np.testing.assert_allclose(out[i : i + 1].numpy(), single.numpy(), rtol=1e-12, atol=1e-12)
