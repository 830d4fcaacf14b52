"""Bad images are errors naming the file (not grey pixels), and a run skips, counts and names them."""

from __future__ import annotations

import io as bytes_io
import re

import cv2
import numpy as np
import pytest
from PIL import Image

from mirage_gsd.io import ImageDecodeError, load_image


def _pixels(height: int = 60, width: int = 80) -> np.ndarray:
    rng = np.random.default_rng(0)
    return (rng.random((height, width, 3)) * 255).astype(np.uint8)


def _truncate(path, keep: float = 0.5):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    return path


@pytest.mark.parametrize("suffix", [".jpg", ".png"])
def test_truncated_image_is_an_error_naming_the_file(tmp_path, suffix):
    path = tmp_path / f"cut{suffix}"
    cv2.imwrite(str(path), _pixels())
    _truncate(path)
    with pytest.raises(ImageDecodeError, match="truncated") as info:
        load_image(path)
    assert str(info.value).startswith(str(path))
    assert info.value.path == path
    assert isinstance(info.value, ValueError)  # callers catching ValueError keep working


def test_opencv_alone_returns_pixels_for_a_truncated_jpeg(tmp_path):
    # the reason for the end-marker check: without it a cut JPEG trains on grey rows
    path = tmp_path / "cut.jpg"
    cv2.imwrite(str(path), _pixels())
    assert cv2.imread(str(_truncate(path)), cv2.IMREAD_UNCHANGED) is not None


def _jpeg_bytes(options: dict) -> bytes:
    image = Image.fromarray(_pixels())
    buffer = bytes_io.BytesIO()
    if options.get("thumbnail"):
        # an EXIF block holding a thumbnail JPEG: its own scan and end marker sit before the main scan
        thumbnail = bytes_io.BytesIO()
        Image.fromarray(_pixels(8, 8)).save(thumbnail, "JPEG")
        exif = Image.Exif()
        exif[0x010E] = "a scene"
        image.save(buffer, "JPEG", exif=exif.tobytes() + thumbnail.getvalue())
    else:
        image.save(buffer, "JPEG", **options)
    return buffer.getvalue()


def test_truncated_jpeg_with_a_thumbnail_is_an_error(tmp_path):
    path = tmp_path / "cut.jpg"
    path.write_bytes(_jpeg_bytes({"thumbnail": True}))
    with pytest.raises(ImageDecodeError, match="truncated"):
        load_image(_truncate(path, keep=0.8))


@pytest.mark.parametrize("options", [{}, {"progressive": True}, {"thumbnail": True}])
def test_complete_jpegs_load(tmp_path, options):
    buffer = bytes_io.BytesIO(_jpeg_bytes(options))
    path = tmp_path / "ok.jpg"
    path.write_bytes(buffer.getvalue() + b"appended trailer")  # data after EOI (motion photos) is allowed
    loaded = load_image(path)
    assert loaded.shape == (60, 80, 3)
    reference = np.asarray(Image.open(bytes_io.BytesIO(buffer.getvalue())).convert("RGB"), dtype=np.float32) / 255
    assert np.abs(loaded - reference).max() < 4 / 255  # same decode up to libjpeg's IDCT rounding


def test_complete_png_loads_exactly(tmp_path):
    path = tmp_path / "ok.png"
    pixels = _pixels()
    cv2.imwrite(str(path), pixels[:, :, ::-1])
    np.testing.assert_array_equal(load_image(path), pixels.astype(np.float32) / 255)


def test_missing_empty_and_garbage_files_are_decode_errors(tmp_path):
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "garbage.jpg").write_bytes(b"not an image at all")
    for name in ("missing.png", "empty.png", "garbage.jpg"):
        with pytest.raises(ImageDecodeError) as info:
            load_image(tmp_path / name)
        assert str(info.value).startswith(str(tmp_path / name))


# --- a run over bad data ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def bad_world(tmp_path_factory):
    """The tiny run folder with a truncated PNG and a truncated JPEG among the train scenes and
    crop boxes outside their image in val and test."""
    import json

    from _tiny_runs import make_run_folder, manifest_records

    root = tmp_path_factory.mktemp("bad")
    config = make_run_folder(root)
    records = manifest_records(config)
    train_scenes = sorted({r["scene"] for r in records if r["split"] == "train"})
    images = root / "images"
    _truncate(images / f"{train_scenes[0]}.png", keep=0.6)
    # the second train scene becomes a JPEG cut short (its annotation and manifest point to it)
    jpeg_scene = train_scenes[1]
    cv2.imwrite(str(images / f"{jpeg_scene}.jpg"), cv2.imread(str(images / f"{jpeg_scene}.png")))
    (images / f"{jpeg_scene}.png").unlink()
    _truncate(images / f"{jpeg_scene}.jpg", keep=0.6)
    annotation = json.loads((images / f"{jpeg_scene}.json").read_text())
    annotation["imagePath"] = f"{jpeg_scene}.jpg"
    (images / f"{jpeg_scene}.json").write_text(json.dumps(annotation))
    outside = {}
    for record in records:
        if record["scene"] == jpeg_scene:
            record["image"] = record["image"].replace(".png", ".jpg")
        if record["split"] in ("val", "test") and record["split"] not in outside:
            record["crop_box"] = [10, 10, 5000, 400]  # wider than any of the fixture's images
            outside[record["split"]] = record["id"]
    manifest = root / "instances.jsonl"
    manifest.write_text("".join(json.dumps({k: r[k] for k in ("id", "scene", "image", "annotation", "crop_box", "split")})
                                + "\n" for r in records))
    names = {"png": f"{train_scenes[0]}.png", "jpeg": f"{jpeg_scene}.jpg", **outside}
    return root, config, names, records


