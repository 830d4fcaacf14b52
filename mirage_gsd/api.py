"""The stable Python entry point: ``from mirage_gsd.api import load_model``.

    model = load_model("runs/quickstart/checkpoints/final.ckpt")  # a checkpoint, an export folder or a plugin name
    depth = model.infer("photo.jpg")                             # float32 (H, W) at the photo's size

The implementation lives in :mod:`mirage_gsd.inference.api`; this module only names it.
"""

from mirage_gsd.inference.api import DepthModel, load_model, load_photo

__all__ = ["DepthModel", "load_model", "load_photo"]
