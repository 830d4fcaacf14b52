"""MirageDataModule, InterleavedBatchSampler and negatives on the 6-scene fixture (tiny views)."""

from __future__ import annotations

import dataclasses
import shutil
import warnings
from pathlib import Path

import cv2
import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from lightning.fabric.utilities.exceptions import MisconfigurationException

from mirage_gsd.gsd.data.datamodule import MirageDataModule
from mirage_gsd.gsd.data.datasets import collate_views
from mirage_gsd.gsd.data.negatives import NegativesDataset
from mirage_gsd.gsd.data.sampler import InterleavedBatchSampler, ShardSampler
from mirage_gsd.io import find_images, load_image
from mirage_gsd.scenes.annotations import Scene, Surface, load_scene
from mirage_gsd.scenes.instances import make_instances, read_manifest, write_manifest
from mirage_gsd.scenes.views import ViewRenderer, surface_masks

from _paths import FIXTURE_ROOT

FIXTURE = FIXTURE_ROOT
FULL, CROP = (48, 64), (32, 40)
CONTRACT_KEYS = {"full", "crop", "full_roi", "crop_roi", "full_instances", "crop_instances",
                 "crop_box", "image_size", "is_negative", "id", "scene"}



def _write_png(path: Path, height: int, width: int, seed: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pixels = np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)
    assert cv2.imwrite(str(path), pixels)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict:
    """Writable copy of the fixture, a manifest with 4 train / 1 val / 1 test scenes, a negatives tree."""
    tmp = tmp_path_factory.mktemp("mirage")
    images = tmp / "mirage" / "images"
    images.mkdir(parents=True)
    for source in (FIXTURE / "images").iterdir():
        shutil.copyfile(source, images / source.name)  # not copytree: the fixture's modes are read-only
    records = make_instances(images, test_share=1 / 6, val_share=1 / 6, manifest_dir=tmp / "mirage")
    manifest = write_manifest(records, tmp / "mirage" / "instances.jsonl")
    negatives = tmp / "negatives"
    for k in range(5):
        _write_png(negatives / "PNGImages" / f"FudanPed{k:05d}.png", 30 + 4 * k, 50 - 2 * k, seed=k)
        _write_png(negatives / "PedMasks" / f"FudanPed{k:05d}_mask.png", 30, 50, seed=10 + k)
    _write_png(negatives / "PNGImages" / "0001TP_008550_L.png", 30, 50, seed=20)
    return {"images": images, "manifest": manifest, "negatives": negatives, "records": read_manifest(manifest)}


def _module(data, **kwargs) -> MirageDataModule:
    options = {"manifest": str(data["manifest"]), "negatives": [str(data["negatives"])], "batch_size": 2,
                   "full_size": FULL, "crop_size": CROP, "negative_ratio": 4}
    options.update(kwargs)
    module = MirageDataModule(**options)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        module.setup("fit")
    return module


def _mirrored(scene: Scene) -> Scene:
    def mirror(points):
        return np.stack([scene.width - points[:, 0], points[:, 1]], axis=1)

    surfaces = tuple(Surface(mirror(s.polygon), tuple(mirror(e) for e in s.exclusions)) for s in scene.surfaces)
    return dataclasses.replace(scene, surfaces=surfaces)


def _only_on_boundary(actual: np.ndarray, expected: np.ndarray, width: int = 2) -> bool:
    """Every disagreement lies within ``width`` px of the expected mask's boundary."""
    kernel = np.ones((2 * width + 1, 2 * width + 1), np.uint8)
    band = cv2.dilate(expected, kernel) - cv2.erode(expected, kernel)
    return bool(((actual != expected) <= (band > 0)).all())


# --------------------------------------------------------------------------------------------- negatives


