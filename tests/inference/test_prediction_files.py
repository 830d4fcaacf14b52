"""What ``predict`` writes for a photo: the 16-bit encoding and its decode rule, the preview's colours
(matplotlib's own, band by band), and the mirage mask's files beside the depth."""

import json

import matplotlib
import numpy as np
import pytest
import torch

from mirage_gsd.inference import prediction_files
from mirage_gsd.inference.prediction_files import colorize, to_uint16, write_prediction


def test_uint16_spans_the_range_and_decodes_within_half_a_step():
    values = np.linspace(-2.0, 5.0, 7 * 9, dtype=np.float32).reshape(7, 9) ** 2
    png, low, high = to_uint16(values)
    assert png.dtype == np.uint16
    assert png.min() == 0
    assert png.max() == 65535
    assert (low, high) == (float(values.min()), float(values.max()))
    decoded = low + png / 65535.0 * (high - low)
    assert np.abs(decoded - values).max() <= 0.5 * (high - low) / 65535.0 * 1.0001
    flat, low, high = to_uint16(np.full((3, 4), 2.5, np.float32))
    assert not flat.any()
    assert low == high == 2.5


def test_colorize_gives_matplotlibs_colours_band_by_band(monkeypatch):
    monkeypatch.setattr(prediction_files, "COLORIZE_BAND_ROWS", 3)  # 8 rows: three bands, the last short
    values = np.random.default_rng(0).uniform(-0.2, 1.2, (8, 5)).astype(np.float32)
    values[0, :3] = (0.0, 1.0, np.nan)
    expected = (matplotlib.colormaps["inferno"](np.clip(values, 0, 1))[..., :3] * 255.0 + 0.5).astype(np.uint8)
    np.testing.assert_array_equal(colorize(values, "inferno"), expected)


def test_a_mirage_mask_and_its_gate_are_written_beside_the_depth(tmp_path):
    prediction = torch.rand(1, 6, 8)
    mask, gate = torch.rand(1, 6, 8), torch.rand(1, 6, 8)
    write_prediction(tmp_path, prediction, "sub/photo.png", who="student", prediction_type="disparity",
                     mask=mask, gate=gate, threshold=0.3)
    np.testing.assert_array_equal(np.load(tmp_path / "raw" / "sub" / "photo.npy"), prediction[0].numpy())
    np.testing.assert_array_equal(np.load(tmp_path / "mask" / "sub" / "photo.npy"), mask[0].numpy())
    np.testing.assert_array_equal(np.load(tmp_path / "gate" / "sub" / "photo.npy"), gate[0].numpy())
    sidecar = json.loads((tmp_path / "depth" / "sub" / "photo.json").read_text())
    assert sidecar["who"] == "student"
    assert sidecar["gate_threshold"] == 0.3
    assert "gated" in sidecar
    assert sidecar["mirage_mask"] == "mask/sub/photo.png"
    assert sidecar["mirage_gate"] == "gate/sub/photo.png"
    for folder in ("depth", "preview", "second_order", "mask", "gate"):
        assert (tmp_path / folder / "sub" / "photo.png").is_file(), folder
    with pytest.raises(ValueError, match="other.png: mask"):
        write_prediction(tmp_path, prediction, "other.png", who="teacher", mask=torch.rand(1, 3, 4))
