"""A view and its flat control rendered together (``render_without``) equal two renders, bit for bit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mirage_gsd.world import make_scene
from mirage_gsd.world.primitives import screen_candidates
from mirage_gsd.world.rendering import render, render_without

SIZE = (96, 128)


def _equal(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    return a.dtype == b.dtype and np.array_equal(a, b)


# world 0's scenes 7 (a nested object), 11 (a painted pit: a plane loses its hole) and 34 (two paintings,
# one a dent)
@pytest.mark.parametrize("index", [7, 11, 34])
@pytest.mark.parametrize("crop", [None, (0.25, 0.2, 0.75, 0.7)])
def test_a_view_and_its_flat_control_equal_two_renders(index, crop):
    scene = make_scene(0, index, SIZE)
    layout = scene.layout
    camera = layout.camera
    if crop is not None:
        x1, y1, x2, y2 = crop
        camera = camera.crop((x1 * SIZE[1], y1 * SIZE[0], x2 * SIZE[1], y2 * SIZE[0]), SIZE)
    painted = {ill.uid for ill in scene.illusions}
    track = painted | {ill.nested_uid for ill in scene.illusions if ill.nested_uid is not None}
    prims, kept = layout.prims(), layout.prims(exclude=painted)

    # the shared rays are most of the picture: the pair is not two full renders in disguise
    removed = [c for p, c in zip(prims, screen_candidates(prims, camera), strict=True) if p.uid in painted]
    assert all(c is not None for c in removed)
    assert 0 < len(np.unique(np.concatenate(removed))) < 0.8 * SIZE[0] * SIZE[1]

    twin, flat = render_without(prims, kept, painted, camera, layout.lighting, track)
    expected_twin = render(prims, camera, layout.lighting, track)
    expected_flat = render(kept, camera, layout.lighting, track - painted)
    for field in dataclasses.fields(twin):
        assert _equal(getattr(twin, field.name), getattr(expected_twin, field.name)), field.name
        assert _equal(getattr(flat, field.name), getattr(expected_flat, field.name)), field.name
    assert not np.array_equal(twin.depth, flat.depth)  # the painted objects were there, and are gone
