"""The quickstart: probe -> score -> tame on Mirage World, end to end, on a laptop CPU.

``make demo`` runs ``python -m mirage_gsd demo --config configs/quickstart.yaml``:

1. render Mirage World into ``data/world`` unless it is there (``world --scenes N --size 192 256``:
   twice the 96x128 views the models see, so a crop view is cut from native pixels);
2. write its manifest (scene-level split, 4 crops per scene) and a folder of the real twins of
   the train scenes, which join the negatives (real objects the student must keep);
3. get the world teacher: the shipped weights in ``mirage_gsd/assets/world_teacher`` when they
   were made for this world, else train one (``world-teacher``);
4. ``fit`` GSD with the quickstart config, then ``test`` the best checkpoint with the ground-truth
   callback (:class:`mirage_gsd.callbacks.world_report.WorldGroundTruth`) and the shipped world mask
   (``mirage_gsd/assets/world_mask``, when it was made for this world), printing the DCS/CCS rows
   (a tilted plane, the ground truth, the ground truth with each ROI's plane, teacher, the plain
   student, the student gated by the mask and the teacher repaired inside it), the ground-truth
   figures with 95% intervals, each answer's change against the teacher on the full views and on
   the crop views, and the mask's quality by view, and saving a picture.

Every step reuses what an earlier run left, so an interrupted demo resumes (an interrupted fit
from its ``final.ckpt``); an interrupted step ends the demo there, with exit status 130 or 143.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from mirage_gsd.console import say
from mirage_gsd.threads import aten_convolutions

ASSETS = Path(__file__).resolve().parents[2] / "assets"  # mirage_gsd/assets, shipped with the package
ASSET_TEACHER = ASSETS / "world_teacher"
ASSET_MASK = ASSETS / "world_mask"
#: the demo's and the world study's world (the shipped teacher's): native renders twice the quickstart's
#: 96x128 views; the demo's choice, not the generator's default, and the CLI's --size default reads it here
WORLD_SIZE = (192, 256)


@dataclass
class DemoOptions:
    """What ``python -m mirage_gsd demo`` takes (its ``--help`` says each)."""

    config: Path = Path("configs/quickstart.yaml")
    world: Path = Path("data/world")
    scenes: int = 600
    seed: int = 0
    size: tuple[int, int] = WORLD_SIZE
    teacher: Path = Path("data/world_teacher")
    teacher_steps: int = 800
    retrain_teacher: bool = False
    runs: Path = Path("runs/quickstart")
    workers: int = field(default_factory=lambda: min(2, os.cpu_count() or 1))


def _log(message: str) -> None:
    say("demo", message)


def ensure_world(world: Path, scenes: int, seed: int, workers: int, size: tuple[int, int] = WORLD_SIZE) -> dict:
    from mirage_gsd.console import ProgressLines
    from mirage_gsd.io import read_json
    from mirage_gsd.world import generate_world

    info = world / "world.json"
    if info.exists():
        summary = read_json(info)
        made = (summary["counts"]["scenes"], summary["seed"], tuple(summary["size"]))
        if made != (scenes, seed, tuple(size)):
            raise SystemExit(f"demo: {world} holds a world of {made[0]} scenes, seed {made[1]}, size {made[2]}; "
                             f"asked for {scenes}, {seed}, {tuple(size)}: pass another --world or remove it")
        _log(f"world: reusing {world} ({summary['counts']['scenes']} scenes, seed {summary['seed']})")
        return summary
    _log(f"world: rendering {scenes} scenes at {size[0]}x{size[1]} into {world}")
    return generate_world(world, scenes=scenes, seed=seed, size=tuple(size), workers=workers,
                          on_rendered=ProgressLines("world: rendered").update)


def ensure_manifest(world: Path) -> Path:
    from mirage_gsd.scenes.instances import make_instances, write_manifest

    manifest = world / "instances.jsonl"
    if not manifest.exists():
        skipped = []
        records = make_instances(world / "scenes", val_share=0.05, manifest_dir=world, on_error=skipped.append)
        write_manifest(records, manifest)
        _log(f"manifest: {len(records)} instances -> {manifest} ({len(skipped)} scenes without a valid crop skipped)")
    return manifest


def ensure_train_twins(world: Path) -> Path:
    """Hard links (or copies) of the twins of non-test scenes: the test twins stay unseen."""
    from mirage_gsd.benchmark.world_truth import held_out_scene_keys

    folder = world / "train_twins"
    if folder.exists():
        return folder
    held_out = set(held_out_scene_keys(world))
    partial = world / "train_twins.partial"
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir()
    for twin in sorted((world / "twins").glob("*.png")):
        if twin.stem in held_out:
            continue
        try:
            os.link(twin, partial / twin.name)
        except OSError:
            shutil.copy2(twin, partial / twin.name)
    partial.rename(folder)
    return folder


def shipped_teacher_fits(world_summary: dict, record: Path = ASSET_TEACHER / "teacher.json") -> bool:
    """Whether the shipped asset whose record is ``record`` (``teacher.json``, ``mask.json``) was made
    for the world ``world_summary`` describes (same seed, size, generator and scene count)."""
    from mirage_gsd.io import read_json

    info = record
    if not info.exists():
        return False
    made_for = read_json(info).get("world_summary", {})
    keys = ("seed", "size", "generator_version")
    return all(made_for.get(k) == world_summary.get(k) for k in keys) and made_for.get("counts", {}).get(
        "scenes"
    ) == world_summary.get("counts", {}).get("scenes")


def ensure_teacher(world: Path, world_summary: dict, teacher: Path, steps: int, retrain: bool) -> Path:
    from mirage_gsd.experiments.pipelines.world_teacher import train_world_teacher

    if (teacher / "config.json").exists():
        _log(f"teacher: reusing {teacher}")
        return teacher
    if not retrain and shipped_teacher_fits(world_summary):
        _log(f"teacher: shipped weights {ASSET_TEACHER}")
        return ASSET_TEACHER
    _log(f"teacher: training on real objects only ({steps} steps) -> {teacher}")
    train_world_teacher(world, teacher, steps=steps, batch_size=8)
    return teacher


def world_run_args(world: Path, manifest: Path, twins: Path, teacher: Path, runs: Path) -> list[str]:
    return [
        f"--model.backbone_args.pretrained={teacher}",
        f"--data.root={world / 'scenes'}",
        f"--data.manifest={manifest}",
        f"--data.negatives=[{world / 'negatives'}, {twins}]",
        f"--trainer.default_root_dir={runs}",
    ]


def fit_start(runs: Path) -> list[str]:
    """How the demo's fit starts: from where an interrupted fit of ``runs`` stopped (``--ckpt_path``
    to its ``final.ckpt``), else afresh: the demo owns its run folder, so a rerun replaces a run it
    finished before."""
    from mirage_gsd.callbacks.run import FINISHED
    from mirage_gsd.experiments.lightning.run_folder import final_state

    final = runs / "checkpoints" / "final.ckpt"
    state = final_state(final) if final.is_file() else {}
    if state.get("ended") not in (None, FINISHED) and not state.get("try_out"):
        _log(f"fit: resuming the run stopped by {state['ended']} after step {state['step']} ({final})")
        return [f"--ckpt_path={final}"]
    return ["--overwrite_run=true"]


@aten_convolutions
def run_demo(args: DemoOptions) -> int:
    from mirage_gsd.experiments.lightning.cli import run_lightning_cli
    from mirage_gsd.experiments.lightning.run_folder import best_checkpoint

    start = time.perf_counter()
    summary = ensure_world(args.world, args.scenes, args.seed, args.workers, tuple(args.size))
    manifest = ensure_manifest(args.world)
    twins = ensure_train_twins(args.world)
    teacher = ensure_teacher(args.world, summary, args.teacher, args.teacher_steps, args.retrain_teacher)
    paths = world_run_args(args.world, manifest, twins, teacher, args.runs)
    mask = ASSET_MASK if shipped_teacher_fits(summary, ASSET_MASK / "mask.json") else None
    report = {"class_path": "mirage_gsd.callbacks.world_report.WorldGroundTruth",
              "init_args": {"world": str(args.world), **({"mask": str(mask)} if mask else {})}}
    world_callback = f"--trainer.callbacks+={json.dumps(report)}"
    _log("fit: Grounded Self-Distillation")
    run_lightning_cli(["fit", "--config", str(args.config), *paths, *fit_start(args.runs)])
    checkpoint = best_checkpoint(args.runs)
    _log(f"test: {checkpoint}" + (f", gated and repaired by the shipped mask {mask}" if mask else
                                 " (no shipped mask for this world: plain student only)"))
    run_lightning_cli(["test", "--config", str(args.config), *paths, world_callback, f"--ckpt_path={checkpoint}"])
    _log(f"done in {time.perf_counter() - start:.0f} s; tables and pictures under {args.runs}")
    return 0
