"""The 3D-Mirage benchmark: DCS/CCS scoring of saved predictions, the multi-model probe, the
real-depth preservation benchmarks, the figures and getting the data. The scenes it scores (their
annotations, instances, split and views) are :mod:`mirage_gsd.scenes`. Independent of ``gsd`` (the
layers are in docs/design.md); what it needs from above (a checkpoint loader, reference rows) is
passed in."""
