"""A model folder checked as data before a model library opens it: an export, a base model, an
adapter or a mask folder comes from whoever shared it, and transformers, diffusers and peft read
what they find there.

:func:`check_pretrained_folder` walks the folder and its subfolders (the diffusers layout is one
level deep) and refuses, in one ``ValueError`` naming the file: anything but regular files and
folders (a FIFO would hang the library that opens it); a JSON config over its size budget
or unreadable (read by :func:`backbones.budget.read_config_file`, the reader the adapters use too);
a ``.safetensors`` file whose header is over budget or claims other bytes than the file holds
(:func:`check_safetensors_file`); a ``.bin`` / ``.pt`` whose unpickling would need more than tensors
(:func:`check_tensor_pickle`); an ``adapter_config.json`` at the top of a model folder, which
transformers would follow to another base model and a peft config of the file's choosing.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from backbones.budget import MAX_SAFETENSORS_HEADER_BYTES, read_config_file

#: how deep below a model folder the check looks (diffusers keeps each part one level down)
FOLDER_DEPTH = 2
#: files a loader reads as a JSON config (the file names end so, or are one of these)
CONFIG_SUFFIX = "config.json"
CONFIG_NAMES = ("model_index.json", "model.safetensors.index.json", "diffusion_pytorch_model.safetensors.index.json")
#: files a loader may unpickle: each must open as tensors under ``torch.load(weights_only=True)``
PICKLE_SUFFIXES = (".bin", ".pt", ".pth")
#: bytes per element of each safetensors dtype
SAFETENSORS_DTYPE_BYTES = {
    "BOOL": 1, "U8": 1, "I8": 1, "F8_E5M2": 1, "F8_E4M3": 1, "I16": 2, "U16": 2, "F16": 2, "BF16": 2,
    "I32": 4, "U32": 4, "F32": 4, "I64": 8, "U64": 8, "F64": 8,
}
ADAPTER_CONFIG = "adapter_config.json"


def _files(folder: Path) -> list[Path]:
    found = []
    level = [folder]
    for _ in range(FOLDER_DEPTH):
        below = []
        for directory in level:
            for path in sorted(directory.iterdir()):
                if path.name.startswith("."):
                    continue
                (below if path.is_dir() else found).append(path)
        level = below
    return found


def is_config_file(path: Path) -> bool:
    return path.name.endswith(CONFIG_SUFFIX) or path.name in CONFIG_NAMES


def check_pretrained_folder(folder: str | os.PathLike, adapter: bool = False) -> None:
    """Refuse, naming the file, what in ``folder`` a model library must not be handed (module doc);
    ``adapter``: the folder is a peft adapter's, where ``adapter_config.json`` belongs."""
    root = Path(folder)
    if not adapter and (root / ADAPTER_CONFIG).is_file():
        raise ValueError(f"{root / ADAPTER_CONFIG}: a model folder holds no adapter config at its top (transformers "
                         "would load the base model and the peft settings it names); an export keeps it in adapter/")
    for path in _files(root):
        if not path.is_file():  # a FIFO would hang the library that opens it, a device would never end
            raise ValueError(f"{path}: not a regular file (a FIFO, a device or a broken link): a model folder holds "
                             "regular files and folders only")
        if is_config_file(path):
            read_config_file(path)
        elif path.suffix == ".safetensors":
            check_safetensors_file(path)
        elif path.suffix in PICKLE_SUFFIXES:
            check_tensor_pickle(path)


