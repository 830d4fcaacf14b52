"""The score panels (what the validation pictures draw): teacher and student in one colour range,
L as the score sees it, dark tiles for a flat prediction, every tile titled with a labelled colour
bar per map kind, small maps enlarged by whole pixels and large ones shrunk."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mirage_gsd.benchmark import score_panels
from mirage_gsd.benchmark.score_panels import draw_panels, panel_layout, panel_shape, panel_tiles, second_order_maps

SIZE = (42, 56)  # the tiny run's crop and full predictions


def tiles(panel: np.ndarray) -> np.ndarray:
    return panel_tiles(panel, *SIZE)


def test_teacher_and_student_share_the_colour_range():
    generator = torch.Generator().manual_seed(0)
    roi = torch.zeros(1, 1, *SIZE)
    roi[..., 10:30, 12:40] = 1
    teacher = tuple(torch.randn(1, 1, *SIZE, generator=generator) for _ in range(2))
    student = (teacher[0], teacher[1] * 2.0)  # the crop view twice the teacher's
    (panel,) = draw_panels(torch.rand(1, 3, *SIZE, generator=generator), torch.rand(1, 3, 60, 80, generator=generator),
                           torch.tensor([[8.0, 6.0, 48.0, 36.0]]), torch.tensor([[80.0, 60.0]]), roi,
                           torch.ones(1, 1, 60, 80), teacher, student)
    drawn = tiles(panel)
    assert panel.shape == panel_shape(*SIZE)
    assert np.array_equal(drawn[1, 1], drawn[1, 2])  # equal full-view predictions: equal tiles
    # one range for both: a range per map would draw x and 2x alike (the 2-98% stretch is scale-free)
    assert not np.array_equal(drawn[0, 1], drawn[0, 2])
    # L as the score sees it: a scale change of the prediction leaves L(QN(x)) unchanged
    responses = second_order_maps(torch.cat([teacher[1], student[1]]), roi)
    assert torch.allclose(responses[0], responses[1], atol=1e-9)
    assert np.array_equal(drawn[0, 3], drawn[0, 4])


def test_a_flat_prediction_draws_dark_second_order_tiles():
    roi = torch.zeros(1, 1, *SIZE)
    roi[..., 5:35, 5:50] = 1
    # QN gives zeros, L = 1e-6 everywhere: a colour range fitted to that would light every pixel up
    flat = torch.full((1, 1, *SIZE), 2.0, dtype=torch.float64)
    (panel,) = draw_panels(torch.rand(1, 3, *SIZE), torch.rand(1, 3, *SIZE), torch.tensor([[0.0, 0.0, 56.0, 42.0]]),
                           torch.tensor([[56.0, 42.0]]), roi, roi, (flat, flat), (flat, flat))
    assert tiles(panel)[:, 3:].max() < 20  # inferno's dark end


def _instance(generator: torch.Generator, size: tuple[int, int] = SIZE):
    """draw_panels' arguments for one random instance whose full image is 60x80."""
    roi = torch.zeros(1, 1, *size)
    roi[..., size[0] // 4:3 * size[0] // 4, size[1] // 5:4 * size[1] // 5] = 1
    teacher = tuple(torch.randn(1, 1, *size, generator=generator) for _ in range(2))
    student = tuple(0.5 * t + 0.1 * torch.randn(1, 1, *size, generator=generator) for t in teacher)
    return (torch.rand(1, 3, *size, generator=generator), torch.rand(1, 3, 60, 80, generator=generator),
            torch.tensor([[8.0, 6.0, 48.0, 36.0]]), torch.tensor([[80.0, 60.0]]), roi, torch.ones(1, 1, 60, 80),
            teacher, student)


def test_every_tile_is_titled_and_each_map_kind_has_a_labelled_colour_bar(monkeypatch):
    said = []
    monkeypatch.setattr(score_panels, "_put_text", lambda canvas, text, left, baseline: said.append((text, left, baseline)))
    arguments = _instance(torch.Generator().manual_seed(3))
    (panel,) = draw_panels(*arguments, ids=["0007_c2"])
    texts = [text for text, *_ in said]
    assert "0007_c2: teacher vs student" in texts
    for title in ("image", "teacher depth", "student depth", "depth", "teacher L", "student L", "L", "crop", "full", "view"):
        assert title in texts, title
    assert any("second-order" in text for text in texts)
    assert any("crop box (cyan)" in text for text in texts)
    layout = panel_layout(*SIZE)
    height = layout.tile[0]
    for row, view in enumerate((1, 0)):  # crop row: the crop predictions; full row: the full ones
        (top, left), (l_top, l_left) = layout.bars[row]
        # a bar runs its colormap from the top of the range (first pixel) to the bottom (last)
        for colormap, (bar_top, bar_left) in ((score_panels.DEPTH_COLORMAP, (top, left)),
                                              (score_panels.SECOND_ORDER_COLORMAP, (l_top, l_left))):
            bar = panel[bar_top:bar_top + height, bar_left + score_panels.BAR_WIDTH // 2]
            table = score_panels.colour_table(colormap)[0]
            assert np.array_equal(bar[0], table[255])
            assert np.array_equal(bar[-1], table[0])
        # the depth bar's labels are the row's 2-98% range over teacher and student
        ticks = sorted(float(text) for text, x, y in said
                       if x == left + score_panels.BAR_WIDTH + 5 and top <= y <= top + height)
        shown = torch.cat([arguments[6][view], arguments[7][view]]).numpy()
        assert ticks == pytest.approx(np.quantile(shown, [0.02, 0.98]), rel=0.01)
        l_ticks = [text for text, x, y in said if x == l_left + score_panels.BAR_WIDTH + 5 and l_top <= y <= l_top + height]
        assert len(l_ticks) == 3
        assert "0" in l_ticks
    monkeypatch.undo()
    (drawn,) = draw_panels(*arguments, ids=["0007_c2"])
    first_tile_top = layout.tiles[0][0][0]
    assert (drawn[:first_tile_top] < 100).any()  # the titles are ink on the PNG, not only calls


def test_small_maps_are_enlarged_by_whole_pixels_and_full_size_ones_shrunk():
    assert panel_layout(42, 56).tile == (84, 112)
    assert panel_layout(96, 128).tile == (96, 128)
    assert panel_layout(480, 640).tile == (192, 256)
    height, width, _ = panel_shape(480, 640)
    assert height <= 480
    assert width <= 1600
    (panel,) = draw_panels(*_instance(torch.Generator().manual_seed(4)))
    teacher_depth = tiles(panel)[0, 1]
    assert np.array_equal(teacher_depth, np.repeat(np.repeat(teacher_depth[::2, ::2], 2, 0), 2, 1))  # nearest, no smoothing
