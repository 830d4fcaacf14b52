"""What the validation pictures cost: a validation pass with and without :class:`ValidationImages`.

On the tests' tiny run (tests/_tiny_runs.py: the shared fixture's scenes, a random 0.16M-parameter
dpt_dinov2 with LoRA, 42x56 views or ``--size H W``, 3 validation instances in batches of 2) one Trainer validates
with the callback off (``count=0``) and one with it on (``--count``, default 4: every validation
instance is drawn, the worst case), alternating, ``--repeats`` times after one warm-up each. A
pass is ``on_validation_start`` to ``on_validation_end``; the callback draws and writes on its own
thread after that, so that is timed apart (the run waits for it at teardown). Prints, as medians:
- wall time of a pass without and with pictures, and their ratio;
- CPU time of the loop's thread in a pass without and with;
- the cost itself, timed directly (a difference of two passes is as noisy as the cost on a shared
  machine): CPU time inside the callback's hooks on the loop thread and on its drawing/writing
  thread, as shares of a pass without pictures;
- torch.get_num_threads().
The drawing reuses the predictions the validation step made: what it adds grows with the number
and size of the pictures, not with the model or the validation set.
Run: .venv/bin/python bench/val_images.py [--repeats 15] [--count 4] [--size 96 128] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests")]  # the checkout's package and the tests' tiny run

# before torch: set_threads fixes the thread count
from mirage_gsd.threads import add_threads_argument, set_threads


def _timing_callbacks(counts: dict[str, int]) -> tuple[dict, dict]:
    """A pass timer and a timed picture callback drawing ``counts[name]`` instances, for each name
    (imported here, as in :func:`main`, once the thread count is set)."""
    from lightning.pytorch.callbacks import Callback

    from mirage_gsd.callbacks import val_images

    class PassTimer(Callback):
        """Wall and loop-thread CPU seconds of each validation pass."""

        def __init__(self):
            self.wall: list[float] = []
            self.cpu: list[float] = []

        def on_validation_start(self, trainer, pl_module) -> None:
            self._wall, self._cpu = time.perf_counter(), time.thread_time()

        def on_validation_end(self, trainer, pl_module) -> None:
            self.wall.append(time.perf_counter() - self._wall)
            self.cpu.append(time.thread_time() - self._cpu)

    class TimedImages(val_images.ValidationImages):
        """The callback with the loop-thread CPU time of its hooks added up, a pass an entry."""

        def __init__(self, count: int):
            super().__init__(count=count)
            self.cpu: list[float] = []

        def on_validation_epoch_start(self, trainer, pl_module) -> None:
            self.cpu.append(0.0)
            self._timed(super().on_validation_epoch_start, trainer, pl_module)

        def on_validation_batch_end(self, *hook_args, **hook_kwargs) -> None:
            self._timed(super().on_validation_batch_end, *hook_args, **hook_kwargs)

        def on_validation_epoch_end(self, trainer, pl_module) -> None:
            self._timed(super().on_validation_epoch_end, trainer, pl_module)

        def _timed(self, hook, *hook_args, **hook_kwargs) -> None:
            start = time.thread_time()
            hook(*hook_args, **hook_kwargs)
            self.cpu[-1] += time.thread_time() - start

    return {name: PassTimer() for name in counts}, {name: TimedImages(count) for name, count in counts.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--count", type=int, default=4, help="instances drawn when the callback is on")
    parser.add_argument("--size", type=int, nargs=2, default=None, metavar=("H", "W"),
                        help="view size (default: the tiny run's 42x56)")
    add_threads_argument(parser)
    args = parser.parse_args()
    set_threads(args.threads)

    import torch
    import yaml
    from lightning.pytorch import Trainer, seed_everything

    from mirage_gsd.callbacks import val_images
    from mirage_gsd.console import install_noise_filters
    from mirage_gsd.gsd.data.datamodule import MirageDataModule
    from mirage_gsd.gsd.module import GSDModule

    from _tiny_runs import make_run_folder

    publish_cpu: list[float] = []
    publish = val_images._publish

    def timed_publish(*publish_args) -> None:  # runs on the callback's thread: its own CPU clock
        start = time.thread_time()
        publish(*publish_args)
        publish_cpu.append(time.thread_time() - start)

    val_images._publish = timed_publish
    install_noise_filters()
    warnings.filterwarnings("ignore")
    with tempfile.TemporaryDirectory() as folder:
        views = {"full_size": args.size, "crop_size": args.size} if args.size else {}
        config = yaml.safe_load(make_run_folder(Path(folder), **views).read_text())
        seed_everything(config["seed_everything"], verbose=False)
        model = GSDModule(**config["model"])
        datamodule = MirageDataModule(**config["data"])
        timers, images = _timing_callbacks({"off": 0, "on": args.count})
        trainers = {
            name: Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
                          enable_model_summary=False, default_root_dir=str(Path(folder) / name),
                          callbacks=[images[name], timers[name]])
            for name in ("off", "on")
        }
        for _ in range(args.repeats + 1):  # alternating, so a load change on the machine hits both alike
            for trainer in trainers.values():
                trainer.validate(model, datamodule, verbose=False)
        pictures = len(list((Path(folder) / "on").rglob("*.png")))
        instances = len(datamodule.val_dataset)

    def median(values: list[float]) -> float:
        return statistics.median(values[1:])  # the first pass warms up

    size = config["data"]["crop_size"]
    print(f"tiny run: {instances} validation instances at {size[0]}x{size[1]}, batches of {config['data']['batch_size']}; "
          f"{pictures} pictures a pass (count {args.count}); torch.get_num_threads() = {torch.get_num_threads()}; "
          f"medians of {args.repeats} passes")
    off, on = median(timers["off"].wall), median(timers["on"].wall)
    print(f"wall, validation pass:     without pictures {off * 1e3:7.1f} ms, with {on * 1e3:7.1f} ms, ratio {on / off:.3f}")
    off, on, writer = median(timers["off"].cpu), median(timers["on"].cpu), median(publish_cpu)
    hooks = median(images["on"].cpu)
    print(f"CPU, loop thread per pass: without pictures {off * 1e3:7.1f} ms, with {on * 1e3:7.1f} ms "
          f"(difference {100 * (on - off) / off:+.1f}%: noise of the same order on a shared machine)")
    print(f"CPU of the pictures per pass: callback hooks on the loop thread {hooks * 1e3:.1f} ms, "
          f"drawing + PNG writing on its thread {writer * 1e3:.1f} ms")
    print(f"cost of the pictures: loop thread {100 * hooks / off:.1f}% of a pass, "
          f"with its own thread {100 * (hooks + writer) / off:.1f}%")

if __name__ == "__main__":
    main()
