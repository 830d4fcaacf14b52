"""The 3D-Mirage benchmark: getting its data onto disk (:mod:`~mirage_gsd.benchmark.datasets`)."""
