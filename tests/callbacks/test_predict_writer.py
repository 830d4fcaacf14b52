"""``predict``: files per photo at its size, the module's own prediction, teacher-only, ROI outlines,
one photo / folder / glob, batches of equal sizes, undecodable photos skipped, the output folder
checked before the model loads, no log folders."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml
from shapely.geometry import Point, Polygon

from mirage_gsd.callbacks.predict_writer import PredictionWriter
from mirage_gsd.cli import main
from mirage_gsd.gsd.data.photos import ImageFolderDataset, SizeBatchSampler, photo_loader
from mirage_gsd.gsd.lora import LoRASettings
from mirage_gsd.gsd.module import GSDModule
from mirage_gsd.inference.export import export_checkpoint
from mirage_gsd.io import load_photo, resolve_images

from _logs import LogMessages
from _paths import save_trained_checkpoint

FULL_SIZE = (48, 64)
# relative path -> (height, width, channels as stored)
IMAGES = {"a_rgb.png": (50, 70, 3), "c_rgba.png": (64, 48, 4), "sub/b_gray.png": (37, 61, 1)}
POLYGON = [[10.0, 8.0], [60.0, 12.0], [55.0, 40.0], [12.0, 38.0]]  # on a_rgb.png, 70 x 50


def tiny_module() -> GSDModule:
    # zoedepth's tiny random model is seeded by the adapter: the CLI rebuilds the same base
    return GSDModule(backbone="zoedepth", lora=LoRASettings(r=4, alpha=8))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("predict")
    rng = np.random.default_rng(0)
    for relative, (height, width, channels) in IMAGES.items():
        path = root / "images" / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        ramp = np.linspace(0, 200, width)[None, :] + np.linspace(0, 50, height)[:, None]
        pixels = (ramp[..., None] + rng.integers(0, 40, (height, width, channels))).clip(0, 255).astype(np.uint8)
        cv2.imwrite(str(path), pixels[..., 0] if channels == 1 else pixels)
    labelme = root / "labelme"
    labelme.mkdir()
    shapes = [{"label": "illu", "points": POLYGON, "shape_type": "polygon"}]
    (labelme / "a_rgb.json").write_text(json.dumps({"shapes": shapes, "imageWidth": 70, "imageHeight": 50}))

    torch.manual_seed(0)  # LoRA's A matrices come from the global generator: the same model whatever ran before
    module = tiny_module()
    ckpt = save_trained_checkpoint(module, root / "adapter.ckpt")

    config = {
        "model": {"backbone": "zoedepth", "lora": {"r": 4, "alpha": 8}},
        "data": {"full_size": list(FULL_SIZE), "crop_size": list(FULL_SIZE)},
        "trainer": {"accelerator": "cpu", "default_root_dir": str(root / "runs"), "enable_model_summary": False},
    }
    config_path = root / "predict.yaml"
    config_path.write_text(yaml.safe_dump(config))
    return root, config_path, ckpt, module.eval()


def run_predict(config: Path, out: Path, *extra: str, images: Path | str | None = None) -> Path:
    images = config.parent / "images" if images is None else images
    code = None
    try:
        main(["predict", "--config", str(config), "--data.predict_root", str(images), "--writer.out", str(out), *extra])
    except SystemExit as exit_:
        code = exit_.code
    assert code in (0, None), f"predict exited with {code}"
    return out


@pytest.fixture(scope="module")
def student_run(setup):
    root, config, ckpt, _ = setup
    return run_predict(config, root / "student", "--ckpt_path", str(ckpt), "--data.predict_annotations",
                       str(root / "labelme"))


def model_prediction(net, image_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(prediction at the photo's size, at the network's size): the photo as it is to the network,
    whose processor rule resizes it (zoedepth's adapter brings it back to the input size itself)."""
    pixels = torch.from_numpy(load_photo(image_path).transpose(2, 0, 1).copy())[None]
    with torch.no_grad():
        original = net(pixels)
    return original[0, 0].numpy(), original[0, 0].numpy()


