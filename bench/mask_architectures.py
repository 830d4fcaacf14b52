"""The mirage mask's architecture: the shipped U-Net on RGB against a head on the frozen teacher's features.

A gated student runs its teacher (the same weights, LoRA off) on every image anyway, so a mask read
off the teacher's own features would cost a head rather than a network. This bench trains such heads
with the U-Net's recipe and scores them the U-Net's way, so the two can be compared:

- data, seed, batches, steps, optimizer and trainer settings: ``configs/mask_world.yaml`` (its
  ``data:`` section with the world's paths given explicitly, ``seed_everything``, the AdamW of
  ``model.optimizer``, 6 epochs with validation every 2), training through :class:`MaskModule`'s own
  step (``balanced_bce`` on the full and the crop view in turn);
- the features: the world teacher (``mirage_gsd/assets/world_teacher``, loaded through the backbone
  registry, eval mode, no grad) and its :meth:`probe_features` map (the fused neck's features at the
  depth head's first convolution) captured by a :class:`FeatureTap`; a trainable head on it, its
  logits upsampled bilinearly to the U-Net's 96x128: ``1x1`` (one convolution) or ``3x3`` (3x3 conv,
  GroupNorm, SiLU, 1x1 conv);
- the gate: :meth:`MaskModule.choose_gate` on the validation scenes at each validation, the
  :class:`MaskQuality` figures (the same groups) on validation and test at the chosen threshold;
- cost: training wall and CPU time (``resource.getrusage``), and ms per 96x128 image at inference for
  the U-Net, the head with the teacher forward it needs, and the head alone given the features.

The U-Net row is ``docs/world_study/mask.md``'s w16 measurement (the same recipe through ``fit``);
its inference time is measured here beside the heads (random weights: the cost does not depend on them).
The heads are a measurement, not an option of the mask task, gated inference or export.
Run: .venv/bin/python bench/mask_architectures.py --world data/world [--heads 1x1 3x3] [--lr LR] [--steps N] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mirage_gsd.threads import add_threads_argument, set_threads

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "mask_world.yaml"
TEACHER = "mirage_gsd/assets/world_teacher"
TEACHER_INPUT_SIZE = 196  # the world teacher's processing size (configs/quickstart.yaml)
HEADS = ("1x1", "3x3")
HIDDEN = 32  # the 3x3 head's channels

# docs/world_study/mask.md, w16 (what configs/mask_world.yaml ships): 462 steps, 6 epochs, one thread of the
# shared 2-core machine; the gate re-chosen on validation with the shipped grid
UNET_W16 = {
    "validation": {"iou": 0.510, "recall": 0.627, "precision": 0.731, "twin_mean": 0.358, "twin_share": 0.375,
                   "flat_mean": 0.089, "flat_share": 0.013, "negative_mean": 0.152, "negative_share": 0.065},
    "test": {"iou": 0.529, "recall": 0.656, "precision": 0.732, "twin_mean": 0.371, "twin_share": 0.391,
             "flat_mean": 0.082, "flat_share": 0.005, "negative_mean": 0.189, "negative_share": 0.103},
    "parameters": 93_473, "train_min": 29.1,
}


def build_head_network(teacher, head: str, input_size: tuple[int, int] = (96, 128)):
    """A :class:`TeacherFeatureMask` on ``teacher`` (a backbone adapter; frozen here) with a ``head`` head."""
    import torch
    from torch import nn

    from mirage_gsd.gsd.mask.network import GateSettings, MaskUNet
    from mirage_gsd.gsd.selective import FeatureTap

    class TeacherFeatureMask(nn.Module):
        """Mask logits from the frozen teacher's probe features: images (B, 3, H, W) in [0, 1] -> (B, 1, h, w)
        at ``input_size``. It answers :class:`MaskUNet`'s calls (``probability``, ``gate``, ``set_gate``,
        ``input_size``), so :class:`MaskModule` trains, gates and scores it unchanged."""

        # the U-Net's own definitions: the probability, the gate map and the gate buffer's reading and writing
        probability, gate_map, gate, set_gate = (MaskUNet.probability, MaskUNet.gate_map, MaskUNet.gate,
                                                 MaskUNet.set_gate)

        def __init__(self):
            super().__init__()
            self.input_size = tuple(int(v) for v in input_size)
            self.teacher = teacher.eval()
            for parameter in self.teacher.parameters():
                parameter.requires_grad_(False)
            features, channels = teacher.probe_features()
            self._tap = FeatureTap(features)
            if head == "1x1":
                self.head = nn.Conv2d(channels, 1, 1)
            elif head == "3x3":
                self.head = nn.Sequential(nn.Conv2d(channels, HIDDEN, 3, padding=1), nn.GroupNorm(4, HIDDEN), nn.SiLU(),
                                          nn.Conv2d(HIDDEN, 1, 1))
            else:
                raise ValueError(f"--heads: unknown head {head!r} (use {', '.join(HEADS)})")
            last = self.head if head == "1x1" else self.head[-1]
            nn.init.constant_(last.bias, -2.0)  # the U-Net's start: nothing is paint
            self.register_buffer("gate_settings", torch.tensor(GateSettings().values(), dtype=torch.float64))

        def train(self, mode: bool = True):
            super().train(mode)
            self.teacher.eval()  # frozen: Lightning's model.train() must not reach it
            return self

        @torch.no_grad()
        def features(self, images: torch.Tensor) -> torch.Tensor:
            """The teacher's probe features (B, C, h, w) of ``images`` (its whole forward runs, as in gated inference)."""
            with self._tap.capturing("mask"):
                self.teacher(images)
            return self._tap.take("mask")

        def head_logits(self, features: torch.Tensor) -> torch.Tensor:
            return nn.functional.interpolate(self.head(features).float(), self.input_size, mode="bilinear",
                                             align_corners=False)

        def forward(self, images: torch.Tensor) -> torch.Tensor:
            if images.ndim != 4 or images.shape[1] != 3:
                raise ValueError(f"mask head: images must be (B, 3, H, W), got {tuple(images.shape)}")
            return self.head_logits(self.features(images))

        scales = (1.0,)  # one look at an image, as the U-Net's default

        def grid_probability(self, images: torch.Tensor) -> torch.Tensor:
            """``m`` (B, 1, h, w) at ``input_size``: the grid its gate is made on, as the U-Net's."""
            return torch.sigmoid(self(images).float())

    return TeacherFeatureMask()


