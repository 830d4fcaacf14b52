"""The network behind a ``models.yaml`` entry: built the same way on every load, so a resumed cache stays consistent.

Plugins and exports are built here through :mod:`mirage_gsd.registry`; the kinds that need code
above the benchmark (a GSD checkpoint, Mirage World's ground truth) are served by callables the
caller passes in (:data:`CheckpointLoader`, :data:`TruthWriter`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from mirage_gsd.benchmark.probe.entries import ModelEntry
from mirage_gsd.benchmark.probe.errors import ProbeError

MODEL_SEED = 0  # random-init weights are drawn from this seed (see load_model)

#: builds the network of a ``kind: checkpoint`` entry: ``(entry, device) -> network``. A GSD
#: checkpoint needs the taming method's module, which lives above the benchmark: the caller passes
#: it (``python -m mirage_gsd probe`` passes :func:`mirage_gsd.inference.probe_loader.probe_network`).
CheckpointLoader = Callable[["ModelEntry", str], Any]
#: writes a ``kind: ground_truth`` entry's predictions: ``(records, folder, size, plane, on_saved)``
#: (Mirage World's reference rows: :func:`mirage_gsd.callbacks.world_report.write_truth_predictions`)
TruthWriter = Callable[..., None]


def load_model(entry: ModelEntry, device: str = "cpu", load_checkpoint: CheckpointLoader | None = None):
    """The entry's network on ``device`` in eval mode: ``images (B, 3, H, W) in [0, 1] -> (B, 1, h, w)``;
    a checkpoint entry is built by ``load_checkpoint`` (see :data:`CheckpointLoader`), and an export entry
    too where it is given (the export as ``load_model`` reads it: its mask, its repair, ``who``).

    Built under ``torch.manual_seed(MODEL_SEED)`` inside a forked RNG: a randomly initialized
    model (a tiny plugin, a checkpoint's random base) is the same on every load, so a resumed
    cache stays consistent, and the caller's RNG state is left alone.
    """
    import torch

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(MODEL_SEED)
        if entry.kind == "export" and load_checkpoint is not None:  # as load_model reads it: tamed, or its teacher
            return load_checkpoint(entry, device)
        if entry.kind in ("plugin", "export"):
            from mirage_gsd.registry import PRETRAINED_FLAG, BaseModelNotFound, create_backbone

            try:
                net = create_backbone(entry.backbone, **entry.args)
            except BaseModelNotFound as err:  # the probe's own setting, not fit's --model.backbone_args.pretrained
                raise ProbeError(f"model {entry.name!r}", str(err).replace(PRETRAINED_FLAG, probe_pretrained_setting(entry))) \
                    from None
            except (OSError, KeyError, TypeError, ValueError) as err:
                source = entry.args.get("pretrained") or entry.backbone
                raise ProbeError(source, f"cannot build model {entry.name!r} ({type(err).__name__}: {err})") from None
            return net.to(device).eval()
        if entry.kind == "checkpoint":
            if load_checkpoint is None:
                raise ProbeError(entry.path, f"model {entry.name!r}: kind 'checkpoint' needs a checkpoint loader "
                                             "(python -m mirage_gsd probe passes one)")
            return load_checkpoint(entry, device)
    raise ValueError(f"model {entry.name!r} of kind {entry.kind!r} has no network to load")


def probe_pretrained_setting(entry: ModelEntry) -> str:
    """Where a probe entry names its base model, for an error that asks to change it."""
    if entry.kind == "export":
        return f"the 'path' of entry {entry.name!r} in the models file (the merged export folder)"
    return (f"'pretrained' in the args of entry {entry.name!r} in the models file (a local folder, or a hub id "
            "in the hub cache: HF_HOME)")
