"""Every command that is not a LightningCLI subcommand, registered one way: ``add_<name>(sub)``
defines the flags and sets ``handler``; the handler turns the parsed flags into a call of a typed
library function. Nothing here imports torch at module level, so ``--help`` stays fast; each
handler imports what it runs.

A handler returns the exit status; a user error (a missing file, a refused checkpoint) is raised
and printed by :func:`mirage_gsd.cli.main.main` as one ``error: ...`` line, exit 2.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

# the demo module imports no library at its top: --help stays fast
from mirage_gsd.experiments.pipelines.demo import WORLD_SIZE
from mirage_gsd.scenes.protocol import DEFAULT_SEED, MIN_COVERAGE, PAPER_VIEW_SIZE
from mirage_gsd.threads import add_threads_argument, check_device, set_threads

DEFAULT_PROBE_SIZE = PAPER_VIEW_SIZE
DEFAULT_EXPORT_PROBE_SIZE = (64, 96)


def _console():
    from rich.console import Console

    return Console(stderr=True)


def _deprecated(old: str, new: str):
    """An ``argparse`` action for a flag's old spelling: stores into ``new``'s destination and
    prints one deprecation line."""

    class Deprecated(argparse.Action):
        def __call__(self, parser, namespace, values, option_string=None):
            print(f"note: {old} is deprecated, use {new}", file=sys.stderr)
            setattr(namespace, self.dest, values)

    return Deprecated


# --- benchmark -------------------------------------------------------------------------------


def add_instances(sub) -> None:
    p = sub.add_parser(
        "instances",
        help="make the benchmark manifest: 4 context-restricted crops per scene + the scene-level split",
        description="Read a folder of 3D-Mirage scenes (LabelMe JSON + images) and write instances.jsonl.",
    )
    p.add_argument("--root", required=True, type=Path, help="folder of <name>.json + <name>.jpg|png")
    p.add_argument("--out", type=Path, default=None, help="manifest path (default: ROOT/instances.jsonl)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED,
                   help=f"split and crop seed ({DEFAULT_SEED} = released protocol)")
    p.add_argument("--crops", type=int, default=4, help="crops per scene")
    p.add_argument("--min-coverage", type=float, default=MIN_COVERAGE, help="minimum ROI share of each crop's area")
    p.add_argument("--test-share", type=float, default=0.10, help="share of scenes in the test split")
    p.add_argument("--val-share", type=float, default=0.0, help="share of scenes in the val split (after test)")
    p.set_defaults(handler=_run_instances)


def _run_instances(args) -> int:
    from mirage_gsd.scenes.instances import write_instances

    return write_instances(args.root, args.out, seed=args.seed, crops=args.crops, min_coverage=args.min_coverage,
                           test_share=args.test_share, val_share=args.val_share)


def _add_root_argument(p) -> None:
    p.add_argument("--root", type=Path, default=None, metavar="DIR",
                   help="the data root: every image and annotation the manifest names must lie under it, links "
                        "resolved (default: the manifest's folder; give it for a manifest written elsewhere with "
                        "instances --out)")


def add_score(sub) -> None:
    p = sub.add_parser(
        "score",
        help="score saved predictions (full/<scene>.npy, crop/<id>.npy) against a manifest: DCS, CCS",
        description=(
            "Score a model that is not a plugin from saved predictions. Scores depend on the "
            "prediction resolution (t is a sum over pixels): the JSON records each crop size."
        ),
    )
    p.add_argument("--manifest", required=True, type=Path, help="instances.jsonl")
    _add_root_argument(p)
    p.add_argument("--predictions", required=True, type=Path, help="folder with full/ and crop/ .npy files")
    p.add_argument("--split", default="test", help="train | val | test | all (default: test)")
    p.add_argument("--out", type=Path, default=None, help="write the scores as JSON here")
    add_threads_argument(p)
    p.set_defaults(handler=_run_score)


def _run_score(args) -> int:
    threads = set_threads(args.threads)  # before torch loads, so OpenMP reads its wait policy
    from rich.console import Console
    from rich.progress import track
    from rich.table import Table

    from mirage_gsd.benchmark.scoring import SCORE_KEYS, score_predictions, write_report
    from mirage_gsd.console import format_score, score_label, verbose
    from mirage_gsd.scenes.instances import read_manifest

    console = _console()
    console.print(f"threads: {threads}", highlight=False)
    records = read_manifest(args.manifest, args.root)
    if not args.predictions.is_dir():
        raise FileNotFoundError(f"{args.predictions}: no such predictions folder (expected full/<scene>.npy and "
                                "crop/<id>.npy inside)")
    # every skip is in the report (and the JSON's skipped_instances); the console gets one summary line
    on_skip = (lambda _id, reason: console.print(f"skipped {_id}: {reason}", highlight=False, markup=False)) \
        if verbose() else None
    report = score_predictions(
        records,
        args.predictions,
        split=args.split,
        on_skip=on_skip,
        progress=lambda items: track(items, description="scoring", console=console, transient=True),
    )
    if report.skipped:
        where = f"; each with its reason in {args.out} (skipped_instances)" if args.out else \
            "; --out FILE.json lists each with its reason (skipped_instances), --verbose prints them"
        console.print(f"skipped {len(report.skipped)} of {len(report.skipped) + report.n} instances{where}",
                      highlight=False, markup=False, soft_wrap=True)
    table = Table(title=f"3D-Mirage scores ({args.split}, {report.n} instances, {len(report.skipped)} skipped)")
    for key in SCORE_KEYS:  # CCS and its D terms x1e-4, as the paper prints them; --out keeps full precision
        table.add_column(score_label(key, multiline=True), justify="right")
    table.add_row(*(format_score(k, report.scores[k]) for k in SCORE_KEYS))
    Console().print(table)
    if args.out is not None:
        write_report(report, args.out)
        console.print(f"wrote {args.out}")
    if report.n == 0:
        print("error: no valid instance to score", file=sys.stderr)
        return 1
    return 0


def add_probe(sub) -> None:
    p = sub.add_parser(
        "probe",
        help="evaluate a list of models (plugins, exports, checkpoints, saved predictions) on the same instances",
        description="Probe several models on the same 3D-Mirage instances in one run. "
                    "Writes OUT/table.md, table.csv, scores.json and plots.",
    )
    p.add_argument("--manifest", required=True, type=Path, help="instances.jsonl")
    _add_root_argument(p)
    p.add_argument("--models", required=True, type=Path, help="models.yaml: a list of {name, kind, ...}")
    p.add_argument("--split", default="test", help="train | val | test | all (default: test)")
    p.add_argument("--out", type=Path, default=Path("probe"), help="output folder (default: ./probe); holds the cache")
    p.add_argument("--baseline", default=None, help="model the relative change is measured against (default: the first)")
    p.add_argument("--device", default="cpu", help="torch device for the models (default: cpu)")
    p.add_argument("--size", type=int, nargs=2, default=list(DEFAULT_PROBE_SIZE), metavar=("H", "W"),
                   help="processing size of both views (default: 480 640)")
    p.add_argument("--batch-size", type=int, default=8, help="views per forward pass (default: 8)")
    p.add_argument("--panels", type=int, default=3, help="instances drawn as baseline-vs-model panels (default: 3)")
    p.add_argument("--only", nargs="+", default=None, metavar="NAME",
                   help="run only these models of the list (default: all; a predictions folder that is absent is "
                        "listed as not run)")
    add_threads_argument(p)
    p.set_defaults(handler=_run_probe)


def _run_probe(args) -> int:
    threads = set_threads(args.threads)
    check_device(args.device, "--device")  # before any model loads
    from mirage_gsd.benchmark.probe import not_run_lines, run_probe
    from mirage_gsd.benchmark.world_truth import write_truth_predictions
    from mirage_gsd.inference.probe_loader import probe_network

    console = _console()
    console.print(f"threads: {threads}", highlight=False)
    result = run_probe(args.manifest, args.models, args.out, split=args.split, root=args.root, baseline=args.baseline,
                       device=args.device, size=tuple(args.size), batch_size=args.batch_size,
                       panels=args.panels, console=console, load_checkpoint=probe_network,
                       write_truth=write_truth_predictions, only=args.only)
    console.print(f"wrote {args.out / 'table.md'}, table.csv, scores.json and plots", highlight=False)
    for line in not_run_lines(result):  # last, where a reader of the run looks: what is missing and how to make it
        console.print(line, highlight=False, markup=False, soft_wrap=True)
    return 0 if all(m["n"] > 0 for m in result["models"]) else 1


def add_plot(sub) -> None:
    p = sub.add_parser(
        "plot",
        help="redraw the second-order space from saved scores, or draw boundary-mask figures of scenes",
        description=("`plot --scores scores.json --out DIR` redraws the second-order space of a probe (or a "
                     "`score --out` JSON); `plot --masks --root SCENES --out DIR` draws ROI, ring, guard, edge "
                     "and seam of each scene for checking annotations."),
    )
    p.add_argument("--scores", type=Path, default=None, help="a probe scores.json or a `score --out` JSON")
    p.add_argument("--masks", action="store_true", help="draw boundary masks of the scenes in --root")
    p.add_argument("--root", type=Path, default=None, help="folder of 3D-Mirage scenes (with --masks)")
    p.add_argument("--limit", type=int, default=None, help="at most this many scenes (with --masks)")
    p.add_argument("--size", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help="resize images first, as the loss sees them (e.g. 480 640; default: the image's size)")
    p.add_argument("--predictions", type=Path, default=None,
                   help="a predictions folder: its full/<scene>.npy splits the ring into edge and seam "
                        "(default: the image luminance)")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.set_defaults(handler=_run_plot)


def _run_plot(args) -> int:
    from mirage_gsd.benchmark.probe import draw_mask_figures, scores_for_plot

    console = _console()
    if args.masks:
        if args.root is None:
            raise ValueError("plot --masks needs --root SCENES_DIR")
        written = draw_mask_figures(args.root, args.out, args.limit, tuple(args.size) if args.size else None,
                                    args.predictions, console)
    else:
        if args.scores is None:
            raise ValueError("plot: give --scores scores.json, or --masks --root SCENES_DIR")
        from mirage_gsd.benchmark.viz import plot_second_order_space

        written = [args.out / "second_order_space.png"]
        plot_second_order_space(scores_for_plot(args.scores), written[0])
    console.print(f"wrote {len(written)} figure(s) to {args.out}", highlight=False)
    return 0


def add_backbones(sub) -> None:
    p = sub.add_parser("backbones", help="list the registered backbone plugins (built-in and entry points)")
    p.set_defaults(handler=_run_backbones)


def _run_backbones(args) -> int:
    from mirage_gsd.registry import ENTRY_POINT_GROUP, get_backbone_class, list_backbones

    for name in list_backbones():
        cls = get_backbone_class(name)
        print(f"{name:<16} {cls.__module__}.{cls.__qualname__}  (default output: {getattr(cls, 'output', '?')})")
    print(f"add one: an entry point in the '{ENTRY_POINT_GROUP}' group of your own distribution (docs/plugins.md)")
    return 0


def add_data(sub) -> None:
    p = sub.add_parser(
        "data",
        help="get the paper's data: the 3D-Mirage release from the hub, the negatives from their archives",
        description="`data 3d-mirage --out DIR` downloads the released scenes (resumable; a complete local copy "
                    "is used as is; --source DIR copies from a local snapshot instead). `data negatives "
                    "--pennfudan ZIP --camvid ZIP --out DIR` unpacks the official archives, images only. What an "
                    "archive or --source holds is checked file by file (regular files only, links never followed, "
                    "size caps per file and per run, images decoded within the pixel budget): a refused file is "
                    "named in one summary line and the rest is written.",
    )
    which = p.add_subparsers(dest="dataset", metavar="<dataset>", required=True)
    mirage = which.add_parser("3d-mirage", help="the 468 released scenes (LabelMe JSON + images)")
    mirage.add_argument("--out", type=Path, required=True, help="folder for the scenes (then: instances --root OUT)")
    mirage.add_argument("--repo-id", default="hdnndh/3D-Mirage", help="dataset repository on the Hugging Face hub")
    mirage.add_argument("--revision", default=None, help="a branch, tag or commit of the dataset repository")
    mirage.add_argument("--source", type=Path, default=None,
                        help="a local copy laid out like the hub snapshot (air-gapped machines): copied, no network")
    mirage.add_argument("--allow-partial", action="store_true",
                        help="mark a copy with fewer scenes than the release's 468 complete (without it a short copy "
                             "is kept, not marked complete, and the command fails saying found vs expected)")
    mirage.set_defaults(handler=_run_data_mirage)
    negatives = which.add_parser("negatives", help="Penn-Fudan and CamVid images from their official zip archives")
    negatives.add_argument("--out", type=Path, required=True, help="folder for pennfudan/ and camvid/")
    negatives.add_argument("--pennfudan", type=Path, default=None, help="PennFudanPed.zip")
    negatives.add_argument("--camvid", type=Path, default=None, help="701_StillsRaw_full.zip")
    negatives.add_argument("--masks", type=Path, default=None, metavar="DIR",
                           help="hold out a fifth of Penn-Fudan with its PedMasks in DIR/images, DIR/masks (outside "
                                "--out): real people for the mirage mask's false positives (data.people)")
    negatives.set_defaults(handler=_run_data_negatives)


def _run_data_mirage(args) -> int:
    from rich.progress import track

    from mirage_gsd.benchmark.datasets import MIRAGE_REPO_ID, RELEASE_SCENES, describe, fetch_3d_mirage

    console = _console()
    # the release's size is known for the release only; another repository is taken as it comes
    expected = RELEASE_SCENES if args.repo_id == MIRAGE_REPO_ID else None
    summary = fetch_3d_mirage(args.out, args.repo_id, args.revision, source=args.source,
                              progress=lambda items: track(items, description="copying", console=console, transient=True),
                              expected_scenes=expected, allow_partial=args.allow_partial)
    print(describe(summary))
    return 0


def _run_data_negatives(args) -> int:
    from mirage_gsd.benchmark.datasets import describe, unpack_negatives

    print(describe(unpack_negatives(args.out, args.pennfudan, args.camvid, people=args.masks)))
    return 0


# --- inference -------------------------------------------------------------------------------


def add_export(sub) -> None:
    p = sub.add_parser(
        "export",
        help="merge a trained LoRA into its backbone and save it as a plain transformers/diffusers model",
        description=(
            "Rebuild the model from the checkpoint's hyper-parameters (or --config), merge the adapter "
            "and save the backbone with save_pretrained; DIR/mirage_export.json records the checks "
            "(max |merged - unmerged| and max |reloaded - merged| on a seeded random batch), DIR/README.md "
            "is a model card and DIR/adapter/ the adapter alone in peft's format."
        ),
    )
    p.add_argument("--ckpt_path", dest="ckpt_path", type=Path, default=None,
                   help="adapter checkpoint written by `fit` (the spelling `test`/`predict` use)")
    p.add_argument("--ckpt", dest="ckpt_path", type=Path, action=_deprecated("--ckpt", "--ckpt_path"),
                   help=argparse.SUPPRESS)
    p.add_argument("--out", required=True, type=Path, help="folder to write the exported model to")
    p.add_argument("--config", type=Path, default=None, help="LightningCLI YAML whose model section rebuilds the module")
    p.add_argument("--pretrained", default=None,
                   help="base model (folder or hub id) replacing the one the checkpoint names, e.g. after moving it")
    p.add_argument("--probe-size", nargs=2, type=int, default=DEFAULT_EXPORT_PROBE_SIZE, metavar=("H", "W"),
                   help=f"image size of the random check batch (default {DEFAULT_EXPORT_PROBE_SIZE[0]} "
                        f"{DEFAULT_EXPORT_PROBE_SIZE[1]})")
    p.add_argument("--mask", type=Path, default=None,
                   help="a mirage-mask checkpoint or folder: written as DIR/mirage_mask/, the blend in the model card")
    p.add_argument("--repair", choices=("plane",), default=None,
                   help="with --mask: the export answers with detect-and-repair (the teacher, a ring-plane fill "
                        "inside the mask's gate) instead of the gated student")
    p.set_defaults(handler=_run_export)


def _run_export(args) -> int:
    if args.ckpt_path is None:
        raise ValueError("export: give the adapter checkpoint with --ckpt_path CKPT")
    from mirage_gsd.inference.export import export_checkpoint

    record = export_checkpoint(args.ckpt_path, args.out, args.config, probe_size=tuple(args.probe_size),
                               pretrained=args.pretrained, mask=args.mask, repair=args.repair)
    print(f"max |merged - unmerged| = {record['max_abs_diff']:.3g} (prediction scale {record['prediction_scale']:.3g})")
    print(f"max |reloaded - merged| = {record['reload']['max_abs_diff']:.3g}")
    print(f"exported {record['backbone']} ({record['prediction_type']}) to {args.out}")
    return 0


# --- Mirage World and the experiments --------------------------------------------------------


def add_world(sub) -> None:
    from mirage_gsd.world.paint import SHADOW_MODES, PaintCue
    from mirage_gsd.world.scenes import DEFAULT_SIZE

    defaults = PaintCue()
    p = sub.add_parser(
        "world",
        help="render Mirage World: painted illusions, real twins, flat controls, negatives, ground truth",
        description="Procedural street scenes where monocular depth hallucinates, in the 3D-Mirage layout. "
                    "Writes the world only: `demo` and `world-study` also write instances.jsonl and train_twins/.",
    )
    p.add_argument("--out", type=Path, required=True, help="folder to write the world into")
    p.add_argument("--scenes", type=int, default=2000, help="painted scenes (each with twin and flat)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--negatives", type=int, default=None, help="real-object scenes (default: scenes / 4)")
    p.add_argument("--size", type=int, nargs=2, default=list(DEFAULT_SIZE), metavar=("H", "W"))
    p.add_argument("--workers", type=int, default=1, help="processes (bytes do not depend on it)")
    p.add_argument("--nested-share", type=float, default=0.15)
    p.add_argument("--two-surface-share", type=float, default=0.2)
    p.add_argument("--cue-texture", type=float, default=defaults.texture_through)
    p.add_argument("--cue-border", type=float, default=defaults.border_px)
    p.add_argument("--cue-shadow", choices=SHADOW_MODES, default=defaults.shadow)
    p.add_argument("--cue-posterize", type=int, default=defaults.posterize)
    p.add_argument("--cue-contrast", type=float, default=defaults.contrast)
    p.add_argument("--cue-grain", type=float, default=defaults.grain)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(handler=_run_world)


def _run_world(args) -> int:
    from mirage_gsd.console import ProgressLines
    from mirage_gsd.world import PaintCue, generate_world

    cue = PaintCue(texture_through=args.cue_texture, border_px=args.cue_border, shadow=args.cue_shadow,
                   posterize=args.cue_posterize, contrast=args.cue_contrast, grain=args.cue_grain)
    summary = generate_world(args.out, args.scenes, args.seed, tuple(args.size), args.negatives, cue=cue,
                             nested_share=args.nested_share, two_surface_share=args.two_surface_share,
                             workers=args.workers, progress=not args.no_progress,
                             on_rendered=None if args.no_progress else ProgressLines("world: rendered").update)
    print(f"mirage world: {summary['counts']['scenes']} scenes + {summary['counts']['negatives']} negatives "
          f"in {summary['elapsed_s']:.1f} s ({summary['items_per_s']} /s) -> {summary['out']}")
    return 0


def add_world_teacher(sub) -> None:
    p = sub.add_parser(
        "world-teacher",
        help="train the small world teacher on real objects only (it then hallucinates on paint)",
        description="Depth-supervised DPT-DINOv2 on Mirage World's negatives and train twins; saves a transformers folder.",
    )
    p.add_argument("--world", type=Path, required=True, help="a folder written by `world`")
    p.add_argument("--out", type=Path, required=True, help="where to save the teacher (save_pretrained layout)")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--input-size", type=int, default=None, help="processing size, a multiple of the patch (default 196)")
    p.add_argument("--view-size", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help="size of the training views, the student's full and crop views (default 96 128)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--init", type=Path, default=None, help="continue training from this teacher folder")
    p.add_argument("--checkpoint-every", type=int, default=0, help="also save every N steps under OUT/checkpoints")
    p.add_argument("--gradient-weight", type=float, default=0.5,
                   help="weight of the loss's multi-scale gradient-matching term (sharper objects, more relief)")
    p.add_argument("--patch-size", type=int, default=None,
                   help="ViT patch of a teacher trained from scratch (default 14; 7: 4x the tokens, ~3x the compute)")
    p.set_defaults(handler=_run_world_teacher)


def _run_world_teacher(args) -> int:
    from mirage_gsd.experiments.pipelines.world_teacher import run_world_teacher

    command = "python -m mirage_gsd " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["world-teacher"] else None
    # sizes left unset take the library's defaults (they live beside the teacher's config)
    sizes = {k: v for k, v in (("input_size", args.input_size), ("patch_size", args.patch_size),
                                ("view_size", tuple(args.view_size) if args.view_size else None)) if v is not None}
    summary = run_world_teacher(args.world, args.out, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                                seed=args.seed, init=args.init, checkpoint_every=args.checkpoint_every,
                                gradient_weight=args.gradient_weight, command=command, **sizes)
    _console().print(f"teacher: {summary['pairs']} real-object images, final SSI loss {summary['final_loss']:.3f} -> {args.out}")
    return 0


def add_world_study(sub) -> None:
    p = sub.add_parser("world-study", help="GSD variants on one Mirage World: one table (Markdown + CSV) and a figure",
                       description="Fit and test GSD variants (the paper recipe, ablations, new options) on one "
                                   "Mirage World and teacher; each variant is cached, so a study resumes.")
    p.add_argument("--study", type=Path, default=Path("configs/world_study.yaml"), help="base config and variants")
    p.add_argument("--out", type=Path, default=Path("runs/world_study"), help="variant cache, table and figure")
    p.add_argument("--world", type=Path, default=Path("data/world"), help="Mirage World (rendered if missing)")
    p.add_argument("--teacher", type=Path, default=Path("data/world_teacher"), help="teacher folder (shipped one if it fits)")
    p.add_argument("--max-steps", type=int, default=None, help="training steps per variant (default: the study's)")
    p.add_argument("--only", nargs="*", default=None, help="run only these variants (the table lists every cached one)")
    p.add_argument("--jobs", type=int, default=1,
                   help="variants fitted at once, each in its own process with cores/jobs threads (2 on a 2-core box "
                        "halves the wall time; logs go to OUT/variants/<name>.log)")
    p.set_defaults(handler=_run_world_study)


def _run_world_study(args) -> int:
    from mirage_gsd.experiments.studies.world_study import StudyOptions, run_world_study

    return run_world_study(StudyOptions(study=args.study, out=args.out, world=args.world, teacher=args.teacher,
                                        max_steps=args.max_steps, only=args.only, jobs=args.jobs))


def add_demo(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="quickstart on Mirage World: world -> teacher -> GSD -> test table and picture",
        description="The quickstart: probe -> score -> tame on Mirage World, end to end, on a laptop CPU. "
                    "Every step reuses what an earlier run left, so an interrupted demo resumes.",
    )
    p.add_argument("--config", type=Path, default=Path("configs/quickstart.yaml"), help="LightningCLI config of fit/test")
    p.add_argument("--world", type=Path, default=Path("data/world"), help="where Mirage World lives (made if missing)")
    p.add_argument("--scenes", type=int, default=600, help="painted scenes to render when the world is missing")
    p.add_argument("--seed", type=int, default=0, help="world seed (the shipped teacher was trained on seed 0)")
    p.add_argument("--size", type=int, nargs=2, default=list(WORLD_SIZE), metavar=("H", "W"),
                   help="native render size (the shipped teacher's world: 192 256)")
    p.add_argument("--teacher", type=Path, default=Path("data/world_teacher"), help="teacher folder (trained if missing)")
    p.add_argument("--teacher-steps", type=int, default=800, help="training steps when a teacher must be trained")
    p.add_argument("--retrain-teacher", action="store_true", help="ignore the shipped teacher weights")
    p.add_argument("--runs", type=Path, default=Path("runs/quickstart"), help="fit/test output folder")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="world rendering processes")
    p.set_defaults(handler=_run_demo)


def _run_demo(args) -> int:
    from mirage_gsd.experiments.pipelines.demo import DemoOptions, run_demo

    return run_demo(DemoOptions(config=args.config, world=args.world, scenes=args.scenes, seed=args.seed,
                                size=tuple(args.size), teacher=args.teacher, teacher_steps=args.teacher_steps,
                                retrain_teacher=args.retrain_teacher, runs=args.runs, workers=args.workers))


def _mask_world_arguments(p, out_help: str) -> None:
    """The arguments a study of a GSD checkpoint and a mirage mask on Mirage World takes."""
    p.add_argument("--ckpt_path", type=Path, required=True, help="a GSD adapter checkpoint (the student the mask gates)")
    p.add_argument("--mask", type=Path, required=True, help="a mirage-mask checkpoint or mirage_mask/ folder")
    p.add_argument("--world", type=Path, default=Path("data/world"), help="the Mirage World (its instances.jsonl)")
    p.add_argument("--size", type=int, nargs=2, default=(96, 128), metavar=("H", "W"), help="view size")
    p.add_argument("--out", type=Path, required=True, help=out_help)


def _check_study_inputs(args) -> None:
    """A mask given where the GSD checkpoint goes is named as such, before anything loads."""
    from mirage_gsd.io import read_checkpoint

    if args.ckpt_path.is_file() and args.ckpt_path.suffix == ".ckpt":
        record = read_checkpoint(args.ckpt_path, option="--ckpt_path").get("mirage_mask")
        if isinstance(record, dict):
            raise ValueError(f"--ckpt_path: {args.ckpt_path} is a mirage mask, not a GSD checkpoint: give it to --mask "
                             "and the GSD student's checkpoint to --ckpt_path")


def _stage_bars(prefix: str):
    """Rich bars (plain lines in a log) for work in stages, and its ``progress(what, done, total)``."""
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn

    from mirage_gsd.console import progress_bars, stage_progress

    bars = progress_bars(TextColumn("{task.description}"), BarColumn(bar_width=20), MofNCompleteColumn(),
                         TimeElapsedColumn(), prefix=prefix, console=_console(), transient=False)
    return bars, stage_progress(bars)


def _print_lines(lines: list[str]) -> None:
    """A table on the console (stderr, as every message of these commands: stdout stays for data)."""
    console = _console()
    for line in lines:
        console.print(line, markup=False, highlight=False, soft_wrap=True)


def add_mask_study(sub) -> None:
    p = sub.add_parser("mask-study", help="what a mirage mask buys a GSD student on Mirage World, on full and crop "
                                          "views (plain, gated, repaired, oracles)",
                       description="Teacher, plain student, gated student and detect-and-repair (the teacher with a "
                                   "ring-plane fill in the gate), each also on the true paint (oracles), on the world's "
                                   "held-out scenes, full views and crop views: DCS, BG R^2, paint drop, two-sided twin "
                                   "energy change, selectivity, relief, and the mask's quality by view. Writes "
                                   "OUT/mask_study.{json,md,csv,png}.")
    _mask_world_arguments(p, "where mask_study.{json,md,csv,png} go")
    p.add_argument("--limit", type=int, default=None, help="only the first N held-out scenes (a quick look)")
    p.add_argument("--draws", type=int, default=1000, help="bootstrap draws of the 95%% intervals")
    add_threads_argument(p)
    p.set_defaults(handler=_run_mask_study)


def _run_mask_study(args) -> int:
    set_threads(args.threads)
    _check_study_inputs(args)
    from mirage_gsd.experiments.studies.mask_study import run_mask_study, study_lines

    bars, progress = _stage_bars("mask-study:")
    with bars:
        report = run_mask_study(args.ckpt_path, args.mask, args.world, tuple(args.size), args.out, args.draws,
                                args.limit, progress=progress)
    _print_lines(study_lines(report))
    _console().print(f"mask study: {report['scenes']} held-out scenes -> {args.out / 'mask_study.md'} (.json, .csv, .png)")
    return 0


def add_mask_gate(sub) -> None:
    p = sub.add_parser("mask-gate", help="choose a mirage mask's gate for the GSD student it gates, on the world's "
                                         "validation scenes, by what it does on both views",
                       description="Scores every candidate gate (threshold, dilation, blur; soft, hard and "
                                   "region-relative) by what the gated student does on Mirage World's validation scenes, "
                                   "full and crop views: paint drop, two-sided twin energy change, DCS. Keeps the one "
                                   "whose worse view has the highest paint drop - |twin change| among those within the "
                                   "DCS limit, and writes OUT/mirage_mask/ (the mask with that gate; give it to "
                                   "--model.mask or mask-study) and OUT/mask_gate.{json,md,png}.")
    _mask_world_arguments(p, "where mirage_mask/ and mask_gate.{json,md,png} go")
    p.add_argument("--max-dcs", default="flat2x",
                   help="the DCS a gate may reach on the validation instances: 'flat2x' (twice the flat answer's, the "
                        "default), 'teacher' (the teacher's own), a number, or 'none'")
    add_threads_argument(p)
    p.set_defaults(handler=_run_mask_gate)


def _max_dcs(text: str) -> float | str | None:
    from mirage_gsd.experiments.studies.mask_gate import DCS_LIMITS

    if text in DCS_LIMITS:
        return None if text == "none" else text
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"--max-dcs: {text!r} is not {', '.join(map(repr, DCS_LIMITS))} or a number") from None
    if not value > 0:
        raise ValueError(f"--max-dcs: {text!r} must be positive")
    return value


def _run_mask_gate(args) -> int:
    set_threads(args.threads)
    limit = _max_dcs(str(args.max_dcs))
    _check_study_inputs(args)
    from mirage_gsd.experiments.studies.mask_gate import landscape_lines, run_mask_gate

    bars, progress = _stage_bars("mask-gate:")
    with bars:
        report = run_mask_gate(args.ckpt_path, args.mask, args.world, tuple(args.size), args.out, max_dcs=limit,
                               progress=progress)
    _print_lines(landscape_lines(report, top=5))
    _console().print(f"mask gate: chosen on {report['scenes']} validation scenes -> {args.out / 'mirage_mask'}")
    return 0


def add_mask_views(sub) -> None:
    p = sub.add_parser("mask-views", help="mirage-mask designs on both views over several seeds, and the mask to ship",
                       description="For every design and seed of a study file (configs/mask_views.yaml): fit the mask, "
                                   "choose its gate for the student on the validation scenes (mask-gate), study it on "
                                   "the held-out scenes (mask-study). Writes OUT/mask_views.{csv,md,json}; every step "
                                   "is cached, so a rerun resumes. --ship DIR copies the mask the validation rule picks "
                                   "(with mask.json: its commands and figures).")
    p.add_argument("--study", type=Path, default=Path("configs/mask_views.yaml"), help="the study file")
    p.add_argument("--out", type=Path, default=Path("runs/mask_views"), help="where every (design, seed) goes")
    p.add_argument("--jobs", type=int, default=1, help="(design, seed) pipelines run side by side")
    p.add_argument("--ship", type=Path, default=None, help="write the shipped mask there (e.g. mirage_gsd/assets/world_mask)")
    p.add_argument("--record", type=Path, default=None,
                   help="copy the tables and every study's own JSON there (e.g. docs/world_study): the record a "
                        "test checks the table against")
    p.set_defaults(handler=_run_mask_views)


def _run_mask_views(args) -> int:
    from mirage_gsd.experiments.studies.mask_views import MaskViewsOptions, run_mask_views

    return run_mask_views(MaskViewsOptions(args.study, args.out, args.jobs, args.ship, args.record))


#: the order ``--help`` lists them in
COMMANDS = (add_data, add_instances, add_score, add_backbones, add_probe, add_plot, add_export, add_world, add_world_teacher,
            add_world_study, add_mask_study, add_mask_gate, add_mask_views, add_demo)