def load_teacher():
    from mirage_gsd.registry import create_backbone

    return create_backbone("dpt_dinov2", pretrained=TEACHER, input_size=TEACHER_INPUT_SIZE)


def head_module_class():
    """:class:`MaskModule` with its U-Net replaced by a head on the teacher's features (the optimizer sees the head only)."""
    from lightning.pytorch.utilities import rank_zero_info

    from mirage_gsd.gsd.mask.module import MaskModule

    class TeacherHeadMaskModule(MaskModule):
        def __init__(self, head: str = "1x1", **kwargs):
            super().__init__(**kwargs)
            self.network = build_head_network(load_teacher(), head, tuple(self.hparams.input_size))
            self.head_name = head

        def on_fit_start(self) -> None:
            rank_zero_info(f"mirage mask: {self.head_name} head on the world teacher's probe features, "
                           f"{head_parameters(self.network):,} trainable parameters")

        def configure_optimizers(self):
            return self.optimizer_factory(self.network.head.parameters())

        def on_save_checkpoint(self, checkpoint: dict) -> None:
            """Not a shipped mask: no ``mirage_mask`` record (the bench writes no checkpoint)."""

    return TeacherHeadMaskModule


def head_parameters(network) -> int:
    return sum(p.numel() for p in network.head.parameters())


def progress_callback(every: int):
    from lightning.pytorch.callbacks import Callback

    class Progress(Callback):
        """A line every ``every`` steps and after each validation: a log file, not a live bar."""

        def on_train_start(self, trainer, module):
            self.start, self.losses = time.perf_counter(), []

        def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
            # the mean of the last steps: one step's loss is a negative batch's (no paint) one time in five
            self.losses.append(float(outputs["loss"]) if isinstance(outputs, dict) else float(outputs))
            step = trainer.global_step
            if step % every == 0:
                print(f"  step {step:4d}  epoch {trainer.current_epoch}  mean loss of the last {len(self.losses)} "
                      f"{statistics.fmean(self.losses):.4f}  {time.perf_counter() - self.start:7.1f} s", flush=True)
                self.losses = []

        def on_validation_end(self, trainer, module):
            val = module.last_results.get("val")
            if val and not trainer.sanity_checking:
                print(f"  validation at step {trainer.global_step}: soft IoU {val['soft_iou']:.3f}, IoU {val['iou']:.3f}, "
                      f"twin mean {val['twin_mean']:.3f}, gate {val['gate']}", flush=True)

    return Progress()