def numpy_second_order(values: np.ndarray) -> np.ndarray:
    """L(QN(x)) by the scoring protocol, written out in numpy: 1..99% quantiles, [1, -2, 1], replicate."""
    low, high = np.quantile(values, [0.01, 0.99])
    normalized = np.clip((values - low) / (high - low + 1e-6), 0.0, 1.0)
    padded = np.pad(normalized, 1, mode="edge")
    dxx = padded[1:-1, 2:] - 2 * padded[1:-1, 1:-1] + padded[1:-1, :-2]
    dyy = padded[2:, 1:-1] - 2 * padded[1:-1, 1:-1] + padded[:-2, 1:-1]
    return np.sqrt(dxx**2 + dyy**2 + 1e-12)


def test_image_folder_is_recursive_sorted_and_keeps_the_original_size(setup):
    root = setup[0]
    dataset = ImageFolderDataset(root / "images", root / "labelme")
    assert [dataset[i]["path"] for i in range(len(dataset))] == sorted(IMAGES)
    for i in range(len(dataset)):
        item = dataset[i]
        height, width, _ = IMAGES[item["path"]]
        assert tuple(item["image"].shape) == (3, height, width)
        assert item["image"].dtype == torch.float32
        assert item["annotation"] == (str(root / "labelme" / "a_rgb.json") if item["path"] == "a_rgb.png" else "")
    assert dataset.sizes() == [IMAGES[p][:2] for p in sorted(IMAGES)]


def test_one_photo_a_folder_or_a_glob(setup, tmp_path):
    images = setup[0] / "images"
    assert resolve_images(images / "sub" / "b_gray.png") == (images / "sub", [Path("b_gray.png")])
    root, found = resolve_images(str(images / "**" / "*_r*.png"))
    assert root == images
    assert found == [Path("a_rgb.png"), Path("c_rgba.png")]
    root, found = resolve_images(str(images / "sub" / "*.png"))
    assert root == images / "sub"
    assert found == [Path("b_gray.png")]
    with pytest.raises(FileNotFoundError, match="predict_root"):
        resolve_images(tmp_path / "missing.jpg")
    with pytest.raises(FileNotFoundError, match="glob"):
        resolve_images(str(tmp_path / "*.jpg"))


def test_clashing_stems_are_refused(tmp_path):
    for name in ("x.png", "x.jpg"):
        cv2.imwrite(str(tmp_path / name), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="same output files"):
        resolve_images(tmp_path)


def test_photos_of_equal_size_share_a_batch(tmp_path):
    sizes = [(4, 6), (5, 5), (4, 6), (4, 6), (5, 5)]
    assert list(SizeBatchSampler(sizes, batch_size=2)) == [[0, 2], [3], [1, 4]]
    assert list(SizeBatchSampler(sizes, batch_size=2, num_replicas=2, rank=1)) == [[3]]
    for index, (height, width) in enumerate(sizes):
        cv2.imwrite(str(tmp_path / f"{index}.png"), np.full((height, width, 3), 40 * index, np.uint8))
    (tmp_path / "9_broken.png").write_bytes(b"not an image")
    batches = list(photo_loader(tmp_path, batch_size=8))
    assert [tuple(b["image"].shape) for b in batches] == [(3, 3, 4, 6), (2, 3, 5, 5), (0, 3, 1, 1)]
    assert batches[0]["path"] == ["0.png", "2.png", "3.png"]
    assert batches[2]["skipped"][0][0] == "9_broken.png"
    assert batches[2]["path"] == []


