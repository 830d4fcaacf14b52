"""Scene-level split: the released 3D-Mirage protocol (sorted keys, RandomState(1337) permutation)."""

import random

import numpy as np
import pytest

from mirage_gsd.scenes.split import split_counts, split_scenes


def release_keys(n=468):
    """Keys that sort differently as strings than as numbers, shuffled, as a folder listing might be."""
    keys = [f"scene_{i}" for i in range(n)]
    random.Random(0).shuffle(keys)
    return keys


def reference_test_set(keys, seed, share):
    """The rule written out from docs/design.md ("Split"), independently of split_scenes."""
    by_name = sorted(keys)
    permuted = [by_name[i] for i in np.random.RandomState(seed).permutation(len(by_name))]
    return set(permuted[: int(round(share * len(by_name)))]), permuted


def test_release_sizes_and_reference_test_set():
    keys = release_keys()
    split = split_scenes(keys)
    test = {k for k, s in split.items() if s == "test"}
    train = {k for k, s in split.items() if s == "train"}
    assert (len(test), len(train)) == (47, 421)
    expected, _ = reference_test_set(keys, 1337, 0.10)
    assert test == expected


def test_val_follows_test_and_leaves_it_unchanged():
    keys = release_keys()
    plain = split_scenes(keys)
    with_val = split_scenes(keys, val_share=0.10)
    assert {k for k, s in with_val.items() if s == "test"} == {k for k, s in plain.items() if s == "test"}
    _, permuted = reference_test_set(keys, 1337, 0.10)
    assert {k for k, s in with_val.items() if s == "val"} == set(permuted[47:94])
    assert sum(s == "train" for s in with_val.values()) == 468 - 94


def test_scene_level_and_order_free():
    keys = release_keys(100)
    split = split_scenes(keys, seed=5, test_share=0.2, val_share=0.1)
    assert set(split) == set(keys)
    assert set(split.values()) == {"train", "val", "test"}
    groups = [{k for k, s in split.items() if s == name} for name in ("train", "val", "test")]
    assert sum(len(g) for g in groups) == len(keys)
    assert len(set.union(*groups)) == len(keys)
    assert [len(g) for g in groups] == [70, 10, 20]
    assert split_scenes(list(reversed(keys)), seed=5, test_share=0.2, val_share=0.1) == split


def test_seed_changes_the_test_set():
    keys = release_keys()
    first = {k for k, s in split_scenes(keys, seed=1337).items() if s == "test"}
    other = {k for k, s in split_scenes(keys, seed=1).items() if s == "test"}
    assert first != other
    assert len(other) == 47


@pytest.mark.parametrize("n", [0, 1, 9, 10, 15, 468])
def test_counts_use_round(n):
    assert split_counts(n, 0.10, 0.0) == (n - round(0.1 * n), 0, round(0.1 * n))


def test_bad_arguments():
    with pytest.raises(ValueError, match="unique"):
        split_scenes(["a", "b", "a"])
    with pytest.raises(ValueError, match="test_share"):
        split_scenes(["a", "b"], test_share=1.5)
    with pytest.raises(ValueError, match="no room"):
        split_scenes([f"k{i}" for i in range(10)], test_share=0.6, val_share=0.6)
