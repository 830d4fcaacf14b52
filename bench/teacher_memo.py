"""Validation rounds inside a fit with the teacher's evaluation memo on and off (model.teacher_memo_mb).

The quickstart's model and data on the rendered Mirage World (``data/world``, ``make demo`` renders
it; ``--world`` for another), validation twins on as in the selective study, a fit of ``--steps``
training steps validating every ``--every`` steps (plus Lightning's 2-batch sanity pass), once with
the memo and once without. Prints the wall time of each validation pass and whether the two fits'
validation scores are identical (they must be: a memo hit returns the teacher's own answer).
Run: .venv/bin/python bench/teacher_memo.py [--steps 4 --every 2] [--val-batches N] [--threads 1]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import warnings
from pathlib import Path

from mirage_gsd.threads import add_threads_argument, set_threads

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", type=Path, default=REPO / "data" / "world", help="a rendered Mirage World")
    parser.add_argument("--steps", type=int, default=4, help="training steps of each fit")
    parser.add_argument("--every", type=int, default=2, help="validate every N steps")
    parser.add_argument("--val-batches", type=int, default=None, help="validation batches a pass (default: all 15 with twins)")
    add_threads_argument(parser)
    args = parser.parse_args()
    threads = set_threads(args.threads)
    if not (args.world / "instances.jsonl").is_file():
        print(f"{args.world}: no rendered world (instances.jsonl); run `make demo` or "
              f"`python -m mirage_gsd world --out {args.world}` first", file=sys.stderr)
        return 2

    import torch
    import yaml
    from lightning.pytorch import Trainer, seed_everything
    from lightning.pytorch.callbacks import Callback

    from mirage_gsd.console import install_noise_filters
    from mirage_gsd.gsd.data.datamodule import MirageDataModule
    from mirage_gsd.gsd.module import GSDModule

    class PassTimer(Callback):
        def __init__(self):
            self.wall: list[float] = []
            self.scores: list[dict] = []

        def on_validation_start(self, trainer, pl_module) -> None:
            self._start = time.perf_counter()

        def on_validation_end(self, trainer, pl_module) -> None:
            self.wall.append(time.perf_counter() - self._start)
            self.scores.append({k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")})

    install_noise_filters()
    warnings.filterwarnings("ignore")
    config = yaml.safe_load((REPO / "configs" / "quickstart.yaml").read_text())
    model_args = {k: v for k, v in config["model"].items() if k != "optimizer"}
    model_args["backbone_args"] = {**model_args["backbone_args"], "pretrained": str(REPO / "mirage_gsd/assets/world_teacher")}
    data_args = {**config["data"], "root": str(args.world / "scenes"), "manifest": str(args.world / "instances.jsonl"),
                 "negatives": [str(args.world / "negatives"), str(args.world / "train_twins")], "paired_twins": True, "val_twins": True, "num_workers": 0}
    timers, memo = {}, {}
    for name, budget in (("memo on", 1024.0), ("memo off", 0.0)):
        seed_everything(1337, verbose=False)
        model = GSDModule(**model_args, teacher_memo_mb=budget)
        timers[name] = PassTimer()
        with tempfile.TemporaryDirectory() as folder:
            trainer = Trainer(accelerator="cpu", max_steps=args.steps, val_check_interval=args.every,
                              check_val_every_n_epoch=None, limit_val_batches=args.val_batches, logger=False, enable_checkpointing=False,
                              enable_progress_bar=False, enable_model_summary=False, default_root_dir=folder,
                              callbacks=[timers[name]])
            trainer.fit(model, MirageDataModule(**data_args))
        memo[name] = (model._teacher_memo.hits, model._teacher_memo.misses)
    print(f"torch threads: {threads} ({torch.get_num_threads()} intra-op); world {args.world}; "
          f"{args.steps} steps, validation every {args.every} (pass 0: Lightning's sanity check)")
    for name, timer in timers.items():
        passes = ", ".join(f"{t:.1f}" for t in timer.wall)
        hits, misses = memo[name]
        print(f"  {name:8s} validation passes (s): {passes}   teacher memo: {hits} hits, {misses} misses")
    same = timers["memo on"].scores == timers["memo off"].scores
    print(f"  validation scores identical: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