def test_find_images_skips_masks_and_labels(tmp_path):
    for relative in ("PNGImages/b.png", "PNGImages/a.JPG", "frames/seq1/0001.png", "labels/0001.png",
                     "PedMasks/a_mask.png", "frames/0001TP_008550_L.png", "frames/notes.txt",
                     "SegmentationClass/x.png", ".cache/y.png", "frames/z_mask.png"):
        (tmp_path / relative).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / relative).touch()  # find_images never decodes
    found = [p.relative_to(tmp_path).as_posix() for p in find_images(tmp_path)]
    assert found == ["PNGImages/a.JPG", "PNGImages/b.png", "frames/seq1/0001.png"]


def test_find_images_reports_an_empty_folder(tmp_path):
    _write_png(tmp_path / "masks" / "a.png", 4, 4, seed=0)
    with pytest.raises(ValueError, match=str(tmp_path)):
        find_images(tmp_path)
    with pytest.raises(FileNotFoundError, match="missing"):
        find_images(tmp_path / "missing")


def test_negative_items_have_empty_masks_and_a_context_crop(data):
    dataset = NegativesDataset([data["negatives"]], ViewRenderer(FULL, CROP), augment=False)
    assert len(dataset) == 5  # masks and the CamVid-style *_L label are not negatives
    item = dataset[2]
    width, height = item["image_size"].tolist()
    x1, y1, x2, y2 = item["crop_box"].tolist()
    assert (width, height) == (46, 38)
    assert 0.4 * width - 1 <= x2 - x1 <= 0.8 * width + 1
    assert 0.4 * height - 1 <= y2 - y1 <= 0.8 * height + 1
    assert item["full_roi"].sum() == 0
    assert item["crop_roi"].sum() == 0
    assert item["full_instances"].shape[0] == 0
    assert item["is_negative"]
    assert item["id"] == "neg/negatives/PNGImages/FudanPed00002.png"


# --------------------------------------------------------------------------------------------- sampler


def _pattern(batches, n_illusion):
    return ["N" if all(i >= n_illusion for i in b) else "I" if all(i < n_illusion for i in b) else "mixed"
            for b in batches]


def test_sampler_interleaves_ratio_to_one_and_covers_every_illusion():
    sampler = InterleavedBatchSampler(37, 5, batch_size=4, ratio=3, seed=0)
    batches = list(sampler)
    expected = []
    for index in range(10):  # ceil(37 / 4) illusion batches, a negative after every third
        expected.append("I")
        if (index + 1) % 3 == 0:
            expected.append("N")
    assert _pattern(batches, 37) == expected
    assert len(sampler) == len(expected) == 13
    illusions = [i for b in batches for i in b if i < 37]
    assert sorted(illusions) == list(range(37))
    negatives = [i for b in batches for i in b if i >= 37]
    assert len(negatives) == 12
    assert set(negatives) == set(range(37, 42))
    assert all(len(b) == 4 for b, kind in zip(batches, expected, strict=True) if kind == "N")


def test_sampler_without_negatives_yields_only_illusion_batches():
    sampler = InterleavedBatchSampler(10, 0, batch_size=3, ratio=2)
    assert _pattern(list(sampler), 10) == ["I"] * 4
    assert len(sampler) == 4


