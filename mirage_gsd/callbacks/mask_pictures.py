"""The mirage mask's pictures at every validation of its fit: a few validation instances, each view's
image with its painted ROI, the mask ``m`` and the gate ``m'`` the validation just chose."""

from __future__ import annotations

from pathlib import Path

from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities import rank_zero_only

from mirage_gsd.benchmark.viz import plot_mask_examples


class MaskPictures(Callback):
    """Writes ``<log dir>/mask_images/step_<S>.png`` after each validation of a mask fit (``count=0``: none).

    Reads what :class:`~mirage_gsd.gsd.mask.module.MaskModule` keeps of the validation (``last_examples``,
    ``last_results["val"]``) and draws it with :func:`mirage_gsd.benchmark.viz.plot_mask_examples`."""

    def __init__(self, count: int = 4):
        self.count = count
        self.written: list[Path] = []

    @rank_zero_only
    def on_validation_end(self, trainer, pl_module) -> None:
        examples = getattr(pl_module, "last_examples", [])[: self.count]
        result = getattr(pl_module, "last_results", {}).get("val")
        if trainer.sanity_checking or not examples or result is None or result.get("step") != trainer.global_step:
            return
        gate = result["gate"]
        folder = Path(trainer.log_dir or trainer.default_root_dir) / "mask_images"
        folder.mkdir(parents=True, exist_ok=True)
        title = (f"step {trainer.global_step}: gate threshold {gate['threshold']:g}, dilation {gate['dilation']}, "
                 f"blur {gate['sigma']:g}; soft IoU {result['soft_iou']:.3f}")
        self.written.append(plot_mask_examples(examples, gate["threshold"], folder / f"step_{trainer.global_step}.png",
                                               title))


__all__ = ["MaskPictures"]
