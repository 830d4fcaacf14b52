"""Reading the checkpoints the commands are given without running a file's code:
:func:`read_checkpoint` (``weights_only`` unless trusted, a structure budget, one line for a
garbage file), the trust switch (``--trust-checkpoint`` / ``MIRAGE_TRUST_CHECKPOINT``), and
:func:`plain_values`, what the project writes into a checkpoint so ``weights_only`` reads it back."""

from __future__ import annotations

import os
import re
from pathlib import Path

from mirage_gsd.io.images import PathLike

#: top-level flag and environment variable that let :func:`read_checkpoint` unpickle anything
TRUST_FLAG = "--trust-checkpoint"
TRUST_ENV = "MIRAGE_TRUST_CHECKPOINT"


class UnsafeCheckpoint(ValueError):
    """A checkpoint that needs code run to open it (an unpickled class or function outside the
    allow-list); the message names the file, the refused type and the opt-in."""


#: the values of :data:`TRUST_ENV` read as yes and as no (any case); anything else is refused
TRUST_YES = ("1", "true", "yes", "on")
TRUST_NO = ("", "0", "false", "no", "off")


def trust_checkpoints() -> bool:
    """True when the user opted in (``python -m mirage_gsd --trust-checkpoint ...`` or
    ``MIRAGE_TRUST_CHECKPOINT=1``) to unpickle checkpoints they wrote themselves.

    ``1/true/yes/on`` mean yes, unset or ``0/false/no/off`` no; any other value is a ``ValueError``
    naming the variable: a misspelt "no" must not open a file with full unpickling."""
    value = os.environ.get(TRUST_ENV, "").strip().lower()
    if value in TRUST_YES:
        return True
    if value in TRUST_NO:
        return False
    raise ValueError(f"{TRUST_ENV}={os.environ[TRUST_ENV]!r}: not understood; use one of {'/'.join(TRUST_YES)} "
                     f"to trust checkpoints you wrote yourself, or {'/'.join(TRUST_NO[1:])} (or unset it) not to")


def refused_type(error: BaseException) -> str | None:
    """The class or function a ``weights_only`` load refused (``posix.system``), or None when the
    error is not such a refusal (a truncated file, a zip error, bytes that are no pickle)."""
    match = re.search(r"GLOBAL ([\w.]+)", str(error))
    return match.group(1) if match else None


def _load_failure(error: BaseException) -> str:
    """The line of a ``torch.load`` error that says what was wrong (torch's weights-only errors
    open with a paragraph of advice)."""
    text = str(error).strip()
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1].strip()
    return text.splitlines()[0] if text else type(error).__name__


def unsafe_checkpoint(where: str, error: BaseException) -> UnsafeCheckpoint:
    """The one-line refusal for ``where`` (a path, prefixed by its option) from a load's error."""
    return UnsafeCheckpoint(
        f"{where}: refused to open: it needs unpickling of {refused_type(error)}, which could run code "
        f"(checkpoints of this project hold tensors and plain values only); only for a file you wrote "
        f"yourself with an older mirage-gsd: python -m mirage_gsd {TRUST_FLAG} <command> ... "
        f"(or {TRUST_ENV}=1)"
    )


#: the most a checkpoint's values may hold, counted as a walk meets them (a value referenced twice
#: counts twice), and how deep they may nest: far above what a run writes (a full-encoder
#: finetune of DAv2-L with its optimizer state holds about 10,000), far below what a walk over
#: them (a copy, a comparison, a config merge) needs minutes or gigabytes for
CHECKPOINT_MAX_ELEMENTS = 1_000_000
CHECKPOINT_MAX_DEPTH = 32
_CONTAINERS = (dict, list, tuple, set, frozenset)
_END = object()


def _children(container):
    if isinstance(container, dict):
        for key, item in container.items():
            yield key
            yield item
    else:
        yield from container


def check_structure(value, where: str, max_elements: int = CHECKPOINT_MAX_ELEMENTS,
                    max_depth: int = CHECKPOINT_MAX_DEPTH) -> None:
    """Refuse, with a ``ValueError`` naming ``where``, nested containers that hold themselves (a
    cycle), nest deeper than ``max_depth`` or would take a walk over more than ``max_elements``
    elements.

    Each distinct container is visited once and its walked size remembered by identity, so a
    list of two references to one list of two references ... (2^40 elements in a few hundred
    bytes of pickle) costs as many steps as it has distinct containers and is refused as soon as
    the count passes the budget; the walk's own stack is at most ``max_depth`` deep.
    """
    if not isinstance(value, _CONTAINERS):
        return
    finished: dict[int, int] = {}  # id -> walked size of a container whose walk is complete
    on_path = {id(value)}
    frames = [[value, _children(value), 1]]  # container, its remaining children, walked size so far
    while frames:
        frame = frames[-1]
        child = next(frame[1], _END)
        if child is _END:
            frames.pop()
            on_path.discard(id(frame[0]))
            finished[id(frame[0])] = frame[2]
            if not frames:
                return
            frames[-1][2] += frame[2]
        elif not isinstance(child, _CONTAINERS):
            frame[2] += 1
        elif id(child) in finished:
            frame[2] += finished[id(child)]
        elif id(child) in on_path:
            raise ValueError(f"{where}: refused: a {type(child).__name__} in it contains itself (a cycle)")
        elif len(frames) >= max_depth:
            raise ValueError(f"{where}: refused: its values nest deeper than {max_depth} levels")
        else:
            on_path.add(id(child))
            frames.append([child, _children(child), 1])
            continue
        if frames[-1][2] > max_elements:
            raise ValueError(f"{where}: refused: walking its values would visit more than {max_elements:,} "
                             "elements (references to the same value count each time)")