@pytest.mark.parametrize(("n_illusion", "drop_last"), [(40, False), (41, False), (41, True)])
def test_sampler_rank_shards_are_disjoint_and_aligned(n_illusion, drop_last):
    shards = [InterleavedBatchSampler(n_illusion, 9, batch_size=4, ratio=2, seed=3, drop_last=drop_last,
                                      num_replicas=2, rank=rank) for rank in (0, 1)]
    batches = [list(s) for s in shards]
    assert len(batches[0]) == len(batches[1]) == len(shards[0]) == len(shards[1])
    assert _pattern(batches[0], n_illusion) == _pattern(batches[1], n_illusion)
    assert [len(b) for b in batches[0]] == [len(b) for b in batches[1]]
    illusion_sets = [{i for b in bs for i in b if i < n_illusion} for bs in batches]
    negative_sets = [{i for b in bs for i in b if i >= n_illusion} for bs in batches]
    assert not illusion_sets[0] & illusion_sets[1]
    assert not negative_sets[0] & negative_sets[1]
    covered = len(illusion_sets[0] | illusion_sets[1])
    assert covered == (n_illusion // 2 * 2 if drop_last else n_illusion)


def test_sampler_set_epoch_reshuffles_deterministically():
    seen = []
    sampler = InterleavedBatchSampler(20, 6, batch_size=4, seed=5, on_set_epoch=seen.append)
    first = list(sampler)
    sampler.set_epoch(1)
    second = list(sampler)
    again = InterleavedBatchSampler(20, 6, batch_size=4, seed=5)
    again.set_epoch(1)
    assert first != second
    assert second == list(again)
    assert seen == [1]
    assert sampler.sampler is sampler  # where Lightning looks for set_epoch


# --------------------------------------------------------------------------------------------- batches


def test_batches_follow_the_contract_and_the_four_to_one_pattern(data):
    module = _module(data)
    loader = module.train_dataloader()
    batches = list(loader)
    assert len(batches) == len(loader) == 10  # 4 train scenes x 4 crops / 2 = 8 illusion batches + 2
    assert [bool(b["is_negative"].all()) for b in batches] == [False] * 4 + [True] + [False] * 4 + [True]
    for batch in batches:
        assert set(batch) == CONTRACT_KEYS
        assert batch["is_negative"].dtype == torch.bool
        assert batch["is_negative"].all() == batch["is_negative"].any()
        assert batch["full"].shape == (2, 3, *FULL)
        assert batch["crop"].shape == (2, 3, *CROP)
        assert batch["full_roi"].shape == (2, 1, *FULL)
        assert batch["crop_roi"].shape == (2, 1, *CROP)
        surfaces = batch["full_instances"].shape[1]
        assert surfaces >= 1
        assert batch["full_instances"].shape == (2, surfaces, *FULL)
        assert batch["crop_instances"].shape == (2, surfaces, *CROP)
        for key in ("full", "crop", "full_roi", "crop_roi", "full_instances", "crop_instances", "crop_box", "image_size"):
            assert batch[key].dtype == torch.float32, key
        assert batch["full"].min() >= 0
        assert batch["full"].max() <= 1
        assert batch["crop"].min() >= 0
        assert batch["crop"].max() <= 1
        for key in ("full_roi", "crop_roi", "full_instances", "crop_instances"):
            assert set(batch[key].unique().tolist()) <= {0.0, 1.0}, key
        boxes, sizes = batch["crop_box"], batch["image_size"]
        assert (boxes[:, :2] >= 0).all()
        assert (boxes[:, 2] <= sizes[:, 0]).all()
        assert (boxes[:, 3] <= sizes[:, 1]).all()
        if batch["is_negative"].all():
            assert batch["full_roi"].sum() == 0
            assert batch["crop_instances"].sum() == 0
            assert all(i.startswith("neg/") for i in batch["id"])
        else:
            assert (batch["crop_roi"].flatten(1).sum(1) > 0).all()
            assert all(i.startswith(f"{s}_e0_") for i, s in zip(batch["id"], batch["scene"], strict=True))
    scenes = {s: load_scene(data["images"] / f"{s}.json") for b in batches if not b["is_negative"].any() for s in b["scene"]}
    sized = 0
    for batch in batches:
        for scene_key, size in zip(batch["scene"], batch["image_size"].tolist(), strict=True):
            if scene_key in scenes:
                assert size == [scenes[scene_key].width, scenes[scene_key].height]
                sized += 1
    assert sized >= 1  # some batch held scenes only, so some image size was compared


def test_instances_are_one_mask_per_surface_with_its_own_exclusions():
    outer = np.array([[10, 10], [30, 10], [30, 30], [10, 30]], float)
    hole = np.array([[15, 15], [20, 15], [20, 20], [15, 20]], float)
    other = np.array([[35, 2], [38, 2], [38, 5], [35, 5]], float)
    scene = Scene("s", Path("s.png"), Path("s.json"), 40, 32, (Surface(outer, (hole,)), Surface(other)))
    masks = surface_masks(scene)
    first = np.zeros((32, 40), np.uint8)
    first[10:31, 10:31] = 1  # fillPoly includes the boundary pixels
    first[15:21, 15:21] = 0
    second = np.zeros((32, 40), np.uint8)
    second[2:6, 35:39] = 1
    assert masks.shape == (2, 32, 40)
    assert (masks[0] == first).all()
    assert (masks[1] == second).all()
    # a crop frame at twice the resolution: the hole's corner (15, 15) lands on (2 * (15 - 10), 2 * (15 - 8))
    crop = surface_masks(scene, [10, 8, 30, 28], (40, 40))
    assert crop[0, 2 * 7 - 1, 2 * 5 - 1] == 1
    assert crop[0, 2 * 7 + 1, 2 * 5 + 1] == 0
    assert crop[1].sum() == 0


def test_collate_pads_instances_and_keeps_depth_only_when_all_have_it():
    views = ViewRenderer((8, 8), (4, 4))
    image = np.full((16, 16, 3), 0.5, np.float32)
    square = np.array([[2, 2], [10, 2], [10, 10], [2, 10]], float)
    scene = Scene("s", Path("s.png"), Path("s.json"), 16, 16, (Surface(square), Surface(square + 3)))
    illusion = views.render(image, [0, 0, 8, 8], scene, item_id="s_c0", scene_key="s", depth=np.ones((16, 16), np.float32))
    negative = views.render(image, [4, 4, 12, 12], None, item_id="neg/x", scene_key="neg/x")
    batch = collate_views([illusion, negative])
    assert batch["full_instances"].shape == (2, 2, 8, 8)
    assert batch["full_instances"][1].sum() == 0
    assert "full_depth" not in batch
    assert batch["is_negative"].tolist() == [False, True]
    assert "crop_depth" in collate_views([illusion, illusion])
    assert collate_views([negative])["crop_instances"].shape == (1, 1, 4, 4)  # J >= 1 always


def test_crop_view_comes_from_the_crop_box_of_the_original(data):
    module = _module(data)
    item = module.val_dataset[1]
    record = next(r for r in data["records"] if r["id"] == item["id"])
    original = load_image(record["image_path"])
    x1, y1, x2, y2 = record["crop_box"]
    assert item["crop_box"].tolist() == [x1, y1, x2, y2]
    expected_crop = cv2.resize(original[y1:y2, x1:x2], CROP[::-1], interpolation=cv2.INTER_AREA)
    expected_full = cv2.resize(original, FULL[::-1], interpolation=cv2.INTER_AREA)
    assert np.allclose(item["crop"].permute(1, 2, 0).numpy(), expected_crop, atol=1e-6)
    assert np.allclose(item["full"].permute(1, 2, 0).numpy(), expected_full, atol=1e-6)
    # the crop ROI is the full-resolution ROI's box region, up to rasterization at the boundary
    scene = load_scene(record["annotation_path"])
    roi = scene.roi_mask(None, (scene.height, scene.width))[y1:y2, x1:x2]
    nearest = cv2.resize(roi, CROP[::-1], interpolation=cv2.INTER_NEAREST_EXACT)
    assert _only_on_boundary(item["crop_roi"][0].numpy().astype(np.uint8), nearest)


def test_hflip_mirrors_views_box_and_masks_consistently(data):
    module = _module(data)
    scene = next(s for s in module.train_dataset.illusions.scenes if any(x.exclusions for x in s.surfaces))
    image = load_image(scene.image_path)
    box = [37, 41, scene.width - 90, scene.height - 50]
    views = ViewRenderer(FULL, CROP, hflip=1.0, jitter=0.0)
    item = views.render(image, box, scene, item_id="x", scene_key=scene.key, rng=np.random.default_rng(0))
    mirrored_box = [scene.width - box[2], box[1], scene.width - box[0], box[3]]
    assert item["crop_box"].tolist() == mirrored_box
    flipped = np.ascontiguousarray(image[:, ::-1])
    x1, y1, x2, y2 = mirrored_box
    expected_crop = cv2.resize(flipped[y1:y2, x1:x2], CROP[::-1], interpolation=cv2.INTER_AREA)
    assert np.allclose(item["crop"].permute(1, 2, 0).numpy(), expected_crop, atol=1e-5)
    assert np.allclose(item["full"].permute(1, 2, 0).numpy(), cv2.resize(flipped, FULL[::-1], interpolation=cv2.INTER_AREA), atol=1e-5)
    mirror = _mirrored(scene)
    assert _only_on_boundary(item["crop_roi"][0].numpy().astype(np.uint8), mirror.roi_mask(mirrored_box, CROP))
    assert _only_on_boundary(item["full_roi"][0].numpy().astype(np.uint8), mirror.roi_mask(None, FULL))
    expected_instances = surface_masks(mirror, mirrored_box, CROP)
    assert item["crop_instances"].shape[0] == len(scene.surfaces)
    assert expected_instances.sum() > 0
    for actual, expected in zip(item["crop_instances"].numpy().astype(np.uint8), expected_instances, strict=True):
        assert _only_on_boundary(actual, expected)
    unflipped = ViewRenderer(FULL, CROP).render(image, box, scene, item_id="x", scene_key=scene.key)
    assert not torch.equal(unflipped["crop_roi"], item["crop_roi"])  # the flip did something


def test_jitter_uses_the_same_factors_for_both_views():
    views = ViewRenderer((8, 8), (4, 4), jitter=0.3)
    image = np.empty((16, 16, 3), np.float32)
    image[:, :8] = [0.1, 0.2, 0.3]
    image[:, 8:] = [0.6, 0.4, 0.2]
    for seed in range(5):
        # the crop sees only the bright half: a per-view contrast pivot would move its colour
        item = views.render(image, [8, 4, 16, 12], None, item_id="n", scene_key="n", rng=np.random.default_rng(seed))
        bright_full, bright_crop = item["full"][:, 0, 7], item["crop"][:, 0, 0]
        assert torch.allclose(bright_full, bright_crop, atol=1e-6)
        assert not torch.allclose(bright_full, torch.tensor([0.6, 0.4, 0.2]), atol=1e-3)


def test_train_crops_change_across_epochs_and_eval_crops_stay_fixed(data):
    module = _module(data, hflip=0.0)  # unflipped boxes, to compare with the manifest
    illusions = module.train_dataset.illusions
    epoch0 = [illusions[i] for i in range(len(illusions))]
    manifest_boxes = {r["id"].replace("_c", "_e0_"): r["crop_box"] for r in data["records"] if r["split"] == "train"}
    # epoch 0 with the released seed redraws exactly the manifest's train boxes
    assert all(item["crop_box"].tolist() == manifest_boxes[item["id"]] for item in epoch0)
    loader = module.train_dataloader()
    loader.batch_sampler.set_epoch(1)  # what Lightning does at the start of epoch 1
    epoch1 = [illusions[i] for i in range(len(illusions))]
    assert all(item["id"].split("_")[1] == "e1" for item in epoch1)
    moved = sum(a["crop_box"].tolist() != b["crop_box"].tolist() for a, b in zip(epoch0, epoch1, strict=True))
    assert moved >= len(epoch0) // 2
    first, second = ([(b["id"], b["crop_box"]) for b in module.val_dataloader()] for _ in range(2))
    val_boxes = {r["id"]: r["crop_box"] for r in data["records"] if r["split"] == "val"}
    assert [i for b in first for i in b[0]] == sorted(val_boxes)
    for (ids, boxes), (ids2, boxes2) in zip(first, second, strict=True):
        assert ids == ids2
        assert torch.equal(boxes, boxes2)
        assert boxes.tolist() == [val_boxes[i] for i in ids]
    test_ids = [i for b in module.test_dataloader() for i in b["id"]]
    assert test_ids == sorted(r["id"] for r in data["records"] if r["split"] == "test")


def test_runs_without_negatives_with_a_warning(data):
    module = MirageDataModule(manifest=str(data["manifest"]), batch_size=4, full_size=FULL, crop_size=CROP)
    with pytest.warns(UserWarning, match="no negative"):
        module.setup("fit")
    batches = list(module.train_dataloader())
    assert len(batches) == 4
    assert not any(b["is_negative"].any() for b in batches)


def test_missing_val_split_holds_out_train_scenes_never_test(data, tmp_path):
    records = [dict(r, split="train" if r["split"] == "val" else r["split"]) for r in data["records"]]
    # beside the original: the records' paths are relative to the manifest's folder
    manifest = write_manifest(records, data["manifest"].with_name("no_val.jsonl"))
    module = MirageDataModule(manifest=str(manifest), full_size=FULL, crop_size=CROP, batch_size=2)
    with pytest.warns(UserWarning, match="holding out 1 of 5 train scenes"):
        module.setup("fit")
    val_scenes = {r["scene"] for r in module.val_dataset.records}
    train_scenes = {s.key for s in module.train_dataset.illusions.scenes}
    test_scenes = {r["scene"] for r in records if r["split"] == "test"}
    assert len(val_scenes) == 1
    assert len(train_scenes) == 4
    assert not val_scenes & train_scenes
    assert not val_scenes & test_scenes
    assert not train_scenes & test_scenes


def test_bad_scene_is_reported_and_skipped(data, tmp_path):
    root = tmp_path / "scenes"
    root.mkdir()
    for source in data["images"].iterdir():
        shutil.copyfile(source, root / source.name)
    _write_png(root / "broken.png", 40, 40, seed=1)
    (root / "broken.json").write_text('{"imagePath": "broken.png", "shapes": [{"label": "illu", "points": [[1, 1], [5, 5]]}]}')
    module = MirageDataModule(root=str(root), full_size=FULL, crop_size=CROP)
    with pytest.warns(UserWarning, match="broken.json") as caught:
        module.setup("fit")
    assert len(module.skipped) == 1
    assert "broken.json" in module.skipped[0]
    assert sum("broken.json" in str(w.message) and "\n" not in str(w.message) for w in caught) == 1
    keys = {s.key for s in module.train_dataset.illusions.scenes} | {r["scene"] for r in module.val_dataset.records}
    assert "broken" not in keys
    assert len(keys) == 5


def test_hostile_scene_files_are_named_skips_and_training_goes_on(data, tmp_path):
    """A LabelMe file 100,000 levels deep (json's RecursionError ended fit), a FIFO and a link to
    /dev/zero among the scenes: each skipped with its reason, the good scenes kept."""
    import os

    from _costs import finishes

    root = tmp_path / "scenes"
    root.mkdir()
    for source in data["images"].iterdir():
        shutil.copyfile(source, root / source.name)
    (root / "deep.json").write_text('{"shapes": ' + "[" * 100_000 + "]" * 100_000 + "}")
    os.mkfifo(root / "fifo.json")
    (root / "zero.json").symlink_to("/dev/zero")
    module = MirageDataModule(root=str(root), full_size=FULL, crop_size=CROP)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        finishes(lambda: module.setup("fit"), 30)
    reasons = dict(line.split(": ", 1) for line in module.skipped)
    assert sorted(reasons) == [str(root / name) for name in ("deep.json", "fifo.json", "zero.json")], module.skipped
    assert "levels deep" in reasons[str(root / "deep.json")]
    assert "FIFO" in reasons[str(root / "fifo.json")]
    assert "a device" in reasons[str(root / "zero.json")]
    keys = {s.key for s in module.train_dataset.illusions.scenes}
    keys |= {r["scene"] for r in module.val_dataset.records + module.test_dataset.records}
    assert len(keys) == 6


def test_a_manifest_written_elsewhere_reads_with_data_root_and_only_under_it(data, tmp_path):
    elsewhere = tmp_path / "manifests" / "instances.jsonl"
    write_manifest(make_instances(data["images"], test_share=1 / 6, val_share=1 / 6, manifest_dir=elsewhere.parent),
                   elsewhere)
    with pytest.raises(ValueError, match=f"{elsewhere}:1: image: .* outside the data root {tmp_path / 'manifests'}"):
        MirageDataModule(manifest=str(elsewhere), full_size=FULL, crop_size=CROP).setup("fit")
    module = MirageDataModule(manifest=str(elsewhere), root=str(data["images"]), full_size=FULL, crop_size=CROP)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        module.setup("fit")
    assert len(module.train_dataset.illusions.scenes) == 4
    assert not module.skipped
    # a data root that does not hold one of the files is refused, naming the line
    with pytest.raises(ValueError, match=f"{elsewhere}:1: .* outside the data root"):
        MirageDataModule(manifest=str(elsewhere), root=str(tmp_path / "manifests"), full_size=FULL,
                         crop_size=CROP).setup("fit")


def test_depth_views_resample_the_ground_truth_bilinearly(data, tmp_path):
    images = tmp_path / "world" / "scenes"
    images.mkdir(parents=True)
    (tmp_path / "world" / "depth" / "scenes").mkdir(parents=True)
    for source in data["images"].iterdir():
        shutil.copyfile(source, images / source.name)
    for scene_path in images.glob("*.json"):
        scene = load_scene(scene_path)
        ys, xs = np.mgrid[0 : scene.height, 0 : scene.width]
        np.save(tmp_path / "world" / "depth" / "scenes" / f"{scene.key}.npy", (xs + 1000.0 * ys).astype(np.float32))
    module = MirageDataModule(root=str(images), full_size=FULL, crop_size=CROP, batch_size=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        module.setup("fit")
    batch = next(iter(module.val_dataloader()))
    for index in range(2):
        x1, y1, x2, y2 = batch["crop_box"][index].tolist()
        # an affine field stays affine under bilinear resampling: no nearest-neighbour staircase
        assert batch["crop_depth"].shape == (2, 1, *CROP)
        assert _affine_match(batch["crop_depth"][index, 0].numpy(), [x1, y1, x2, y2], CROP)
        width, height = batch["image_size"][index].tolist()
        assert _affine_match(batch["full_depth"][index, 0].numpy(), [0, 0, width, height], FULL)


def _affine_match(actual: np.ndarray, box, size) -> bool:
    """``actual`` (h, w) holds ``x + 1000 y`` at each output pixel centre mapped into ``box``
    (source coordinate ``x1 + (j + 0.5) * box_width / w - 0.5``), border pixels aside (clamped)."""
    x1, y1, x2, y2 = box
    source_x = x1 + (np.arange(size[1]) + 0.5) * (x2 - x1) / size[1] - 0.5
    source_y = y1 + (np.arange(size[0]) + 0.5) * (y2 - y1) / size[0] - 0.5
    expected = source_x[None, :] + 1000.0 * source_y[:, None]
    return bool(np.allclose(actual[1:-1, 1:-1], expected[1:-1, 1:-1], rtol=0, atol=0.05))


# --------------------------------------------------------------------------------------------- Lightning


class _Recorder(pl.LightningModule):
    def __init__(self):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(1))
        self.seen: list[tuple[int, list[str], bool]] = []

    def training_step(self, batch, batch_idx):
        self.seen.append((self.current_epoch, batch["id"], bool(batch["is_negative"].all())))
        return (self.weight * batch["full"].mean()).sum()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.0)


