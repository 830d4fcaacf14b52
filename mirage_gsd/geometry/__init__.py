"""Pure tensor ops behind the scores and the loss.

Every function takes and returns tensors, batched as ``(B, 1, H, W)`` maps with ``(B, 1, H, W)``
masks (bool or {0, 1} float), does no I/O and keeps no state. Per-sample reductions over masked
pixels are done by sorting with the masked-out entries pushed to the end, so a batch needs no
per-sample Python loop and no host sync.

One module per kind of op, each importing only those before it in this list: ``checks`` (shape
checks, mask conversions, when a host read is free), ``second_order``, ``reductions`` (masked means,
spreads, quantiles), ``morphology`` (dilations, ring/guard/edge/seam, masked smoothing), ``samples``
(pixel lists), ``normalization``, ``resampling`` (full view into the crop box), ``planes`` (ring-plane
fits), ``gate`` (the mirage mask's gate). Every public name is importable from ``mirage_gsd.geometry``.
"""

from mirage_gsd.geometry import checks
from mirage_gsd.geometry.checks import EPS_L, as_bool, check_map, host_reads_are_free, mask_to_bool, mask_to_float
from mirage_gsd.geometry.gate import gate_answers, gated_blend, ring_plane_fill, soften_mask
from mirage_gsd.geometry.morphology import (
    background_mask,
    binary_dilate,
    boundary_masks,
    boundary_regions,
    dilate,
    edge_seam,
    edge_seam_regions,
    gaussian_kernel1d,
    grey_dilate,
    masked_smooth,
)
from mirage_gsd.geometry.normalization import MIN_DEPTH, background_zstats, to_disparity, zscore
from mirage_gsd.geometry.planes import eval_planes, fit_planes, fit_planes_at, pixel_coords
from mirage_gsd.geometry.reductions import (
    flat_masked_mean,
    masked_count,
    masked_mean,
    masked_quantile,
    masked_std,
    mean_above_quantile,
    quantile_normalize,
    sample_quantiles,
    top_share_sum,
    top_sum_and_upper_mean,
)
from mirage_gsd.geometry.resampling import crop_pair, resample_to_crop, zoom
from mirage_gsd.geometry.samples import mask_samples, masked_smooth_at, put_samples, sample_coords, take_samples
from mirage_gsd.geometry.second_order import second_differences, second_order

__all__ = [
    "EPS_L",
    "MIN_DEPTH",
    "as_bool",
    "background_mask",
    "background_zstats",
    "binary_dilate",
    "boundary_masks",
    "boundary_regions",
    "check_map",
    "crop_pair",
    "dilate",
    "grey_dilate",
    "edge_seam",
    "edge_seam_regions",
    "eval_planes",
    "fit_planes",
    "fit_planes_at",
    "flat_masked_mean",
    "gate_answers",
    "gated_blend",
    "gaussian_kernel1d",
    "host_reads_are_free",
    "mask_samples",
    "mask_to_bool",
    "mask_to_float",
    "masked_count",
    "masked_mean",
    "masked_quantile",
    "masked_smooth",
    "masked_smooth_at",
    "masked_std",
    "mean_above_quantile",
    "pixel_coords",
    "put_samples",
    "quantile_normalize",
    "resample_to_crop",
    "ring_plane_fill",
    "sample_coords",
    "sample_quantiles",
    "second_differences",
    "second_order",
    "soften_mask",
    "take_samples",
    "to_disparity",
    "top_share_sum",
    "top_sum_and_upper_mean",
    "zoom",
    "zscore",
    "checks",
]
