"""Scene-level train/val/test split of 3D-Mirage, reproducing the released protocol.

Released rule (docs/design.md, "Split"): scene keys in sorted order, ``numpy.random.RandomState(seed)
.permutation(n)`` indexes them; the first ``round(test_share * n)`` permuted keys are test (47 of
468), the next ``round(val_share * n)`` are val, the rest train (421 of 468 without val). The split
is per scene, so a scene's crops never straddle splits.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

import numpy as np

from mirage_gsd.scenes.protocol import DEFAULT_SEED

SPLITS = ("train", "val", "test")


def split_counts(n: int, test_share: float = 0.10, val_share: float = 0.0) -> tuple[int, int, int]:
    """(train, val, test) sizes for ``n`` scenes; Python's ``round`` as in the released protocol."""
    for name, share in (("test_share", test_share), ("val_share", val_share)):
        if not 0.0 <= share <= 1.0:
            raise ValueError(f"{name} must lie in [0, 1], got {share}")
    n_test = round(test_share * n)
    n_val = round(val_share * n)
    if n_test + n_val > n:
        raise ValueError(f"test_share {test_share} + val_share {val_share} leave no room in {n} scenes")
    return n - n_test - n_val, n_val, n_test


def split_scenes(
    keys: Sequence[str], seed: int = DEFAULT_SEED, test_share: float = 0.10, val_share: float = 0.0
) -> dict[str, str]:
    """Map every scene key to ``"train"``, ``"val"`` or ``"test"``; the input order does not matter."""
    ordered = sorted(keys)
    duplicates = sorted(key for key, count in Counter(ordered).items() if count > 1)
    if duplicates:
        raise ValueError(f"scene keys must be unique; repeated: {duplicates[:5]}")
    _, n_val, n_test = split_counts(len(ordered), test_share, val_share)
    order = np.random.RandomState(seed).permutation(len(ordered))
    split = {}
    for rank, index in enumerate(order):
        # val comes after test, so adding a val share never changes the test set
        split[ordered[index]] = "test" if rank < n_test else "val" if rank < n_test + n_val else "train"
    return split
