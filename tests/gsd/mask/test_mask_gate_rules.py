"""The mask's gate and network rules (mirage_gsd/gsd/mask/network.py, geometry.soften_mask): a
region-relative gate grows with the detected region, ``inside`` keeps the region whole, gates written
by older versions load, the one gate grid, multi-scale looking, and an image's aspect kept."""

import math

import torch

from mirage_gsd import geometry as G
from mirage_gsd.gsd.mask.network import (
    GRID_DILATIONS,
    GRID_SHARES,
    GRID_SIGMAS,
    GRID_THRESHOLDS,
    GateSettings,
    MaskUNet,
    complete_gate_buffer,
    gate_grid,
    load_mask_network,
    save_mask,
)


def _square(side: int, size: int = 96) -> torch.Tensor:
    mask = torch.zeros(1, 1, size, size)
    start = (size - side) // 2
    mask[..., start : start + side, start : start + side] = 0.9
    return mask


def _reach(gate: torch.Tensor, side: int, size: int = 96) -> int:
    """How many pixels past the square's edge the gate is still above 0.5 (along the middle row)."""
    row = gate[0, 0, size // 2]
    start = (size - side) // 2
    outside = row[: start].flip(0)
    return int((outside > 0.5).sum())


def test_a_region_relative_gate_grows_with_the_region():
    settings = GateSettings(0.5, 1, 0.0, hard=True, dilation_share=0.4, sigma_share=0.0)
    small, large = _square(10), _square(40)
    reach_small, reach_large = _reach(settings.soften(small), 10), _reach(settings.soften(large), 40)
    # dilation = 1 + 0.4 * sqrt(area) (made odd): 5 px -> 2 each side; 17 px -> 8 each side
    assert (reach_small, reach_large) == (2, 8)
    fixed = GateSettings(0.5, 5, 0.0, hard=True)
    assert _reach(fixed.soften(small), 10) == _reach(fixed.soften(large), 40) == 2


def test_inside_keeps_the_detected_region_whole_under_the_blur():
    mask = _square(30)
    blurred = G.soften_mask(mask, 1, 3.0, floor=0.5, hard=True)
    kept = G.soften_mask(mask, 1, 3.0, floor=0.5, hard=True, inside=True)
    region = mask >= 0.5
    assert float(blurred[region].min()) < 0.9  # a blur alone lets the teacher back in at the region's edge
    assert float(kept[region].min()) == 1.0
    assert torch.all(kept >= blurred)


def test_gate_buffers_of_every_version_load():
    new = GateSettings(0.4, 5, 2.0, True, 0.3, 0.1, True)
    assert GateSettings.from_values(new.values()) == new
    old_soft = complete_gate_buffer({"gate_settings": torch.tensor([0.4, 5.0, 2.0], dtype=torch.float64)}, "gate_settings")
    assert GateSettings.from_values(old_soft["gate_settings"].tolist()) == GateSettings(0.4, 5, 2.0)
    old_hard = complete_gate_buffer({"gate_settings": torch.tensor([0.4, 5.0, 2.0, 1.0], dtype=torch.float64)}, "gate_settings")
    assert GateSettings.from_values(old_hard["gate_settings"].tolist()) == GateSettings(0.4, 5, 2.0, True)


def test_the_one_grid_holds_soft_hard_and_region_relative_gates():
    grid = gate_grid()
    fixed = len(GRID_THRESHOLDS) * len(GRID_DILATIONS) * len(GRID_SIGMAS)
    assert len(grid) == 2 * fixed + len(GRID_SHARES) * len(GRID_THRESHOLDS)
    assert len(set(grid)) == len(grid)
    relative = [g for g in grid if g.dilation_share]
    assert all(g.hard and g.inside for g in relative)
    soft_only = gate_grid(hard=(False,))
    assert len(soft_only) == fixed
    assert not any(g.hard or g.dilation_share for g in soft_only)


def test_multiscale_looking_takes_the_largest_answer_and_travels_with_the_mask(tmp_path):
    torch.manual_seed(0)
    single = MaskUNet(widths=(4, 8), input_size=(48, 64)).eval()
    both = MaskUNet(widths=(4, 8), input_size=(48, 64), scales=(1.0, 0.5)).eval()
    both.load_state_dict(single.state_dict())
    images = torch.rand(2, 3, 48, 64)
    with torch.no_grad():
        one, two = single.grid_probability(images), both.grid_probability(images)
        half = torch.sigmoid(torch.nn.functional.interpolate(
            single._logits(torch.nn.functional.interpolate(images, (24, 32), mode="bilinear", antialias=True)),
            (48, 64), mode="bilinear"))
    torch.testing.assert_close(two, torch.maximum(one, half))
    save_mask(both, tmp_path / "m")
    assert load_mask_network(tmp_path / "m").scales == (1.0, 0.5)


def test_an_image_of_another_aspect_keeps_its_aspect():
    network = MaskUNet(widths=(4, 8, 8), input_size=(96, 128))
    assert network.processed_size(192, 256) == (96, 128)  # the trained aspect: the input size
    h, w = network.processed_size(1080, 1920)
    assert h % 4 == 0
    assert w % 4 == 0
    assert abs(w / h - 1920 / 1080) < 0.06
    assert abs(h * w - 96 * 128) / (96 * 128) < 0.1
    with torch.no_grad():
        assert network(torch.rand(1, 3, 108, 192)).shape[-2:] == network.processed_size(108, 192)
        assert network.probability(torch.rand(1, 3, 108, 192)).shape[-2:] == (108, 192)
    assert math.isclose(1920 / 1080, w / h, rel_tol=0.06)
