"""The scene model both the benchmark and training stand on: 3D-Mirage scenes and their LabelMe
annotations (``annotations``), the scene-level split (``split``), the crop instances and their
manifest (``instances``), the one view rule every model sees (``views``) and the released protocol's
constants (``protocol``). It lies below both ``gsd`` and ``benchmark``, so both use it without standing
on each other (the layers are in docs/design.md)."""