def read_config() -> dict:
    """The mask config, its ``model`` and ``data`` sections as their ``init_args`` (its classes are the mask's)."""
    import yaml

    config = yaml.safe_load(CONFIG.read_text())
    return {**config, "model": config["model"]["init_args"], "data": config["data"]["init_args"]}


def make_datamodule(config: dict, world: Path):
    from mirage_gsd.gsd.mask.data import MaskDataModule

    data = dict(config["data"])
    data.update(root=str(world / "scenes"), manifest=str(world / "instances.jsonl"),
                negatives=[str(world / "negatives")])
    return MaskDataModule(**data)


def make_optimizer(config: dict, lr: float | None = None):
    """The config's optimizer (``model.optimizer``), its learning rate replaced by ``lr`` when given."""
    import functools
    import importlib

    spec = config["model"]["optimizer"]
    module_name, _, class_name = spec["class_path"].rpartition(".")
    options = {**spec.get("init_args", {}), **({} if lr is None else {"lr": lr})}
    return functools.partial(getattr(importlib.import_module(module_name), class_name), **options)


def cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def train_head(head: str, config: dict, world: Path, out: Path, steps: int | None, eval_batches: int | None,
               lr: float | None = None) -> dict:
    """Fit one head with the config's recipe, then test it; its figures, parameter count and times."""
    from lightning.pytorch import Trainer, seed_everything

    seed_everything(config.get("seed_everything", 1337), workers=True)
    datamodule = make_datamodule(config, world)
    model = config["model"]
    module = head_module_class()(head=head, input_size=model["input_size"], views=model.get("views", "alternate"),
                                 optimizer=make_optimizer(config, lr), results_dir=str(out / head))
    trainer_options = {k: v for k, v in config["trainer"].items() if k != "default_root_dir"}
    if steps is not None:  # a short run: one "epoch" of `steps` batches, then the validation that chooses the gate
        trainer_options.update(max_epochs=1, limit_train_batches=steps, check_val_every_n_epoch=1)
    if eval_batches is not None:
        trainer_options.update(limit_val_batches=eval_batches, limit_test_batches=eval_batches)
    trainer = Trainer(**trainer_options, default_root_dir=str(out / head), logger=False, enable_checkpointing=False,
                      enable_progress_bar=False, num_sanity_val_steps=0, use_distributed_sampler=False,
                      inference_mode=False, callbacks=[progress_callback(every=20)])
    print(f"{head} head: {head_parameters(module.network):,} trainable parameters; training", flush=True)
    wall, cpu = time.perf_counter(), cpu_seconds()
    trainer.fit(module, datamodule=datamodule)
    wall, cpu = time.perf_counter() - wall, cpu_seconds() - cpu
    validation = dict(module.last_results["val"])
    trainer.test(module, datamodule=datamodule, verbose=False)
    return {"head": head, "parameters": head_parameters(module.network), "steps": trainer.global_step,
            "epochs": trainer.current_epoch, "train_wall_s": wall, "train_cpu_s": cpu, "validation": validation,
            "test": dict(module.last_results["test"]), "network": module.network}


def inference_ms(networks: dict, runs: int) -> dict[str, float]:
    """Median ms per 96x128 image (batch 1) of each callable, interleaved round after round."""
    import torch

    image = torch.rand(1, 3, 96, 128, generator=torch.Generator().manual_seed(1))
    times: dict[str, list[float]] = {name: [] for name in networks}
    with torch.inference_mode():
        for run in networks.values():
            run(image)  # warm-up
        for _ in range(runs):
            for name, run in networks.items():
                start = time.perf_counter()
                run(image)
                times[name].append(time.perf_counter() - start)
    return {name: 1000 * statistics.median(values) for name, values in times.items()}


def _cell(table: dict, key: str) -> str:
    value = table.get(key, float("nan"))
    return "-" if value != value else f"{value:.3f}"


def _share(table: dict, key: str) -> str:
    value = table.get(key, float("nan"))
    return "-" if value != value else f"{100 * value:.1f}%"


