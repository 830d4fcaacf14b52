"""The one inference path: ``predict``, the Python API and ``transformers.pipeline`` on a merged
export give the same depth for the same photo (non-4:3, and a phone JPEG with EXIF Orientation=6)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from PIL import Image, ImageOps

from mirage_gsd.gsd.lora import LoRASettings
from mirage_gsd.gsd.module import GSDModule
from mirage_gsd.inference.api import DepthModel, load_model
from mirage_gsd.inference.export import export_checkpoint
from mirage_gsd.io import load_photo, photo_size
from mirage_gsd.registry import create_backbone, list_backbones

from _paths import run_cli, save_trained_checkpoint

RELATIVE_TOLERANCE = 1e-3
EXIF_ORIENTATION = 0x0112


def photo_pixels(height: int, width: int, seed: int) -> np.ndarray:
    """A smooth ramp with noise: a photo the tiny model gives a varied depth map for."""
    rng = np.random.default_rng(seed)
    ramp = np.linspace(0, 200, width)[None, :, None] + np.linspace(0, 50, height)[:, None, None]
    return (ramp + rng.integers(0, 40, (height, width, 3))).clip(0, 255).astype(np.uint8)


def save_jpeg(path: Path, pixels: np.ndarray, orientation: int | None = None) -> Path:
    image = Image.fromarray(pixels)
    if orientation is None:
        image.save(path, quality=95)
    else:
        exif = Image.Exif()
        exif[EXIF_ORIENTATION] = orientation
        image.save(path, quality=95, exif=exif)
    return path


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny dpt_dinov2 student with non-zero LoRA, its checkpoint (as the CLI writes it) and export."""
    root = tmp_path_factory.mktemp("api")
    module = GSDModule(backbone="dpt_dinov2", lora=LoRASettings(r=4, alpha=8))
    ckpt = save_trained_checkpoint(module, root / "adapter.ckpt")
    export = root / "export"
    export_checkpoint(ckpt, export)
    config = root / "predict.yaml"
    config.write_text(yaml.safe_dump({"model": {"backbone": "dpt_dinov2"}, "trainer": {"accelerator": "cpu",
                                      "default_root_dir": str(root / "runs")}}))
    (root / "photos").mkdir()
    photos = {
        # 90 x 150 (3:5) and a phone JPEG stored 150 wide x 90 high, shown upright (90 wide x 150 high)
        "wide": save_jpeg(root / "photos" / "wide.jpg", photo_pixels(90, 150, seed=0)),
        "rotated": save_jpeg(root / "photos" / "rotated.jpg", photo_pixels(90, 150, seed=1), orientation=6),
    }
    return root, ckpt, export, config, photos, module.eval()


@pytest.fixture(scope="module")
def predict_out(trained) -> Path:
    """``predict``'s output folder for both photos: one command for the two (each photo is its own
    batch at its own size), not one each."""
    root, ckpt, _, config, photos, _ = trained
    out = root / "predicted"
    run_cli(["predict", "--config", str(config), "--ckpt_path", str(ckpt), "--data.predict_root",
             str(photos["wide"].parent), "--writer.out", str(out)])
    assert sorted(p.name for p in (out / "raw").iterdir()) == sorted(f"{photo.stem}.npy" for photo in photos.values())
    return out


@pytest.mark.parametrize("orientation", range(1, 9))
def test_load_photo_turns_every_exif_orientation_like_pil(tmp_path, orientation):
    stored = photo_pixels(5, 7, seed=orientation)
    path = tmp_path / "photo.png"  # lossless, so pixels compare exactly
    exif = Image.Exif()
    exif[EXIF_ORIENTATION] = orientation
    Image.fromarray(stored).save(path, exif=exif)
    expected = np.asarray(ImageOps.exif_transpose(Image.open(path)).convert("RGB"))
    got = load_photo(path)
    assert got.dtype == np.float32
    assert got.shape == expected.shape
    np.testing.assert_array_equal(np.round(got * 255).astype(np.uint8), expected)
    assert photo_size(path) == expected.shape[:2]