def test_every_output_is_written_at_the_original_size(student_run):
    for relative, (height, width, _) in IMAGES.items():
        stem = relative.removesuffix(".png")
        depth = cv2.imread(str(student_run / "depth" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16
        assert depth.shape == (height, width)
        assert depth.min() == 0
        assert depth.max() == 65535
        raw = np.load(student_run / "raw" / f"{stem}.npy")
        assert raw.dtype == np.float32
        assert raw.shape == (height, width)
        sidecar = json.loads((student_run / "depth" / f"{stem}.json").read_text())
        assert sidecar["prediction_type"] == "depth"
        assert sidecar["who"] == "student"
        assert sidecar["second_order_size"] == [height, width]  # zoedepth: the adapter's own output size
        decoded = sidecar["min"] + depth / 65535.0 * (sidecar["max"] - sidecar["min"])
        assert np.abs(decoded - raw).max() <= (raw.max() - raw.min()) / 65535.0  # half a step, with margin
        preview = cv2.imread(str(student_run / "preview" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        assert preview.shape == (height, width, 3)
        assert preview.dtype == np.uint8
        response = np.load(student_run / "second_order" / f"{stem}.npy")
        assert response.shape == (height, width)
        assert cv2.imread(str(student_run / "second_order" / f"{stem}.png")).shape == (height, width, 3)


def test_npy_is_the_module_prediction_and_second_order_follows_the_protocol(setup, student_run):
    root, _, _, module = setup
    for relative in IMAGES:
        stem = relative.removesuffix(".png")
        original, native = model_prediction(module.student, root / "images" / relative)
        np.testing.assert_allclose(np.load(student_run / "raw" / f"{stem}.npy"), original, rtol=1e-5, atol=1e-5)
        height, width, _ = IMAGES[relative]
        expected = cv2.resize(numpy_second_order(native).astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR)
        np.testing.assert_allclose(np.load(student_run / "second_order" / f"{stem}.npy"), expected, atol=1e-4)


@pytest.mark.parametrize("with_adapter", [False, True], ids=["no_checkpoint", "adapter_checkpoint"])
def test_teacher_is_the_frozen_base_and_differs_from_the_student(setup, student_run, with_adapter):
    root, config, ckpt, module = setup
    extra = ["--ckpt_path", str(ckpt)] if with_adapter else []
    out = run_predict(config, root / f"teacher_{with_adapter}", "--writer.who", "teacher", *extra)
    for relative in IMAGES:
        stem = relative.removesuffix(".png")
        teacher = np.load(out / "raw" / f"{stem}.npy")
        expected, _ = model_prediction(module.teacher, root / "images" / relative)
        np.testing.assert_allclose(teacher, expected, rtol=1e-5, atol=1e-5)
        assert np.abs(teacher - np.load(student_run / "raw" / f"{stem}.npy")).max() > 1e-2
        assert json.loads((out / "depth" / f"{stem}.json").read_text())["who"] == "teacher"



def test_the_writer_sets_no_module_state_and_refuses_to_name_a_network_the_module_does_not_use(setup, tmp_path):
    module = setup[3]  # built in Python: predicts with the student unless told otherwise
    writer = PredictionWriter(out=str(tmp_path / "out"), who="teacher")
    with pytest.raises(ValueError, match="who='teacher' but the module predicts with the student"):
        writer.setup(None, module, "predict")
    assert module.predict_who == "student"  # the writer read it and left it
    told = GSDModule(backbone="zoedepth", lora=LoRASettings(r=4, alpha=8), predict_who="teacher")
    writer.setup(None, told, "predict")
    assert told.predict_who == "teacher"
    assert writer.prediction_type == "depth"

def test_merged_export_predicts_what_the_adapter_checkpoint_does(setup, student_run):
    root, config, ckpt, _ = setup
    record = export_checkpoint(ckpt, root / "export")
    merged_config = yaml.safe_load(config.read_text())
    merged_config["model"]["backbone_args"] = record["reload"]["backbone_args"]
    merged_path = root / "merged.yaml"
    merged_path.write_text(yaml.safe_dump(merged_config))
    out = run_predict(merged_path, root / "merged")
    for relative in IMAGES:
        stem = relative.removesuffix(".png")
        merged, adapted = np.load(out / "raw" / f"{stem}.npy"), np.load(student_run / "raw" / f"{stem}.npy")
        assert np.abs(merged - adapted).max() < 1e-4 * max(1.0, np.abs(adapted).max())


def test_roi_outline_is_drawn_on_the_polygon_edges_only(student_run, tmp_path):
    # the same predictions written again without annotations
    writer = PredictionWriter(out=str(tmp_path))
    writer.prediction_type = "depth"
    for stem in ("a_rgb", "c_rgba"):
        writer.write_one(torch.from_numpy(np.load(student_run / "raw" / f"{stem}.npy"))[None], f"{stem}.png")
    with_outline = cv2.imread(str(student_run / "preview" / "a_rgb.png"))
    plain = cv2.imread(str(tmp_path / "preview" / "a_rgb.png"))
    changed = np.argwhere((with_outline != plain).any(axis=2))
    edge = Polygon(POLYGON).exterior
    assert len(changed) >= 0.8 * edge.length  # the outline runs all around the polygon
    distances = np.array([edge.distance(Point(x, y)) for y, x in changed])
    assert distances.max() <= 2.5  # and nowhere else (1 px line with a 1 px rim)
    # an image without a LabelMe file gets no outline
    unannotated = cv2.imread(str(student_run / "preview" / "c_rgba.png"))
    assert np.array_equal(unannotated, cv2.imread(str(tmp_path / "preview" / "c_rgba.png")))


def _two_good_photos(tmp_path):
    """``tmp_path/photos`` with two plain readable photos, for the bad files to sit among."""
    photos = tmp_path / "photos"
    photos.mkdir()
    for name in ("good_a.png", "good_b.png"):
        cv2.imwrite(str(photos / name), np.full((30, 40, 3), 90, np.uint8))
    return photos


@pytest.fixture(scope="module")
def bad_photos(setup, tmp_path_factory) -> tuple[Path, list[str], int]:
    """``predict --writer.who teacher`` once on two good photos among bad files (a cut-short JPEG, a
    bomb's header, a valid 169-MP photo, a text file named like a photo), the whole command under
    tracemalloc: (output folder, what it logged, the peak of its Python allocations)."""
    import tracemalloc

    from _bad_files import bomb_png, zeros_png

    root, config, _, _ = setup
    folder = tmp_path_factory.mktemp("bad_photos")
    photos = _two_good_photos(folder)
    (photos / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 cut short")
    (photos / "bomb.png").write_bytes(bomb_png(30000, 30000))  # header only: PIL calls it a bomb
    (photos / "big.png").write_bytes(zeros_png(13000, 13000))  # a valid 169-MP photo of ~170 KB
    (photos / "notes.png").write_text("a text file named like a photo")
    messages, logger = LogMessages(), logging.getLogger()
    level = logger.level
    logger.addHandler(messages)
    logger.setLevel(logging.INFO)
    tracemalloc.start()
    try:
        out = run_predict(config, folder / "out", "--writer.who", "teacher", images=photos)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
        logger.removeHandler(messages)
        logger.setLevel(level)
    return out, messages.said, peak


def test_an_undecodable_photo_is_skipped_and_named(bad_photos):
    out, said, _ = bad_photos
    assert sorted(p.name for p in (out / "raw").iterdir()) == ["good_a.npy", "good_b.npy"]
    assert any("skipped broken.jpg: " in line for line in said), said


def test_bombs_among_photos_are_refused_from_their_headers_and_named(bad_photos):
    out, said, peak = bad_photos
    assert sorted(p.name for p in (out / "raw").iterdir()) == ["good_a.npy", "good_b.npy"]
    for name, reason in (("bomb.png", "decompression bomb"), ("big.png", "13000x13000 = 169.0 MP is over the pixel budget"),
                         ("notes.png", "not an image")):
        assert any(f"skipped {name}: " in line and reason in line for line in said), (name, said)
    assert any("2 depth maps" in line and "4 skipped" in line for line in said), said  # the cut-short JPEG too
    assert peak < 200 << 20, peak  # decoding big.png alone would take 169 MB as uint8, 2 GB as float RGB


def test_unwritable_output_fails_before_the_model_loads(setup, tmp_path, capsys):
    root, config, _, _ = setup
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    broken = yaml.safe_load(config.read_text())
    broken["model"]["backbone_args"] = {"pretrained": str(tmp_path / "no_such_weights")}  # loading would fail
    broken_path = tmp_path / "broken.yaml"
    broken_path.write_text(yaml.safe_dump(broken))
    with pytest.raises((ValueError, SystemExit)) as error:  # the CLI turns a user error into one line, exit 2
        main(["predict", "--config", str(broken_path), "--data.predict_root", str(root / "images"),
              "--writer.out", str(blocker / "out")])
    message = str(error.value) if error.type is ValueError else capsys.readouterr().err
    assert "writer.out" in message
    assert "no_such_weights" not in message


def test_predict_writes_no_log_folder(setup, student_run):
    runs = setup[0] / "runs"
    assert not (runs / "lightning_logs").exists()
    assert not any(runs.rglob("config.yaml"))


def test_a_16_bit_photo_costs_its_float32_pixels_once(tmp_path):
    """``predict``'s photo loading and writer, each measured in a forked copy: a 16-bit 7000x7000
    PNG peaked predict at 5.0 GB, where its float32 RGB takes 0.6 GB. Here at 2400x1800: loading
    holds the decoded pixels and one float32 array (a channel swap, a cast and a division held four
    full copies); the writer's colour previews no longer go through float64 RGBA (18 maps' worth)."""
    from mirage_gsd.gsd.data.photos import ImageFolderDataset, collate_photos

    from _costs import forked_cost

    height, width = 1800, 2400
    ramp = np.linspace(0, 60000, height, dtype=np.float32)[:, None] + np.linspace(0, 5000, width, dtype=np.float32)
    stored = np.stack([ramp, ramp[::-1], ramp[:, ::-1]], -1).astype(np.uint16)
    assert cv2.imwrite(str(tmp_path / "photo16.png"), stored)
    rgb_bytes = height * width * 3 * 4

    def load(path=tmp_path / "photo16.png") -> tuple:
        batch = collate_photos([ImageFolderDataset(path)[0]])
        image = batch["image"][0]
        return tuple(image.shape), float(image[0, 0, 0]), float(image[2, -1, 0]), str(image.dtype)

    # a small 16-bit photo loaded here first: what loading imports or sets up once is not the photo's cost
    # (a test module that ran earlier in this worker decides whether that happened already), as the
    # writer's warm-up below
    (tmp_path / "warm").mkdir()
    assert cv2.imwrite(str(tmp_path / "warm" / "warm16.png"), stored[:64, :64])
    load(tmp_path / "warm" / "warm16.png")
    loaded = forked_cost(load)
    red, blue = (float(np.float32(value) / np.float32(65535)) for value in (stored[0, 0, 2], stored[-1, 0, 0]))
    assert loaded.error is None, loaded
    assert loaded.value == ((3, height, width), red, blue, "torch.float32"), loaded
    assert loaded.peak_bytes < 1.75 * rgb_bytes, f"{loaded.peak_bytes / 2**20:.0f} MiB for {rgb_bytes / 2**20:.0f} MiB of RGB"

    writer = PredictionWriter(out=str(tmp_path / "out"))
    writer.out, writer.prediction_type = tmp_path / "out", "disparity"
    prediction = torch.from_numpy(ramp / ramp.max())[None]
    native = torch.nn.functional.interpolate(prediction[None], size=(392, 518), mode="bilinear")[0]  # a network's size
    writer.write_one(prediction[:, :64, :64].contiguous(), "warm.png")  # imports and colormaps loaded once, here

    def write() -> list[str]:
        writer.write_one(prediction, "photo16.png", native=native)
        return sorted(p.relative_to(tmp_path / "out").as_posix() for p in (tmp_path / "out").rglob("*.*"))

    written = forked_cost(write)
    map_bytes = height * width * 4
    assert written.error is None, written
    assert "preview/photo16.png" in written.value, written
    assert written.peak_bytes < 6 * map_bytes, f"{written.peak_bytes / 2**20:.0f} MiB for {map_bytes / 2**20:.0f} MiB maps"
