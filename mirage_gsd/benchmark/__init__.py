"""The 3D-Mirage benchmark: scenes and their LabelMe annotations, the manifest of crops and the
scene-level split, the context views every model sees, DCS/CCS scoring of saved predictions, the
multi-model probe, the real-depth preservation benchmarks and the figures. Imports foundations and
metrics only; what it needs from above (a checkpoint loader, reference rows) is passed in."""
