"""The frozen teacher's evaluation predictions, computed once per input.

Validation shows the teacher the same fixed instances at every round (and ``val_twins`` their twins),
so from the second round on its forward passes repeat work whose answer is known. :class:`TeacherMemo`
keeps each prediction under a digest of the exact input bytes (with shape, dtype and the autocast
state), so a hit returns what the teacher computed for that very tensor: the scores cannot change.
Training inputs are not memoized: flips, jitter and the batch order make them new at every step.

The key is exact and costs a host copy and a hash of each input: on a CPU that is small beside the
teacher's forward, on an accelerator it is about what a forward costs, so the default budget
(``None``) holds predictions for CPU inputs only; a number applies on every device.

It is only sound while the teacher cannot change, which :func:`teacher_is_constant` checks: a frozen
copy never does; a LoRA teacher (the student with its adapters off) does when the shared network
keeps running statistics that the student's training forward updates (batch norm).
"""

from __future__ import annotations

import hashlib

import torch
from torch import nn

CPU_BUDGET_MB = 1024.0


def teacher_is_constant(teacher: nn.Module, student: nn.Module) -> bool:
    """Whether the teacher's output for an input stays the same while the student trains."""
    if getattr(teacher, "frozen", None) is not None:
        return True
    return not any(isinstance(m, nn.modules.batchnorm._NormBase) and m.track_running_stats for m in student.modules())


def input_digest(images: torch.Tensor) -> tuple:
    """Key of an input: a digest of its bytes, its shape and dtype, and the autocast state it meets."""
    device = images.device.type
    autocast = torch.is_autocast_enabled(device) if device in ("cpu", "cuda") else False
    dtype = torch.get_autocast_dtype(device) if autocast else None
    data = images.detach().contiguous().cpu().reshape(-1).view(torch.uint8).numpy()
    return (hashlib.blake2b(data.data, digest_size=16).hexdigest(), tuple(images.shape), images.dtype, autocast, dtype)


class TeacherMemo:
    """Teacher predictions by input, held on the host up to ``budget_mb`` (0: never held; ``None``:
    :data:`CPU_BUDGET_MB` for CPU inputs, nothing for inputs on an accelerator).

    A prediction that would pass the budget is computed and returned but not kept; ``hits`` and
    ``misses`` count the calls.
    """

    def __init__(self, budget_mb: float | None = None) -> None:
        if budget_mb is not None and budget_mb < 0:
            raise ValueError(f"model.teacher_memo_mb must be >= 0 or null, got {budget_mb}")
        self.budget_mb = budget_mb
        self.held = 0
        self.hits = self.misses = 0
        self._store: dict[tuple, torch.Tensor] = {}

    def budget(self, device: torch.device) -> int:
        """Bytes that may be held for inputs on ``device``."""
        megabytes = self.budget_mb if self.budget_mb is not None else (CPU_BUDGET_MB if device.type == "cpu" else 0)
        return int(megabytes * 2**20)

    def __call__(self, teacher: nn.Module, images: torch.Tensor) -> torch.Tensor:
        budget = self.budget(images.device)
        if budget == 0:
            return teacher(images)
        key = input_digest(images)
        kept = self._store.get(key)
        if kept is not None:
            self.hits += 1
            return kept.to(images.device)
        self.misses += 1
        prediction = teacher(images)
        size = prediction.numel() * prediction.element_size()
        if self.held + size <= budget:
            self._store[key] = prediction.detach().to("cpu", copy=True)
            self.held += size
        return prediction

    def clear(self) -> None:
        self._store.clear()
        self.held = 0


class MemoizedNetwork(nn.Module):
    """``network`` called through ``memo`` (a :class:`TeacherMemo`): the same answers, each input
    computed once. Its parameters are the network's, so code that finds a model's device still does."""

    def __init__(self, network: nn.Module, memo: TeacherMemo) -> None:
        super().__init__()
        self.network, self.memo = network, memo

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.memo(self.network, images)
