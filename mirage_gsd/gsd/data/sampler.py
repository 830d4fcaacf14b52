"""Rank-aware batch sampler interleaving illusion and negative batches ``ratio``:1 (docs/design.md, "A training run, batch by batch").

Index space (what the train dataset concatenates): illusion items ``[0, n_illusion)`` then
negatives ``[n_illusion, n_illusion + n_negative)``. Every batch is homogeneous, so a loss can
branch per batch: ``ratio`` illusion batches, one negative batch, repeated. Illusions define the
epoch; negatives cycle (reshuffled on every pass) as often as the pattern needs them.

Under DDP each rank takes a disjoint strided shard of the shuffled illusion indices and of the
negative indices (the permutation is seeded by ``(seed, epoch)``, identical on every rank), pads
its illusion shard with its own items up to the common length, and therefore yields the same
number of batches with the same illusion/negative pattern as every other rank: collectives line up.

A mid-epoch checkpoint resumes where it stopped: :class:`ResumableLoader` gives Lightning the
sampler's epoch and the number of batches already trained, and the resumed iterator skips them
(the order is a function of (seed, epoch), so skipping reproduces the rest of the epoch exactly).

Validation and test use :class:`ShardSampler`: every instance on exactly one rank, no padding, so
a score synced across ranks counts each instance once.

Lightning: pass it as ``DataLoader(batch_sampler=...)`` and build the Trainer with
``use_distributed_sampler=False``, or Lightning tries to re-instantiate it around a
``DistributedSampler`` (it shards itself). Lightning calls ``set_epoch`` only on
``dataloader.sampler`` and ``dataloader.batch_sampler.sampler``, so :attr:`sampler` is the sampler
itself and ``set_epoch`` arrives here at every epoch start (it also reaches ``on_set_epoch``).
"""

from __future__ import annotations

import math
import multiprocessing as mp
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Sampler

from mirage_gsd.scenes.protocol import DEFAULT_SEED


def _replicas_and_rank(num_replicas: int | None, rank: int | None) -> tuple[int, int]:
    distributed = dist.is_available() and dist.is_initialized()
    if num_replicas is None:
        num_replicas = dist.get_world_size() if distributed else 1
    if rank is None:
        rank = dist.get_rank() if distributed else 0
    if num_replicas < 1:
        raise ValueError(f"num_replicas must be >= 1, got {num_replicas}")
    if not 0 <= rank < num_replicas:
        raise ValueError(f"rank must lie in [0, {num_replicas}), got {rank}")
    return num_replicas, rank


class InterleavedBatchSampler(Sampler[list[int]]):
    """Yields homogeneous index batches: ``ratio`` illusion batches, then one negative batch.

    ``drop_last`` drops the incomplete last illusion batch (and, as ``DistributedSampler`` does,
    the illusion tail that does not split evenly across ranks); negative batches are always full.
    ``on_set_epoch(epoch)`` is called by :meth:`set_epoch` (the datamodule points it at the train
    dataset so fresh crops follow the epoch).
    """

    def __init__(
        self,
        n_illusion: int,
        n_negative: int,
        batch_size: int,
        ratio: int = 4,
        shuffle: bool = True,
        seed: int = DEFAULT_SEED,
        drop_last: bool = False,
        num_replicas: int | None = None,
        rank: int | None = None,
        on_set_epoch: Callable[[int], None] | None = None,
    ):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if ratio < 1:
            raise ValueError(f"ratio (illusion batches per negative batch) must be >= 1, got {ratio}")
        if n_illusion < 0 or n_negative < 0:
            raise ValueError(f"item counts must be >= 0, got n_illusion={n_illusion}, n_negative={n_negative}")
        self.num_replicas, self.rank = _replicas_and_rank(num_replicas, rank)
        if n_illusion < self.num_replicas:
            raise ValueError(f"{n_illusion} illusion item(s) cannot be shared by {self.num_replicas} ranks")
        self.n_illusion, self.n_negative = n_illusion, n_negative
        self.batch_size, self.ratio = batch_size, ratio
        self.shuffle, self.seed, self.drop_last = shuffle, seed, drop_last
        self.on_set_epoch = on_set_epoch
        self.epoch = 0
        self._resume: tuple[int, int] | None = None  # (epoch, batches to skip) from a checkpoint

    @property
    def sampler(self) -> InterleavedBatchSampler:
        """Where Lightning looks for ``set_epoch`` on a batch sampler; this one is its own index source."""
        return self

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        if self._resume is not None and self._resume[0] != self.epoch:
            self._resume = None  # the resumed epoch is over
        if self.on_set_epoch is not None:
            self.on_set_epoch(self.epoch)

    def resume(self, epoch: int, position: int) -> None:
        """Start ``epoch``'s iteration after its first ``position`` batches (a mid-epoch checkpoint)."""
        self._resume = (int(epoch), int(position))

    # ----------------------------------------------------------------------------------- counts

    @property
    def illusions_per_rank(self) -> int:
        if self.drop_last:
            return self.n_illusion // self.num_replicas
        return math.ceil(self.n_illusion / self.num_replicas)

    @property
    def illusion_batches(self) -> int:
        per_rank = self.illusions_per_rank
        return per_rank // self.batch_size if self.drop_last else math.ceil(per_rank / self.batch_size)

    @property
    def negative_batches(self) -> int:
        return self.illusion_batches // self.ratio if self.n_negative else 0

    def __len__(self) -> int:
        return self.illusion_batches + self.negative_batches

    # ----------------------------------------------------------------------------------- order

    def _order(self, n: int, stream: int, rounds: int = 0) -> np.ndarray:
        """Permutation of ``range(n)`` shared by all ranks: seeded by (seed, epoch, stream, round)."""
        if not self.shuffle:
            return np.arange(n)
        return np.random.default_rng([self.seed, self.epoch, stream, rounds]).permutation(n)

    def _illusion_shard(self) -> np.ndarray:
        order = self._order(self.n_illusion, stream=0)
        if self.drop_last:
            order = order[: self.illusions_per_rank * self.num_replicas]
        shard = order[self.rank :: self.num_replicas]
        # pad with this rank's own items so shards stay disjoint as sets yet equally long
        return np.resize(shard, self.illusions_per_rank)

    def _negative_stream(self, count: int) -> np.ndarray:
        """``count`` negative indices for this rank: its shard, reshuffled on every pass."""
        if count == 0:
            return np.zeros(0, dtype=np.int64)
        order = self._order(self.n_negative, stream=1)
        # the partition is fixed for the epoch (shards stay disjoint); fewer negatives than ranks: all share
        shard = order[self.rank :: self.num_replicas] if self.n_negative >= self.num_replicas else order
        passes = [shard]
        while len(passes) * len(shard) < count:
            passes.append(shard[self._order(len(shard), stream=2, rounds=len(passes))])
        return np.concatenate(passes)[:count] + self.n_illusion

    def _batches(self) -> Iterator[list[int]]:
        illusions = self._illusion_shard()
        negatives = self._negative_stream(self.negative_batches * self.batch_size)
        for index in range(self.illusion_batches):
            yield illusions[index * self.batch_size : (index + 1) * self.batch_size].tolist()
            if (index + 1) % self.ratio == 0 and (index + 1) // self.ratio <= self.negative_batches:
                k = (index + 1) // self.ratio - 1
                yield negatives[k * self.batch_size : (k + 1) * self.batch_size].tolist()

    def __iter__(self) -> Iterator[list[int]]:
        skip = self._resume[1] if self._resume is not None and self._resume[0] == self.epoch else 0
        for position, batch in enumerate(self._batches()):
            if position >= skip:
                yield batch


