"""Mirage World: a procedural street world where monocular depth hallucinates, with ground truth.

One file per seam, imports flowing one way: ``camera`` -> ``materials`` -> ``primitives`` (ray
casting) -> ``render`` (lighting, shading) -> ``layouts`` (settings, objects, placement) ->
``paint`` (illusions, scenes) -> ``writer`` (the dataset on disk, the ``world`` command); then
``views`` (full and crop views like a photo's), ``teacher`` (the small depth teacher trained on
real objects only) and ``report`` (ground-truth checks of a teacher and its student).
"""
