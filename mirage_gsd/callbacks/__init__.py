"""Every Lightning callback the project ships, in one place: what a training run adds to the loop
(the final checkpoint, the bad-data report, the quiet progress bar, validation pictures), what a
test adds to its table (the second-order-space plot, the preservation benchmarks, Mirage World's
ground-truth report, the world study's per-variant report, real people kept on photographs) and
``predict``'s writer. They sit above ``gsd`` and ``benchmark`` (a callback drives a module and scores
with the benchmark's readers) and below ``experiments``, whose LightningCLI attaches them (the
layers are in docs/design.md)."""
