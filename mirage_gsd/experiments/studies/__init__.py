"""Studies: runs of the LightningCLI and the loaders, compared and tabulated. The world study of GSD
variants (``world_study``), what a mask buys a student (``mask_study``), the gate chosen for the
student it gates (``mask_gate``), mask designs over seeds and the one to ship (``mask_views``), and
the side-by-side worker processes they share (``jobs``)."""
