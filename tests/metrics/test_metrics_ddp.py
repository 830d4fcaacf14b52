"""DCS/CCS and BG R^2 synced over 2 CPU processes (gloo) equal the single-process values."""

import os
import time

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from mirage_gsd.metrics.mirage import DCSCCS, BackgroundPreservation

N, H, W = 6, 40, 52


def make_instances(seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    full = torch.randn(N, 1, H, W, generator=generator).cumsum(-1)
    crop = torch.randn(N, 1, H, W, generator=generator).cumsum(-2)
    roi = torch.zeros(N, 1, H, W, dtype=torch.bool)
    for i in range(N):
        roi[i, :, 5 + i : 25 + i, 8 : 30 + 2 * i] = True
    roi[-1] = False  # one empty ROI: skipped on every rank's count
    return full, crop, roi


def _worker(rank: int, world: int, init_file: str, out_file: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    full, crop, roi = make_instances()
    # uneven shards: rank 0 gets 4 instances, rank 1 gets 2
    part = slice(0, 4) if rank == 0 else slice(4, N)
    scores, background = DCSCCS(), BackgroundPreservation()
    scores.update(full[part], crop[part], roi[part])
    background.update(crop[part], full[part], roi[part])
    result = {**scores.compute(), **background.compute()}
    if rank == 0:
        torch.save({k: v.detach().cpu() for k, v in result.items()}, out_file)
    dist.barrier()
    dist.destroy_process_group()


@pytest.mark.slow
def test_metrics_synced_over_two_gloo_ranks_equal_one_process(tmp_path):
    full, crop, roi = make_instances()
    scores, background = DCSCCS(), BackgroundPreservation()
    scores.update(full, crop, roi)
    background.update(crop, full, roi)
    expected = {**scores.compute(), **background.compute()}

    out_file = tmp_path / "synced.pt"
    os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")
    # forked ranks (as tests/_costs.py forks its measured calls): spawned ones would each import torch
    # again, ~7 s of CPU; a rank that hangs fails the test instead of the suite
    ranks = mp.start_processes(_worker, args=(2, str(tmp_path / "init"), str(out_file)), nprocs=2, join=False,
                               start_method="fork")
    deadline = time.monotonic() + 120
    try:
        while not ranks.join(timeout=1):
            assert time.monotonic() < deadline, "the two ranks did not finish in 120 s"
    finally:
        for rank in ranks.processes:
            rank.kill()
    synced = torch.load(out_file)
    assert int(synced["n"]) == N - 1
    assert int(synced["skipped"]) == 1
    for key, value in expected.items():
        torch.testing.assert_close(synced[key].to(value.dtype), value, rtol=1e-6, atol=1e-8, msg=key)