def test_fit_and_test_skip_count_and_name_bad_items(bad_world, capfd):
    import json

    from _paths import run_cli

    root, config, names, records = bad_world
    run_cli(["fit", "--config", str(config), "--trainer.max_epochs=2"])
    err = capfd.readouterr().err
    assert (root / "runs" / "checkpoints" / "final.ckpt").is_file()
    for key in ("png", "jpeg", "val"):
        # named once when first met (each bad image is drawn once per epoch, in both epochs)
        assert sum("skipped a bad" in line and names[key] in line for line in err.splitlines()) == 1, (key, err[-3000:])
    assert "truncated PNG" in err, err
    assert "truncated JPEG" in err, err
    assert re.search(r"is outside the \d+x\d+ image", err), err
    train_summaries = [line for line in err.splitlines() if "train: " in line and "bad item(s) skipped" in line]
    # one summary per epoch naming both images (a replacement that is bad too counts as another skip)
    assert len(train_summaries) == 2, train_summaries
    for line in train_summaries:
        assert "(2 distinct)" in line, line
        assert names["png"] in line, line
        assert names["jpeg"] in line, line

    run_cli(["test", "--config", str(config), "--ckpt_path", str(root / "runs" / "checkpoints" / "final.ckpt"),
             f"--model.results_dir={root / 'results'}"])
    err = capfd.readouterr().err
    assert names["test"] in err, err[-3000:]
    assert "test: 1 bad item(s) skipped" in err, err[-3000:]
    table = json.loads((root / "results" / "mirage_test.json").read_text())
    assert table["student"]["n"] == sum(r["split"] == "test" for r in records) - 1


def test_training_replaces_and_evaluation_drops_an_unreadable_item(capsys):
    from mirage_gsd.gsd.data.skips import SkipLog, drop_unreadable, load_or_mark, load_or_replace

    def load(index: int) -> dict:
        if index in (1, 2):
            raise ImageDecodeError(f"/data/{index}.png", "truncated PNG")
        return {"id": str(index)}

    replaced = load_or_replace(load, 1, length=4)
    assert replaced["id"] == "3"
    assert [m.split(":")[0] for m in replaced["skipped"]] == ["/data/1.png", "/data/2.png"]
    assert load_or_replace(load, 3, length=4)["skipped"] == []
    with pytest.raises(ValueError, match="unreadable training items in a row"):
        load_or_replace(lambda i: load(1), 0, length=4)

    items = [load_or_mark(load, i, f"id{i}") for i in range(4)]
    kept, messages = drop_unreadable(items)
    assert [item["id"] for item in kept] == ["0", "3"]
    assert len(messages) == 2

    log = SkipLog()
    log.record("test", messages)
    log.record("test", messages[:1])  # met again: counted, not named again
    err = capsys.readouterr().err
    assert err.count("/data/1.png") == 1
    assert err.count("/data/2.png") == 1
    assert log.summarize("test").startswith("test: 3 bad item(s) skipped (2 distinct)")
    assert log.summary("test") is None  # counting starts afresh after a summary


def test_training_replaces_a_bomb_and_names_it(tmp_path):
    from mirage_gsd.gsd.data.negatives import NegativesDataset
    from mirage_gsd.scenes.views import ViewRenderer

    from _bad_files import bomb_png

    photos = tmp_path / "negatives"
    photos.mkdir()
    cv2.imwrite(str(photos / "a_good.png"), _pixels())
    (photos / "b_bomb.png").write_bytes(bomb_png(30000, 30000))
    (photos / "c_big.png").write_bytes(bomb_png(13000, 13000))
    cv2.imwrite(str(photos / "d_good.png"), _pixels())
    dataset = NegativesDataset([photos], ViewRenderer(full_size=(32, 48), crop_size=(32, 48)), augment=False)
    item = dataset[1]  # the bomb: replaced by the next readable photo, both bad ones named
    assert item["id"] == "neg/negatives/d_good.png"
    assert len(item["skipped"]) == 2
    assert item["skipped"][0].startswith(str(photos / "b_bomb.png"))
    assert "decompression bomb" in item["skipped"][0]
    assert item["skipped"][1].startswith(str(photos / "c_big.png"))
    assert "over the pixel budget" in item["skipped"][1]