@pytest.mark.parametrize("name", ["wide", "rotated"])
def test_predict_api_and_transformers_pipeline_agree(trained, predict_out, name):
    from transformers import pipeline

    _, ckpt, export, _, photos, _ = trained
    photo = photos[name]
    predicted = np.load(predict_out / "raw" / f"{photo.stem}.npy")
    upright = np.asarray(ImageOps.exif_transpose(Image.open(photo)))
    assert predicted.shape == upright.shape[:2]  # at the photo's resolution, as a viewer shows it

    reference = pipeline("depth-estimation", model=str(export))(str(photo))["predicted_depth"].numpy()
    assert reference.shape == predicted.shape
    np.testing.assert_allclose(predicted, reference, rtol=RELATIVE_TOLERANCE, atol=1e-6)

    for source in (ckpt, export):
        np.testing.assert_allclose(load_model(source).infer(photo), predicted, rtol=1e-5, atol=1e-6)
    # an array in gives the same as its file
    np.testing.assert_allclose(load_model(export)(upright), predicted, rtol=1e-5, atol=1e-6)


def test_ignoring_the_aspect_or_the_orientation_would_be_caught(trained):
    # the agreement above is not trivial: the old square resize and the stored pixels both differ
    root, _, export, _, photos, _ = trained
    model = load_model(export)
    upright = model.infer(photos["rotated"])
    stored = np.asarray(Image.open(photos["rotated"]))
    sideways = model.infer(stored)
    assert sideways.shape == upright.shape[::-1]
    pixels = torch.from_numpy(np.array(Image.open(photos["wide"]))).permute(2, 0, 1)[None].float() / 255
    with torch.no_grad():  # the old predict: every photo squashed to the config's 48 x 64, then stretched back
        squashed = model.network(torch.nn.functional.interpolate(pixels, size=(48, 64), mode="bilinear"))
    squashed_depth = torch.nn.functional.interpolate(squashed, size=(90, 150), mode="bilinear")[0, 0].numpy()
    wide = model.infer(photos["wide"])
    assert np.abs(squashed_depth - wide).max() > 10 * RELATIVE_TOLERANCE * np.abs(wide).max()


def test_teacher_and_plugin_by_name(trained):
    root, ckpt, _, _, photos, module = trained
    teacher = load_model(ckpt, who="teacher").infer(photos["wide"])
    student = load_model(ckpt).infer(photos["wide"])
    assert np.abs(teacher - student).max() > 1e-3  # the adapters change the prediction
    # the plugin by name with no weights is the same tiny random base as the checkpoint's teacher
    plugin = load_model("dpt_dinov2")
    assert isinstance(plugin, DepthModel)
    assert plugin.output == "disparity"
    np.testing.assert_allclose(plugin.infer(photos["wide"]), teacher, rtol=1e-5, atol=1e-6)


def test_unknown_source_names_itself(tmp_path):
    with pytest.raises(FileNotFoundError, match="no_such_model"):
        load_model("no_such_model")
    with pytest.raises(FileNotFoundError, match="mirage_export.json"):
        load_model(tmp_path)


@pytest.mark.parametrize("name", list_backbones())
def test_every_backbone_gives_depth_at_the_photo_size_through_its_own_rule(name):
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        adapter = create_backbone(name).eval()
    photos = torch.rand(2, 3, 50, 74, generator=torch.Generator().manual_seed(2))  # not a multiple of 14 or 8
    depth, native = adapter.infer(photos)
    assert depth.shape == (2, 1, 50, 74)
    assert native.shape[:2] == (2, 1)
    with torch.no_grad():
        own = adapter(photos)  # the adapter's own resize back to the input size (bilinear)
    scale = float(own.abs().max())
    if name == "dpt_dinov2":  # bicubic like transformers' pipeline: close to the bilinear, not equal
        assert tuple(native.shape[-2:]) == adapter.processed_size(50, 74)
        assert 0 < float((depth - own).abs().max()) < 0.05 * scale
    else:
        torch.testing.assert_close(depth, own, rtol=1e-5, atol=1e-6 * scale)
