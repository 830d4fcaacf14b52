"""Paired batches (mirage_gsd/gsd/data/paired.py): a painting and its own real twin, with the twin's object mask."""

import cv2
import numpy as np
import pytest
import torch

from mirage_gsd.gsd.data.datamodule import MirageDataModule

SIZE = (80, 60)  # (w, h) of the world images
VIEW = (30, 40)  # (h, w) of both views
KEYS = [f"{i:05d}" for i in range(6)]


@pytest.fixture
def tiny_world(tmp_path, write_scene):
    """Mirage World's layout: scenes/, twins/, masks/{scenes,twins}/; every twin and mask unique per scene."""
    world = tmp_path / "world"
    for folder in ("twins", "masks/twins", "masks/scenes"):
        (world / folder).mkdir(parents=True)
    for i, key in enumerate(KEYS):
        write_scene(world / "scenes", key, [[(5, 5), (75, 5), (75, 55), (5, 55)]], SIZE)
        rng = np.random.default_rng(i)
        cv2.imwrite(str(world / "twins" / f"{key}.png"), rng.integers(0, 255, (SIZE[1], SIZE[0], 3), dtype=np.uint8))
        twin_mask = np.zeros((SIZE[1], SIZE[0]), np.uint8)
        twin_mask[10 + 3 * i : 30 + 3 * i, 8 + 5 * i : 20 + 5 * i] = 1 + i  # object ids, off-centre: a flip shows
        cv2.imwrite(str(world / "masks" / "twins" / f"{key}.png"), twin_mask)
        cv2.imwrite(str(world / "masks" / "scenes" / f"{key}.png"), np.zeros_like(twin_mask))
    return world


def _datamodule(world, paired):
    return MirageDataModule(root=str(world / "scenes"), batch_size=4, full_size=VIEW, crop_size=VIEW, hflip=0.5,
                            jitter=0.0, crops_per_scene=1, paired_twins=paired, depth=None)


def _twin_view(world, key):
    image = cv2.imread(str(world / "twins" / f"{key}.png"))[..., ::-1].astype(np.float32) / 255.0
    return torch.from_numpy(cv2.resize(image, VIEW[::-1], interpolation=cv2.INTER_AREA)).permute(2, 0, 1)


def _mask_view(world, key, box=None):
    mask = cv2.imread(str(world / "masks" / "twins" / f"{key}.png"), cv2.IMREAD_UNCHANGED) > 0
    if box is not None:
        x1, y1, x2, y2 = (int(v) for v in box)
        mask = mask[y1:y2, x1:x2]
    # nearest neighbour at pixel centres, the rule the depth views follow
    rows = ((np.arange(VIEW[0]) + 0.5) * mask.shape[0] / VIEW[0]).astype(int)
    cols = ((np.arange(VIEW[1]) + 0.5) * mask.shape[1] / VIEW[1]).astype(int)
    return torch.from_numpy(mask[np.ix_(rows, cols)]).float()


def test_a_paired_batch_holds_each_painting_and_its_own_twin_with_the_twins_object_mask(tiny_world):
    datamodule = _datamodule(tiny_world, paired=True)
    datamodule.setup("fit")
    batches = list(datamodule.train_dataloader())
    assert batches
    flips = set()
    for batch in batches:
        n = len(batch["scene"])
        assert n % 2 == 0
        assert batch["full_objects"].shape == (n, 1, *VIEW)
        assert batch["crop_objects"].shape == (n, 1, *VIEW)
        for k in range(0, n, 2):
            key = batch["scene"][k]
            assert batch["scene"][k + 1] == key  # the painting's own twin, not another scene's
            assert not batch["is_negative"][k]
            assert batch["is_negative"][k + 1]
            assert batch["crop_roi"][k].sum() > 0
            assert batch["crop_roi"][k + 1].sum() == 0
            torch.testing.assert_close(batch["crop_box"][k], batch["crop_box"][k + 1])  # the same crop
            view, mask = _twin_view(tiny_world, key), _mask_view(tiny_world, key)
            flipped = torch.allclose(batch["full"][k + 1], view.flip(-1), atol=1e-6)
            assert flipped or torch.allclose(batch["full"][k + 1], view, atol=1e-6)
            flips.add(flipped)
            expected = mask.flip(-1) if flipped else mask
            assert expected.sum() > 0
            torch.testing.assert_close(batch["full_objects"][k + 1, 0], expected)
            x1, y1, x2, y2 = batch["crop_box"][k].tolist()
            box = [SIZE[0] - x2, y1, SIZE[0] - x1, y2] if flipped else [x1, y1, x2, y2]  # the box before the flip
            crop_mask = _mask_view(tiny_world, key, box)
            torch.testing.assert_close(batch["crop_objects"][k + 1, 0], crop_mask.flip(-1) if flipped else crop_mask)
            assert batch["full_objects"][k].sum() == 0  # the painting's scene mask here is empty
    assert flips == {True, False}  # both orientations met: the mask followed the image's flip
    for batch in batches:  # every pair of this world is a painting and its twin: all listed, in order
        assert batch["pairs"].tolist() == [[k, k + 1] for k in range(0, len(batch["scene"]), 2)]