class ShardSampler(Sampler[int]):
    """Indices ``rank, rank + num_replicas, ...`` of ``range(length)``: each item on exactly one
    rank, in order, never padded (``DistributedSampler`` repeats items to even out the ranks,
    which a metric synced across ranks would count twice). Ranks may differ by one item."""

    def __init__(self, length: int, num_replicas: int | None = None, rank: int | None = None):
        self.length = int(length)
        self.num_replicas, self.rank = _replicas_and_rank(num_replicas, rank)

    def __iter__(self) -> Iterator[int]:
        return iter(range(self.rank, self.length, self.num_replicas))

    def __len__(self) -> int:
        return len(range(self.rank, self.length, self.num_replicas))


class ResumableLoader(DataLoader):
    """A ``DataLoader`` over an :class:`InterleavedBatchSampler` that Lightning can resume mid-epoch.

    Lightning saves ``state_dict()`` in the checkpoint's fit loop and hands it back through
    ``load_state_dict`` before it creates the resumed iterator. ``position`` says how many of the
    epoch's batches are trained (the datamodule reads it from the trainer's progress counters:
    with worker prefetching, the sampler itself has always handed out more).
    """

    def __init__(self, *args: Any, position: Callable[[], int], **kwargs: Any):
        super().__init__(*args, **kwargs)
        self._position = position

    def state_dict(self) -> dict:
        return {"epoch": self.batch_sampler.epoch, "position": int(self._position())}

    def load_state_dict(self, state: dict) -> None:
        self.batch_sampler.resume(state["epoch"], state["position"])


class SharedEpoch:
    """An epoch number DataLoader workers read from shared memory (forked, spawned or persistent).

    A dataset copied into a worker keeps this tensor's shared storage, so ``set`` in the main
    process (from the sampler's ``set_epoch``, before the epoch's iterator is created) is seen
    by every worker without recreating it.
    """

    def __init__(self, epoch: int = 0):
        self._value = torch.full((), int(epoch), dtype=torch.int64).share_memory_()

    def set(self, epoch: int) -> None:
        self._value.fill_(int(epoch))

    def get(self) -> int:
        return int(self._value)


# what a worker unpickles (datasets, collate and start functions), with torch, cv2 and numpy below
# them: imported once by the fork server, then inherited by every worker it forks
WORKER_PRELOAD = ("mirage_gsd.gsd.data.datasets", "mirage_gsd.gsd.data.paired", "mirage_gsd.gsd.data.photos")


def worker_options(num_workers: int, preload: Sequence[str] = ()) -> dict:
    """DataLoader worker settings. Workers start from a fork server, not a fork of this process:
    a fork taken after OpenCV's or OpenMP's thread pools ran can deadlock in the worker (seen in
    the test suite); the fork server has no threads of its own. The server imports
    :data:`WORKER_PRELOAD` and ``preload`` (the modules of what a caller's loaders hand over) when
    it starts, at the first loader with workers: a worker start is then a fork, not seconds of
    imports, and evaluation workers restart at every validation.

    The worker start function lives here, beside the datasets' shared epoch, and not with the
    DataModule: a worker imports the module of everything it is handed, and the DataModule's
    imports Lightning (seconds of CPU per worker start on a small machine, for nothing a worker runs).
    """
    if num_workers <= 0:
        return {"num_workers": 0}
    context = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    if context == "forkserver":  # a server already running keeps what it loaded
        mp.get_context(context).set_forkserver_preload(["__main__", *WORKER_PRELOAD, *preload])
    return {"num_workers": num_workers, "worker_init_fn": _init_worker, "multiprocessing_context": context}


def _init_worker(worker_id: int) -> None:
    import cv2

    # torch already limits each worker to one thread; OpenCV would otherwise take every core per worker
    cv2.setNumThreads(1)
