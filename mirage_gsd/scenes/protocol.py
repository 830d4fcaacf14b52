"""The released 3D-Mirage protocol's constants, written once: every default that must match the
benchmark's own manifest and views reads them from here."""

#: the split and crop seed of the released manifest (the split, the crops, the world's held-out scenes)
DEFAULT_SEED = 1337
#: the least ROI share of a crop's area for the crop to be an instance
MIN_COVERAGE = 0.4
#: (H, W): the paper's processing size, the full and crop views every model sees
PAPER_VIEW_SIZE = (480, 640)
#: the two views of every instance: the whole image and its context-restricted crop (every figure that
#: depends on the view is reported for both)
VIEWS = ("full", "crop")
