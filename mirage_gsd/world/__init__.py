"""Mirage World: a procedural street world where monocular depth hallucinates, with ground truth.

A pinhole camera 1.2-1.8 m above a street looks down at real 3D objects (boxes, steps, cylinders,
spherical caps, gaussian mounds, pits, dents, kerbs) and at *paintings* of such objects: the
object's appearance from this very camera painted anamorphically on the flat surface it stands
on, so its ground-truth depth is the plane. Each painted scene comes with its real twin (the
painted objects real) and its flat control (the paintings removed). Same file formats as the
3D-Mirage release, plus depth, masks and meta.

One file per seam, imports flowing one way: ``camera`` -> ``materials`` -> ``primitives`` (ray
casting) -> ``rendering`` (light, shading, shadows) -> ``layouts`` (settings, objects) -> ``paint``
(paintings and their cues) -> ``scenes`` (painted scenes, twins, negatives, crop views) ->
``writer`` (the dataset on disk); ``views`` (full and crop views like a photo's). The package is
the generator alone (numpy and OpenCV): the world teacher, its report and the study that use it
are experiments (:mod:`mirage_gsd.experiments`), the ``world`` command is the CLI's.
"""

from mirage_gsd.world.camera import Camera
from mirage_gsd.world.layouts import HOLE_KINDS, OBJECT_KINDS
from mirage_gsd.world.paint import SHADOW_MODES, PaintCue
from mirage_gsd.world.scenes import (
                                     DEFAULT_SIZE,
                                     GENERATOR_VERSION,
                                     WorldNegative,
                                     WorldScene,
                                     make_negative,
                                     make_scene,
                                     render_view,
)
from mirage_gsd.world.writer import generate_world, write_negative, write_scene

__all__ = ["Camera", "DEFAULT_SIZE", "GENERATOR_VERSION", "HOLE_KINDS", "OBJECT_KINDS", "PaintCue", "SHADOW_MODES",
           "WorldNegative", "WorldScene", "generate_world", "make_negative", "make_scene", "render_view",
           "write_negative", "write_scene"]