def test_lightning_sets_the_epoch_through_persistent_workers(data):
    module = _module(data, num_workers=1)
    recorder = _Recorder()
    trainer = pl.Trainer(max_epochs=2, accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0,
                         use_distributed_sampler=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer.fit(recorder, datamodule=module)
    for epoch in (0, 1):
        seen = [s for s in recorder.seen if s[0] == epoch]
        assert [negative for _, _, negative in seen] == [False] * 4 + [True] + [False] * 4 + [True]
        illusion_ids = [i for _, ids, negative in seen if not negative for i in ids]
        assert len(illusion_ids) == 16
        assert all(f"_e{epoch}_" in i for i in illusion_ids)


class _FakeTrainer:
    """Just what the datamodule reads of a DDP trainer."""

    def __init__(self, world_size: int, rank: int, use_distributed_sampler: bool):
        self.world_size, self.global_rank, self.current_epoch = world_size, rank, 0
        self._accelerator_connector = type("Connector", (), {"use_distributed_sampler": use_distributed_sampler})()


def test_ddp_shards_by_rank_and_refuses_lightning_sampler_injection(data):
    module = _module(data)
    module.trainer = _FakeTrainer(2, 1, use_distributed_sampler=True)
    with pytest.raises(MisconfigurationException, match="use_distributed_sampler=False"):
        module.train_dataloader()
    module.trainer = _FakeTrainer(2, 1, use_distributed_sampler=False)
    loader = module.train_dataloader()
    assert (loader.batch_sampler.num_replicas, loader.batch_sampler.rank) == (2, 1)
    assert len(loader) == 5
    val = module.val_dataloader()
    # rank 1 of 2 gets every second instance and no padded duplicate (a synced score counts each once)
    assert isinstance(val.sampler, ShardSampler)
    assert list(val.sampler) == list(range(1, len(module.val_dataset), 2))


def _project_imports(module: str, seen: set[str] | None = None) -> set[str]:
    """``module`` and every ``mirage_gsd`` module it imports at its top level, transitively (read
    from the source, so nothing is imported here)."""
    import ast
    import importlib.util

    seen = set() if seen is None else seen
    spec = importlib.util.find_spec(module)
    if module in seen or spec is None:  # a name that is no module reaches nothing
        return seen
    seen.add(module)
    tree = ast.parse(Path(spec.origin).read_text())
    for node in tree.body:
        names = [alias.name for alias in node.names] if isinstance(node, ast.Import) else (
            [node.module] if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 else [])
        for name in names:
            if name.startswith("mirage_gsd."):
                for parent in range(name.count(".") + 1):  # a package runs its __init__ too
                    _project_imports(".".join(name.split(".")[:parent + 1]), seen)
    return seen


def test_the_fork_server_preloads_what_every_loader_hands_its_workers(monkeypatch):
    """A fork server skips a preload name it cannot import without a word: every dataset, collate
    and start function a loader gives its workers must come from a module the preload reaches."""
    import multiprocessing as mp

    from mirage_gsd.gsd.data import datasets, negatives, paired, photos, sampler
    from mirage_gsd.gsd.mask import data as mask_data

    asked = []
    monkeypatch.setattr(type(mp.get_context("forkserver")), "set_forkserver_preload",
                        lambda self, names: asked.append(list(names)))
    assert sampler.worker_options(2)["multiprocessing_context"] == "forkserver"
    gsd_reach = set().union(*(_project_imports(name) for name in asked[-1] if name != "__main__"))
    handed = [datasets.InstanceDataset, datasets.TrainDataset, datasets.SceneCropsDataset, datasets.collate_views,
              negatives.NegativesDataset, paired.PairedTrainDataset, paired.collate_pairs, photos.ImageFolderDataset,
              photos.collate_photos, sampler.SharedEpoch, sampler.worker_options(1)["worker_init_fn"]]
    assert not [thing for thing in handed if thing.__module__ not in gsd_reach]

    module = mask_data.MaskDataModule.__new__(mask_data.MaskDataModule)
    module.num_workers = 2
    module._workers()
    mask_reach = set().union(*(_project_imports(name) for name in asked[-1] if name != "__main__"))
    handed = [mask_data.MaskTrainDataset, mask_data.MaskInstanceDataset, mask_data.PeopleDataset,
              mask_data.collate_groups, mask_data.collate_instances, mask_data.collate_negatives,
              mask_data.collate_people]
    assert gsd_reach < mask_reach
    assert not [thing for thing in handed if thing.__module__ not in mask_reach]
    assert sampler.worker_options(0) == {"num_workers": 0}
    assert len(asked) == 3