def _check_state_dict(state_dict, where: str) -> None:
    """A Lightning ``state_dict``: names (str) to tensors, or a ``ValueError`` naming the first key that is not."""
    import torch

    if not isinstance(state_dict, dict):
        raise ValueError(f"{where}: its 'state_dict' is a {type(state_dict).__name__}, not a mapping of names to tensors")
    for key, tensor in state_dict.items():
        if not isinstance(key, str):
            raise ValueError(f"{where}: state_dict key {key!r} is not a name")
        if not isinstance(tensor, torch.Tensor):
            raise ValueError(f"{where}: state_dict[{key!r}] is a {type(tensor).__name__}, not a tensor")


def _load(path: Path, where: str, kind: str, trusted: bool):
    """``torch.load`` of ``path`` on the CPU (``weights_only`` unless ``trusted``), or one line naming
    ``where`` and why it is not a readable ``kind``."""
    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=not trusted)
    except Exception as error:  # noqa: BLE001 - any failure to unpickle means "not a checkpoint"
        if not trusted and refused_type(error) is not None:
            raise unsafe_checkpoint(where, error) from None
        raise ValueError(f"{where}: not a readable {kind} ({_load_failure(error)[:120]})") from None


def read_checkpoint(path: PathLike, option: str | None = None, trust: bool | None = None) -> dict:
    """A Lightning checkpoint as a dict (on the CPU), or a ``ValueError`` naming the file.

    Loaded with ``torch.load(weights_only=True)``: tensors, plain Python values and the classes a
    module registered with ``torch.serialization.add_safe_globals`` (the project's own, see
    :mod:`mirage_gsd.gsd.lora`), never an arbitrary object: a file that needs more raises
    :class:`UnsafeCheckpoint` and nothing in it runs. ``trust`` (default: :func:`trust_checkpoints`)
    lifts that for a file the user wrote themselves.

    A missing, truncated or foreign file fails inside ``torch.load`` with whatever the unpickler
    met first (``invalid load key``, ``invalid literal for int()``, a zip error); the message here
    says which file and that it is not a checkpoint. ``option`` (e.g. ``"ckpt_path"``) prefixes it.
    Then, before anything walks the values, :func:`check_structure` refuses cycles and values past
    :data:`CHECKPOINT_MAX_DEPTH` / :data:`CHECKPOINT_MAX_ELEMENTS`, and the ``state_dict`` must map
    names to tensors. What the values mean (hyper-parameters, tensor shapes) is checked by the
    GSD checkpoint format, :mod:`mirage_gsd.gsd.hparams`.
    """
    path = Path(path)
    where = f"{option}: {path}" if option else str(path)
    if not path.is_file():
        raise ValueError(f"{where}: no such checkpoint file")
    checkpoint = _load(path, where, "checkpoint", trust_checkpoints() if trust is None else trust)
    if not isinstance(checkpoint, dict) or "state_dict" not in checkpoint:
        raise ValueError(f"{where}: not a Lightning checkpoint (no 'state_dict')")
    check_structure(checkpoint, where)  # before anything walks it
    _check_state_dict(checkpoint["state_dict"], where)
    return checkpoint


def read_state_dict(path: PathLike, option: str | None = None) -> dict:
    """A bare ``state_dict`` file (names to tensors, no Lightning wrapper) as a dict on the CPU, read
    with ``weights_only`` always, its structure bounded as :func:`read_checkpoint`'s; a ``ValueError``
    naming the file otherwise. Lightning's fork and spawn launchers hand rank 0's weights back to the
    launching process in such a file."""
    path = Path(path)
    where = f"{option}: {path}" if option else str(path)
    if not path.is_file():
        raise ValueError(f"{where}: no such weights file")
    state_dict = _load(path, where, "weights file", trusted=False)
    check_structure(state_dict, where)
    _check_state_dict(state_dict, where)
    return state_dict


def plain_values(value):
    """``value`` as plain Python (dicts, lists, str, numbers, bool, None): dataclasses and
    namespaces (anything with ``as_dict``) become dicts, paths strings, tuples lists. What the
    project writes into a checkpoint goes through this, so ``weights_only`` reads it back."""
    import dataclasses

    if hasattr(value, "as_dict") and callable(value.as_dict):  # jsonargparse.Namespace
        return plain_values(value.as_dict())
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return plain_values(dataclasses.asdict(value))
    if isinstance(value, dict):
        return {key: plain_values(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain_values(item) for item in value]
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return value