def check_safetensors_file(path: str | os.PathLike) -> dict:
    """The header of a ``.safetensors`` file, checked before any library maps it: at most
    :data:`~backbones.budget.MAX_SAFETENSORS_HEADER_BYTES`, JSON, every tensor of a known dtype with
    a shape whose bytes are its ``data_offsets``' span, and the spans filling exactly the bytes after
    the header. Returns ``{name: (dtype, shape)}``; a lie is a ``ValueError`` naming the file."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as handle:
        prefix = handle.read(8)
        if len(prefix) < 8:
            raise ValueError(f"{path}: not a safetensors file ({size} bytes, shorter than its header's length)")
        length = int.from_bytes(prefix, "little")
        if length > MAX_SAFETENSORS_HEADER_BYTES:
            raise ValueError(f"{path}: its safetensors header claims {length:,} bytes, over the budget of "
                             f"{MAX_SAFETENSORS_HEADER_BYTES:,} (backbones.budget.MAX_SAFETENSORS_HEADER_BYTES)")
        if 8 + length > size:
            raise ValueError(f"{path}: its safetensors header claims {length:,} bytes, more than the file's {size:,}")
        try:
            header = json.loads(handle.read(length).decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError) as err:
            raise ValueError(f"{path}: its safetensors header is not JSON ({type(err).__name__})") from None
    if not isinstance(header, dict):
        raise ValueError(f"{path}: its safetensors header is a {type(header).__name__}, not a mapping")
    data_bytes = size - 8 - length
    tensors, spans = {}, []
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        dtype, shape, offsets = _entry(path, name, entry)
        begin, end = offsets
        count = math.prod(shape) * SAFETENSORS_DTYPE_BYTES[dtype]
        if not 0 <= begin <= end <= data_bytes or end - begin != count:
            raise ValueError(f"{path}: tensor {name!r} claims {dtype} {list(shape)} ({count:,} bytes) at {list(offsets)}, "
                             f"which the file's {data_bytes:,} data bytes do not hold")
        tensors[name] = (dtype, tuple(shape))
        spans.append((begin, end))
    covered = 0
    for begin, end in sorted(spans):
        if begin != covered:
            raise ValueError(f"{path}: its tensors overlap or leave a gap at byte {covered:,} of the data")
        covered = end
    if covered != data_bytes:
        raise ValueError(f"{path}: its header describes {covered:,} data bytes, the file holds {data_bytes:,}")
    return tensors


def _entry(path: Path, name: str, entry) -> tuple[str, list[int], list[int]]:
    def whole(value) -> bool:
        return isinstance(value, int) and not isinstance(value, bool) and value >= 0

    if not isinstance(entry, dict):
        raise ValueError(f"{path}: tensor {name!r} has no dtype/shape/data_offsets entry")
    dtype, shape, offsets = entry.get("dtype"), entry.get("shape"), entry.get("data_offsets")
    if dtype not in SAFETENSORS_DTYPE_BYTES:
        raise ValueError(f"{path}: tensor {name!r} has an unknown dtype {dtype!r}")
    if not isinstance(shape, list) or len(shape) > 16 or not all(whole(side) for side in shape):
        raise ValueError(f"{path}: tensor {name!r} has no shape of at most 16 sizes, got {str(shape)[:80]}")
    if not isinstance(offsets, list) or len(offsets) != 2 or not all(whole(offset) for offset in offsets):
        raise ValueError(f"{path}: tensor {name!r} has no [begin, end] data_offsets, got {str(offsets)[:80]}")
    return dtype, shape, offsets


def check_tensor_pickle(path: str | os.PathLike) -> None:
    """Refuse, naming the file, a ``.bin`` / ``.pt`` that ``torch.load(weights_only=True)`` cannot open:
    it needs an object unpickled (code that could run) or is no tensor file. Opened memory-mapped on
    the ``meta`` device, so no tensor's bytes are read."""
    import pickle
    import zipfile

    import torch

    from mirage_gsd.io.checkpoints import refused_type

    path = Path(path)
    try:
        torch.load(path, map_location="meta", weights_only=True, mmap=zipfile.is_zipfile(path))
    except (pickle.UnpicklingError, RuntimeError, ValueError, EOFError, OSError) as err:
        needs = refused_type(err)
        reason = f"it needs unpickling of {needs}, which could run code" if needs else "it is not a tensor file"
        raise ValueError(f"{path}: refused: {reason}; only safetensors and weights-only tensors are read") from None
