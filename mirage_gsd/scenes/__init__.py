"""The scene model both the benchmark and training stand on: 3D-Mirage scenes and their LabelMe
annotations (``annotations``), the scene-level split (``split``), the crop instances and their
manifest (``instances``) and the one view rule every model sees (``views``). Imports foundations
only (``io``, ``pixels``), so ``gsd`` and ``benchmark`` can both use it without standing on each other."""
