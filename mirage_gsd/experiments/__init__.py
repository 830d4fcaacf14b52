"""Runs that compose the packages below: the quickstart demo, the Mirage World report (ground
truth, relief, selectivity), the world study of GSD variants and the world teacher's training."""
