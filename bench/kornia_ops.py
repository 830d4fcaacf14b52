"""Where kornia costs more than the project's own tensor ops: second differences and dilations.

Prints, on a batch of 8 maps at 518x686, the best-of-N time of ``geometry.second_differences``
(shifted slices) against ``kornia.filters.filter2d`` with the same [1, -2, 1] kernels and
replicate border, in float32 and float64, and of ``geometry.binary_dilate`` (doubling-window OR)
against a 15x15 max-pool and ``kornia.morphology.dilation``, with their ratios and the largest
difference of the results (the protocol needs them equal); then ``geometry.grey_dilate`` (the mirage
mask's gate: a sparse grey map, 16 maps at 96x128, a 31x31 square, one map at a time as the gate's
region-relative margin does) against kornia's dilation with a zero border.
Run: .venv/bin/python bench/kornia_ops.py [--repeats 5]  (one thread: OMP_NUM_THREADS=1)
"""

from __future__ import annotations

import argparse
import time

import kornia
import torch
import torch.nn.functional as F

from mirage_gsd import geometry as G
from mirage_gsd.threads import add_threads_argument, set_threads

SHAPE = (8, 1, 518, 686)
DILATION = 15
GATE_DILATION = 31


def best_of(function, repeats: int) -> float:
    function()  # warm-up
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    add_threads_argument(parser)
    args = parser.parse_args()
    print(f"threads: {set_threads(args.threads)}")
    along_x = torch.tensor([[[0.0, 0.0, 0.0], [1.0, -2.0, 1.0], [0.0, 0.0, 0.0]]])
    along_y = along_x.transpose(1, 2).contiguous()
    for dtype in (torch.float32, torch.float64):
        x = torch.rand(*SHAPE, generator=torch.Generator().manual_seed(0), dtype=dtype)

        def with_kornia(x=x, dtype=dtype):  # bound now: best_of calls it within this iteration
            return (kornia.filters.filter2d(x, along_x.to(dtype), border_type="replicate"),
                    kornia.filters.filter2d(x, along_y.to(dtype), border_type="replicate"))

        difference = max(float((a - b).abs().max())
                         for a, b in zip(G.second_differences(x), with_kornia(), strict=True))
        ours, theirs = best_of(lambda x=x: G.second_differences(x), args.repeats), best_of(with_kornia, args.repeats)
        print(f"second differences {str(dtype)[6:]}: slices {ours * 1e3:.1f} ms, kornia filter2d {theirs * 1e3:.1f} ms "
              f"({theirs / ours:.1f}x), max |difference| {difference:.1e}")
    mask = torch.rand(*SHAPE, generator=torch.Generator().manual_seed(1)) > 0.7
    as_float = mask.float()
    ours = best_of(lambda: G.binary_dilate(mask, DILATION), args.repeats)
    pooled = best_of(lambda: F.max_pool2d(as_float, DILATION, 1, DILATION // 2), max(1, args.repeats // 2))
    kernel = torch.ones(DILATION, DILATION)
    start = time.perf_counter()
    dilated = kornia.morphology.dilation(as_float, kernel)
    with_kornia = time.perf_counter() - start
    same = bool(torch.equal(dilated > 0.5, G.binary_dilate(mask, DILATION)))
    print(f"dilation {DILATION}x{DILATION}: doubling OR {ours * 1e3:.1f} ms, max-pool {pooled:.2f} s "
          f"({pooled / ours:.0f}x), kornia.morphology.dilation {with_kornia:.2f} s ({with_kornia / ours:.0f}x); equal: {same}")
    grey = torch.rand(16, 1, 96, 128, generator=torch.Generator().manual_seed(2))
    grey = torch.where(grey > 0.7, grey, torch.zeros_like(grey))
    square = torch.ones(GATE_DILATION, GATE_DILATION)

    def kornia_grey():
        return [kornia.morphology.dilation(g[None], square, border_type="constant", border_value=0.0) for g in grey]

    ours = best_of(lambda: [G.grey_dilate(g[None], GATE_DILATION) for g in grey], args.repeats)
    theirs = best_of(kornia_grey, max(1, args.repeats // 2))
    same = all(torch.equal(a, G.grey_dilate(g[None], GATE_DILATION)) for a, g in zip(kornia_grey(), grey, strict=True))
    print(f"grey dilation {GATE_DILATION}x{GATE_DILATION}, 16 maps of 96x128 one at a time: running max "
          f"{ours * 1e3:.1f} ms, kornia {theirs * 1e3:.0f} ms ({theirs / ours:.0f}x); equal: {same}")


if __name__ == "__main__":
    main()
