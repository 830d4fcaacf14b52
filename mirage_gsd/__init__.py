"""mirage-gsd: probe, score and tame 3D hallucinations of monocular depth models."""

__version__ = "0.1.0"
