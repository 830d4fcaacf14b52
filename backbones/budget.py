"""The memory budget of what a file may ask to be built: every size that allocates, checked before
a tensor is made.

A checkpoint, an export folder, a ``models.yaml`` entry or a base model's own JSON files come from
whoever shared them, and a size in them is memory: an ``input_size`` of 100000 asks for 90 GB, a
``hidden_size`` of 10^6 for 4 TB. The numbers live here, in the lowest layer both the adapters
and the framework import (plain Python, no torch), so each has one home:
:func:`check_model_bytes` counts a model's parameters on the ``meta`` device before its real
tensors exist; the adapters bound what they read from a folder's JSON files; the framework bounds
a file's adapter arguments (:class:`backbones.base.Option`), LoRA adapters and mirage masks.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

#: the longest side, in pixels, of an image a network is asked to process (an adapter's input /
#: processing size, a processor config's ``size``, Marigold's processing resolution)
MAX_PROCESSING_SIDE = 4096
#: a model's parameters and buffers, float32 bytes, counted on the meta device before it is built
#: (Marigold's UNet + VAE: 3.8 GB; Depth-Anything-V2-Large: 1.3 GB)
MAX_MODEL_BYTES = 8 * 2**30
#: a LoRA adapter's rank (a checkpoint's ``lora.r``, an ``adapter_config.json``'s ``r``)
MAX_LORA_RANK = 4096
#: a LoRA adapter's parameters, estimated from the modules it targets before peft builds it
#: (1 GiB in float32; the paper's Marigold adapter at r 16 has 16.2M)
MAX_ADAPTER_PARAMETERS = 2**28
#: a mirage mask's activation elements for one image: the sum of its widths times its input pixels
#: (the default 16/32/48 U-Net at 96x128 needs 1.2M; widths [256, 4] at 4096x4096 would be 4.4G)
MAX_MASK_ACTIVATION_ELEMENTS = 2**28
#: a JSON config a loader reads (``config.json``, ``preprocessor_config.json``, ``adapter_config.json``,
#: ``model_index.json``, ``scheduler_config.json``; the released ones are under 10 KiB)
MAX_CONFIG_FILE_BYTES = 2**20
#: a ``.safetensors`` file's JSON header (Marigold's UNet: about 100 KiB for 686 tensors)
MAX_SAFETENSORS_HEADER_BYTES = 2**24

FLOAT32_BYTES = 4
#: the count of every (label, config) measured in this process: a tiny default is built hundreds of
#: times in a test run, and a meta-device build costs most of what the real one does at that size
_COUNTED: dict[tuple[str, str], int] = {}


class BudgetExceeded(ValueError):
    """A size over this module's budget; the message names where it came from and the limit."""


def model_bytes(build: Callable[[], Any]) -> int:
    """float32 bytes of the parameters and buffers of the module ``build()`` returns, built on the
    ``meta`` device: shapes without storage, so a model of any size costs nothing to count."""
    import torch

    with torch.device("meta"):
        module = build()
    tensors = (*module.parameters(), *module.buffers())
    return FLOAT32_BYTES * sum(tensor.numel() for tensor in tensors)


def check_model_bytes(build: Callable[[], Any], where: str, config: Any = None) -> None:
    """Refuse, naming ``where``, a model whose float32 weights would pass :data:`MAX_MODEL_BYTES`;
    ``config`` (the mapping or config object it is built from) names its largest size as the likely
    culprit, and keys the count: the same ``where`` and ``config`` are counted once per process."""
    import json

    settings = config.to_dict() if hasattr(config, "to_dict") else config
    key = (where, json.dumps(settings, sort_keys=True, default=str))
    if key not in _COUNTED:
        _COUNTED[key] = model_bytes(build)
    size = _COUNTED[key]
    if size > MAX_MODEL_BYTES:
        culprit = largest_size(config)
        hint = f"; its largest size: {culprit[0]} = {culprit[1]}" if culprit else ""
        raise BudgetExceeded(f"{where}: describes a model of {size / 2**30:.1f} GiB of float32 weights, over the "
                             f"budget of {MAX_MODEL_BYTES / 2**30:.0f} GiB (backbones.budget.MAX_MODEL_BYTES){hint}")


def _sizes(value: Any, name: str) -> Iterator[tuple[str, int]]:
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _sizes(item, f"{name}.{key}" if name else str(key))
    elif isinstance(value, (list, tuple)):
        for index, item in enumerate(value):
            yield from _sizes(item, f"{name}[{index}]")
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        yield name, value


def largest_size(config: Any) -> tuple[str, int] | None:
    """The dotted key and value of the largest number in a config mapping (or its ``to_dict()``)."""
    if hasattr(config, "to_dict"):
        config = config.to_dict()
    sizes = list(_sizes(config, "")) if isinstance(config, dict) else []
    return max(sizes, key=lambda item: item[1]) if sizes else None


def check_side(value: Any, where: str, low: int = 1) -> int:
    """``value`` as a processing side in ``[low, MAX_PROCESSING_SIDE]`` pixels, or a :class:`BudgetExceeded`
    naming ``where`` (a file and its key)."""
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= MAX_PROCESSING_SIDE:
        raise BudgetExceeded(f"{where}: expected an integer side in [{low}, {MAX_PROCESSING_SIDE}] pixels "
                             f"(backbones.budget.MAX_PROCESSING_SIDE), got {value!r}")
    return value


def read_config_file(path: Any) -> dict:
    """A loader's JSON config file as a mapping, within :data:`MAX_CONFIG_FILE_BYTES`, or a ``ValueError``
    naming the file: not a regular file (a FIFO, a device), too large, not UTF-8 JSON (``NaN`` and
    ``Infinity`` included), nested too deep for the parser, or not a mapping."""
    import json
    import os
    import stat

    # O_NONBLOCK: a FIFO named config.json opens at once (and is refused) instead of waiting for a writer
    with os.fdopen(os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0)), "rb") as handle:
        status = os.fstat(handle.fileno())
        if not stat.S_ISREG(status.st_mode):
            raise ValueError(f"{path}: not a regular file (a FIFO, a device or a folder): refused unread")
        if status.st_size > MAX_CONFIG_FILE_BYTES:
            raise BudgetExceeded(f"{path}: {status.st_size:,} bytes, over the {MAX_CONFIG_FILE_BYTES:,} bytes a config "
                                 "file may hold (backbones.budget.MAX_CONFIG_FILE_BYTES)")
        data = handle.read(MAX_CONFIG_FILE_BYTES + 1)

    def refuse_constant(name: str):
        raise ValueError(f"{name} is not a JSON number")

    try:
        value = json.loads(data.decode("utf-8"), parse_constant=refuse_constant)
    except (UnicodeDecodeError, ValueError, RecursionError) as err:
        raise ValueError(f"{path}: not a readable JSON config ({type(err).__name__}: {str(err)[:120]})") from None
    if not isinstance(value, dict):
        raise ValueError(f"{path}: the file holds a JSON {type(value).__name__}, not a mapping")
    return value
