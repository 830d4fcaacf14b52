# Beyond the paper (world only: needs twins/ and masks/twins/ beside the scenes): every illusion batch holds
# 4 paintings and their own real twins, the twins under preservation (mirage_gsd/gsd/data/paired.py).
# Overlay: python -m mirage_gsd fit --config configs/quickstart.yaml --config configs/world_study_paired.yaml
data:
  paired_twins: true
