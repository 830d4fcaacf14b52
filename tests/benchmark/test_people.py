"""Held-out real people (`data negatives --masks DIR`): a fifth of Penn-Fudan with its PedMasks, never
among the training negatives, read back by the mirage mask's evaluation (mirage_gsd/gsd/mask/data.py)."""

import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mirage_gsd.benchmark.datasets import PEOPLE_EVERY, describe, unpack_negatives
from mirage_gsd.gsd.mask.data import PeopleDataset, collate_people
from mirage_gsd.scenes.views import ViewRenderer

NAMES = [f"FudanPed{i:05d}" for i in range(1, 11)]


def _png(array: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", array)
    assert ok
    return data.tobytes()


@pytest.fixture
def pennfudan_zip(tmp_path: Path) -> Path:
    path = tmp_path / "PennFudanPed.zip"
    rng = np.random.default_rng(0)
    with zipfile.ZipFile(path, "w") as archive:
        for index, name in enumerate(NAMES):
            archive.writestr(f"PennFudanPed/PNGImages/{name}.png", _png(rng.integers(0, 255, (40, 60, 3), dtype=np.uint8)))
            mask = np.zeros((40, 60), np.uint8)
            mask[5:35, 10 + index:20 + index] = 1  # one pedestrian, a different place per photo
            archive.writestr(f"PennFudanPed/PedMasks/{name}_mask.png", _png(mask))
    return path


def test_a_fifth_of_penn_fudan_is_held_out_with_its_masks(pennfudan_zip, tmp_path):
    out, people = tmp_path / "negatives", tmp_path / "people"
    summary = unpack_negatives(out, pennfudan=pennfudan_zip, people=people)
    trained = {p.stem for p in (out / "pennfudan").glob("*.png")}
    held = {p.stem for p in (people / "images").glob("*.png")}
    assert len(held) == len(NAMES) // PEOPLE_EVERY
    assert not trained & held
    assert trained | held == set(NAMES)
    assert {p.name for p in (people / "masks").glob("*.png")} == {f"{stem}_mask.png" for stem in held}
    assert summary["people"] == len(held)
    assert "held-out people" in describe(summary)
    with pytest.raises(ValueError, match="outside"):
        unpack_negatives(out, pennfudan=pennfudan_zip, people=out / "people")


def test_the_people_views_carry_their_pedestrians(pennfudan_zip, tmp_path):
    people = tmp_path / "people"
    unpack_negatives(tmp_path / "negatives", pennfudan=pennfudan_zip, people=people)
    dataset = PeopleDataset(people, ViewRenderer((40, 60), (40, 60)))
    batch = collate_people([dataset[i] for i in range(len(dataset))])
    assert batch["kind"] == "people"
    assert batch["full_people"].shape == (len(dataset), 1, 40, 60)
    stem = dataset.items[0][0].stem
    expected = cv2.imread(str(people / "masks" / f"{stem}_mask.png"), cv2.IMREAD_UNCHANGED) > 0
    torch.testing.assert_close(batch["full_people"][0, 0], torch.from_numpy(expected.astype(np.float32)))
    (people / "masks" / f"{stem}_mask.png").unlink()
    with pytest.raises(ValueError, match="data.people"):
        PeopleDataset(people, ViewRenderer((40, 60), (40, 60)))
