"""What the validation pictures cost: a validation pass with and without :class:`ValidationImages`.

On the tests' tiny run (tests/_tiny_runs.py: the shared fixture's scenes, a random 0.16M-parameter
dpt_dinov2 with LoRA, 42x56 views, 3 validation instances in batches of 2) one Trainer validates
with the callback off (``count=0``) and one with it on (``--count``, default 4: every validation
instance is drawn, the worst case), alternating, ``--repeats`` times after one warm-up each. A
pass is ``on_validation_start`` to ``on_validation_end``; the callback's PNG writing runs on its own
thread after that, so it is timed apart (and the run waits for it at teardown). Prints, as medians:
- wall time of a pass without and with pictures, and their ratio;
- CPU time of the loop's thread in a pass without and with, the writer thread's CPU time, and
  (with - without + writer) / without: what the pictures cost in all, which other processes on a
  shared machine disturb far less than wall time;
- torch.get_num_threads().
The drawing reuses the predictions the validation step made: what it adds grows with the number
and size of the pictures, not with the model or the validation set.
Run: .venv/bin/python bench/val_images.py [--repeats 15] [--count 4] [--threads 1]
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--count", type=int, default=4, help="instances drawn when the callback is on")
    add_threads_argument(parser)
    args = parser.parse_args()
    set_threads(args.threads)

    import torch
    import yaml
    from _tiny_runs import make_run_folder
    from lightning.pytorch import Trainer, seed_everything
    from lightning.pytorch.callbacks import Callback

    from mirage_gsd import val_images
    from mirage_gsd.console import install_noise_filters
    from mirage_gsd.data.datamodule import MirageDataModule
    from mirage_gsd.module import GSDModule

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

    writer_cpu: list[float] = []
    write = val_images._write

    def timed_write(*write_args) -> None:  # runs on the callback's writer thread: its own CPU clock
        start = time.thread_time()
        write(*write_args)
        writer_cpu.append(time.thread_time() - start)

    val_images._write = timed_write
    install_noise_filters()
    warnings.filterwarnings("ignore")
    with tempfile.TemporaryDirectory() as folder:
        config = yaml.safe_load(make_run_folder(Path(folder)).read_text())
        seed_everything(config["seed_everything"], verbose=False)
        model = GSDModule(**config["model"])
        datamodule = MirageDataModule(**config["data"])
        timers = {"off": PassTimer(), "on": PassTimer()}
        trainers = {
            name: Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
                          enable_model_summary=False, default_root_dir=str(Path(folder) / name),
                          callbacks=[val_images.ValidationImages(count=args.count if name == "on" else 0), timers[name]])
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
    off, on, writer = median(timers["off"].cpu), median(timers["on"].cpu), median(writer_cpu)
    print(f"CPU, loop thread per pass: without pictures {off * 1e3:7.1f} ms, with {on * 1e3:7.1f} ms; "
          f"PNG writer thread {writer * 1e3:.1f} ms")
    print(f"cost of the pictures: (with - without + writer) / without = {100 * (on - off + writer) / off:.1f}% "
          f"(loop thread alone: {100 * (on - off) / off:+.1f}%)")


if __name__ == "__main__":
    main()