def format_table(rows: list[dict]) -> str:
    lines = ["| mask, split | trainable params | IoU | recall | precision | twin objects mean m / share > 0.5 "
             "| flat controls | held-out negatives | train wall / CPU min | ms/image (with the teacher / head alone) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        for split in ("validation", "test"):
            figures = row[split]
            if split == "test":
                train = (f"{row['train_min']:.1f} (doc)" if "train_wall_s" not in row
                         else f"{row['train_wall_s'] / 60:.1f} / {row['train_cpu_s'] / 60:.1f}")
                cost = f"{train} | {row['ms']}"
            else:
                cost = "- | -"
            lines.append(
                f"| {row['name']} {split} | {row['parameters']:,} | {_cell(figures, 'iou')} | {_cell(figures, 'recall')} "
                f"| {_cell(figures, 'precision')} | {_cell(figures, 'twin_mean')} / {_share(figures, 'twin_share')} "
                f"| {_cell(figures, 'flat_mean')} / {_share(figures, 'flat_share')} "
                f"| {_cell(figures, 'negative_mean')} / {_share(figures, 'negative_share')} | {cost} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", type=Path, default=ROOT / "data" / "world",
                        help="the rendered world (scenes/, instances.jsonl, negatives/, twins, flats)")
    parser.add_argument("--heads", nargs="+", choices=HEADS, default=list(HEADS))
    parser.add_argument("--steps", type=int, default=None,
                        help="a short run: this many training steps, then one validation (default: the config's epochs)")
    parser.add_argument("--eval-batches", type=int, default=None, help="at most this many batches per evaluation loader")
    parser.add_argument("--lr", type=float, default=None,
                        help="the heads' learning rate (default: the config's, the U-Net's: Adam moves each weight "
                             "about lr a step, which bounds how far a head of a few weights gets)")
    parser.add_argument("--runs", type=int, default=30, help="timed inference runs per network (median)")
    parser.add_argument("--out", type=Path, default=Path("runs/mask_architectures"), help="where the JSON goes")
    add_threads_argument(parser)
    args = parser.parse_args()
    threads = set_threads(args.threads)
    if not (args.world / "instances.jsonl").is_file():
        parser.error(f"--world {args.world}: no instances.jsonl there (render it with `make demo`)")
    if args.steps is not None and args.steps < 1:
        parser.error(f"--steps must be at least 1, got {args.steps}")

    import torch

    from mirage_gsd.gsd.mask.network import MaskUNet

    config = read_config()
    lr = config["model"]["optimizer"]["init_args"]["lr"] if args.lr is None else args.lr
    print(f"mask architectures on {args.world}, {threads} thread(s), heads at lr {lr:g}", flush=True)
    results = [train_head(head, config, args.world, args.out, args.steps, args.eval_batches, args.lr) for head in args.heads]

    unet = MaskUNet(tuple(config["model"]["widths"]), tuple(config["model"]["input_size"])).eval()
    first = results[0]["network"].eval()
    networks = {"unet": unet, "teacher": first.teacher}
    for result in results:
        network = result["network"].eval()
        networks[f"{result['head']}+teacher"] = network
        features = network.features(torch.rand(1, 3, 96, 128, generator=torch.Generator().manual_seed(1)))
        networks[f"{result['head']} alone"] = lambda _image, network=network, features=features: network.head_logits(features)
    timing = inference_ms(networks, args.runs)

    rows = [{"name": "U-Net w16 (docs)", "parameters": UNET_W16["parameters"], "train_min": UNET_W16["train_min"],
             "ms": f"{timing['unet']:.2f} (no teacher needed)", **{k: UNET_W16[k] for k in ("validation", "test")}}]
    for result in results:
        rows.append({**result, "name": f"{result['head']} head",
                     "ms": f"{timing[result['head'] + '+teacher']:.2f} / {timing[result['head'] + ' alone']:.3f}"})
    print()
    print(f"mirage mask: U-Net on RGB vs a head on the world teacher's features, {threads} thread(s); "
          f"heads trained {results[0]['steps']} steps ({results[0]['epochs']} epochs) at lr {lr:g}")
    print(format_table(rows))
    print(f"inference ms per 96x128 image, median of {args.runs}: " + ", ".join(f"{k} {v:.3f}" for k, v in timing.items()))
    args.out.mkdir(parents=True, exist_ok=True)
    record = {"threads": threads, "world": str(args.world), "lr": lr, "timing_ms": timing,
              "heads": [{k: v for k, v in r.items() if k != "network"} for r in results], "unet_docs": UNET_W16}
    (args.out / "mask_architectures.json").write_text(json.dumps(record, indent=1, default=str))
    print(f"full precision: {args.out / 'mask_architectures.json'}")


if __name__ == "__main__":
    main()
