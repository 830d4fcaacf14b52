"""Training and evaluation data for GSD: the DataModule, negatives, painting/twin pairs, the
resumable 4:1 sampler, the skip log for unreadable items and the photo folders ``predict`` reads."""