def test_val_twins_render_each_val_scenes_twin_with_the_instances_views(tiny_world):
    datamodule = MirageDataModule(root=str(tiny_world / "scenes"), batch_size=4, full_size=VIEW, crop_size=VIEW,
                                  crops_per_scene=1, depth=None, val_twins=True)
    datamodule.setup("fit")
    batch = next(iter(datamodule.val_dataloader()))
    assert batch["crop_twin"].shape == batch["crop"].shape
    for k, key in enumerate(batch["scene"]):
        torch.testing.assert_close(batch["full_twin"][k], _twin_view(tiny_world, key), atol=1e-6, rtol=0)  # never flipped
    plain = MirageDataModule(root=str(tiny_world / "scenes"), batch_size=4, full_size=VIEW, crop_size=VIEW,
                             crops_per_scene=1, depth=None)
    plain.setup("fit")
    assert "crop_twin" not in next(iter(plain.val_dataloader()))  # off by default


def test_without_the_option_batches_carry_no_object_masks(tiny_world):
    datamodule = _datamodule(tiny_world, paired=False)
    datamodule.setup("fit")
    batch = next(iter(datamodule.train_dataloader()))
    assert "full_objects" not in batch
    assert "crop_objects" not in batch
    assert not batch["is_negative"].any()


def test_paired_batches_need_an_even_batch_size(tiny_world):
    with pytest.raises(ValueError, match="even"):
        MirageDataModule(root=str(tiny_world / "scenes"), batch_size=3, paired_twins=True)


@pytest.mark.parametrize("broken", ["twins", "scenes"])
def test_an_unreadable_twin_or_painting_replaces_the_whole_pair_and_is_named(tiny_world, broken):
    datamodule = _datamodule(tiny_world, paired=True)
    datamodule.setup("fit")
    dataset = datamodule.train_dataloader().dataset
    key = dataset.train.illusions.scenes[1].key  # a train scene; broken after setup, as on a failing disk
    bad = tiny_world / broken / f"{key}.png"
    bad.write_bytes(bad.read_bytes()[:40])  # a truncated PNG
    items = [dataset[i] for i in range(dataset.n_illusion)]
    messages = [m for painting, _ in items for m in painting["skipped"]]
    assert messages
    assert all(str(bad) in m for m in messages)
    scenes = []
    for painting, twin in items:
        assert painting["scene"] == twin["scene"] != key  # the replacement pair is a real pair
        torch.testing.assert_close(twin["full"].flip(-1) if not torch.allclose(twin["full"], _twin_view(tiny_world, twin["scene"]), atol=1e-6)
                                   else twin["full"], _twin_view(tiny_world, twin["scene"]), atol=1e-6, rtol=0)
        scenes.append(painting["scene"])
    assert key not in scenes
    assert len(scenes) == dataset.n_illusion
    batch = next(iter(datamodule.train_dataloader()))
    assert batch["full"].shape[0] == 4  # batches keep their size


def test_val_twins_stay_out_of_the_training_negatives(tiny_world):
    import os
    import shutil

    negatives = tiny_world / "train_twins"  # the demo's folder: every non-test twin, linked or copied
    negatives.mkdir()
    for k, key in enumerate(KEYS):
        source = tiny_world / "twins" / f"{key}.png"
        os.link(source, negatives / source.name) if k % 2 else shutil.copy2(source, negatives / f"copy_{key}.png")

    def setup(val_twins):
        datamodule = MirageDataModule(root=str(tiny_world / "scenes"), batch_size=4, full_size=VIEW, crop_size=VIEW,
                                      crops_per_scene=1, depth=None, negatives=[str(negatives)], val_twins=val_twins)
        datamodule.setup("fit")
        return datamodule

    selective = setup(True)
    val_keys = {r["scene"] for r in selective.val_dataset.records}
    assert val_keys
    assert val_keys < set(KEYS)
    kept = {path.stem.removeprefix("copy_") for _, path in selective.train_dataset.negatives.items}
    assert kept == set(KEYS) - val_keys  # linked or copied, a validation twin is not trained on
    assert {p.stem.removeprefix("copy_") for p in selective.train_dataset.negatives.excluded} == val_keys
    plain = setup(False)  # without val twins nothing is left out
    assert len(plain.train_dataset.negatives.items) == len(KEYS)
    assert not plain.train_dataset.negatives.excluded
