"""``python -m mirage_gsd``: one CLI for the whole loop.

``fit``, ``validate``, ``test`` and ``predict`` are LightningCLI subcommands (configs, class_path
injection, ``--trainer.*``); the others are tools around the benchmark. Each tool's heavy imports
happen inside its handler so ``--help`` and ``score`` start fast.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from mirage_gsd.threads import add_threads_argument, set_threads

LIGHTNING_COMMANDS = {
    "fit": "train the LoRA student with Grounded Self-Distillation (LightningCLI)",
    "validate": "run the validation loop: DCS/CCS/BG R^2 for student and teacher (LightningCLI)",
    "test": "run the test loop and write Table 1 (student vs teacher) as JSON (LightningCLI)",
    "predict": "write depth maps, previews and second-order maps for a folder of images (LightningCLI)",
}


def _console():
    from rich.console import Console

    return Console(stderr=True)


# --- instances -------------------------------------------------------------------------------


def _add_instances(sub) -> None:
    p = sub.add_parser(
        "instances",
        help="make the benchmark manifest: 4 context-restricted crops per scene + the scene-level split",
        description="Read a folder of 3D-Mirage scenes (LabelMe JSON + images) and write instances.jsonl.",
    )
    p.add_argument("--root", required=True, type=Path, help="folder of <name>.json + <name>.jpg|png")
    p.add_argument("--out", type=Path, default=None, help="manifest path (default: ROOT/instances.jsonl)")
    p.add_argument("--seed", type=int, default=1337, help="split and crop seed (1337 = released protocol)")
    p.add_argument("--crops", type=int, default=4, help="crops per scene")
    p.add_argument("--min-coverage", type=float, default=0.4, help="minimum ROI share of each crop's area")
    p.add_argument("--test-share", type=float, default=0.10, help="share of scenes in the test split")
    p.add_argument("--val-share", type=float, default=0.0, help="share of scenes in the val split (after test)")
    p.set_defaults(handler=_run_instances)


def _run_instances(args) -> int:
    from mirage_gsd.data.instances import instances_main

    return instances_main(args)


# --- score -----------------------------------------------------------------------------------


def _add_score(sub) -> None:
    p = sub.add_parser(
        "score",
        help="score saved predictions (full/<scene>.npy, crop/<id>.npy) against a manifest: DCS, CCS",
        description=(
            "Score a model that is not a plugin from saved predictions. Scores depend on the "
            "prediction resolution (t is a sum over pixels): the JSON records each crop size."
        ),
    )
    p.add_argument("--manifest", required=True, type=Path, help="instances.jsonl")
    p.add_argument("--predictions", required=True, type=Path, help="folder with full/ and crop/ .npy files")
    p.add_argument("--split", default="test", help="train | val | test | all (default: test)")
    p.add_argument("--out", type=Path, default=None, help="write the scores as JSON here")
    add_threads_argument(p)
    p.set_defaults(handler=_run_score)


def _run_score(args) -> int:
    threads = set_threads(args.threads)  # before torch loads, so OpenMP reads its wait policy
    from rich.progress import track
    from rich.table import Table

    from mirage_gsd.data.instances import read_manifest
    from mirage_gsd.scoring import SCORE_KEYS, score_predictions, write_report

    console = _console()
    try:
        console.print(f"threads: {threads}", highlight=False)
        records = read_manifest(args.manifest)
    except (OSError, ValueError) as err:
        console.print(f"[red]error[/red] {err}")
        return 2
    report = score_predictions(
        records,
        args.predictions,
        split=args.split,
        on_skip=lambda _id, reason: console.print(f"[yellow]skipped[/yellow] {_id}: {reason}", highlight=False),
        progress=lambda items: track(items, description="scoring", console=console, transient=True),
    )
    table = Table(title=f"3D-Mirage scores ({args.split}, {report.n} instances, {len(report.skipped)} skipped)")
    from mirage_gsd.console import format_score, score_label

    for key in SCORE_KEYS:  # CCS and its D terms x1e-4, as the paper prints them; --out keeps full precision
        table.add_column(score_label(key, multiline=True), justify="right")
    table.add_row(*(format_score(k, report.scores[k]) for k in SCORE_KEYS))
    from rich.console import Console

    Console().print(table)
    if args.out is not None:
        write_report(report, args.out)
        console.print(f"wrote {args.out}")
    if report.n == 0:
        console.print("[red]error[/red] no valid instance to score")
        return 1
    return 0


def _run_backbones(args) -> int:
    from mirage_gsd.registry import ENTRY_POINT_GROUP, get_backbone_class, list_backbones

    for name in list_backbones():
        cls = get_backbone_class(name)
        print(f"{name:<16} {cls.__module__}.{cls.__qualname__}  (default output: {getattr(cls, 'output', '?')})")
    print(f"add one: an entry point in the '{ENTRY_POINT_GROUP}' group of your own distribution (docs/plugins.md)")
    return 0


# --- Mirage World ----------------------------------------------------------------------------


def _add_world(sub) -> None:
    from mirage_gsd.world.writer import add_world_arguments

    p = sub.add_parser(
        "world",
        help="render Mirage World: painted illusions, real twins, flat controls, negatives, ground truth",
        description="Procedural street scenes where monocular depth hallucinates, in the 3D-Mirage layout.",
    )
    add_world_arguments(p)
    p.set_defaults(handler=_run_world)


def _run_world(args) -> int:
    from mirage_gsd.world.writer import run_world

    run_world(args)
    return 0


def _add_world_teacher(sub) -> None:
    from mirage_gsd.world.teacher import add_world_teacher_arguments

    p = sub.add_parser(
        "world-teacher",
        help="train the small world teacher on real objects only (it then hallucinates on paint)",
        description="Depth-supervised DPT-DINOv2 on Mirage World's negatives and train twins; saves a transformers folder.",
    )
    add_world_teacher_arguments(p)
    p.set_defaults(handler=_run_world_teacher)


def _run_world_teacher(args) -> int:
    from mirage_gsd.world.teacher import run_world_teacher

    summary = run_world_teacher(args)
    _console().print(f"teacher: {summary['pairs']} real-object images, final SSI loss {summary['final_loss']:.3f} -> {args.out}")
    return 0


# --- dispatch --------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m mirage_gsd",
        description="Probe, score and tame 3D hallucinations of monocular depth models.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Run `python -m mirage_gsd <command> --help` for a command's options.",
    )
    parser.add_argument("--verbose", action="store_true",
                        help="show third-party messages and full tracebacks (sets MIRAGE_VERBOSE=1)")
    parser.add_argument("--trust-checkpoint", action="store_true",
                        help="open checkpoints with full unpickling, which can run code in the file: only "
                             "for one you wrote yourself with an older version (sets MIRAGE_TRUST_CHECKPOINT=1)")
    sub = parser.add_subparsers(dest="command", metavar="<command>")
    for name, help_text in LIGHTNING_COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    _add_instances(sub)
    _add_score(sub)
    p = sub.add_parser("backbones", help="list the registered backbone plugins (built-in and entry points)")
    p.set_defaults(handler=_run_backbones)
    from mirage_gsd.probe import add_plot_parser, add_probe_parser

    add_probe_parser(sub)
    add_plot_parser(sub)
    from mirage_gsd.export import add_export_parser

    add_export_parser(sub)
    _add_world(sub)
    _add_world_teacher(sub)
    from mirage_gsd.world.study import add_world_study_parser

    add_world_study_parser(sub)
    from mirage_gsd.demo import add_demo_parser

    add_demo_parser(sub)
    return parser


#: top-level flags (before the command) and the environment variable each sets
GLOBAL_FLAGS = {"--verbose": "MIRAGE_VERBOSE", "--trust-checkpoint": "MIRAGE_TRUST_CHECKPOINT"}


def _take_global_flags(argv: list[str]) -> list[str]:
    """Strip the top-level flags (before the command) and publish them to every module and to
    DDP child processes through the environment."""
    while argv and argv[0] in GLOBAL_FLAGS:
        os.environ[GLOBAL_FLAGS[argv[0]]] = "1"
        argv = argv[1:]
    return argv


#: what a user's input (a file, a folder, an option) raises: shown as one line, exit 2
USER_ERRORS = (ValueError, OSError, KeyError)
USER_ERROR_EXIT = 2


def _verbose() -> bool:
    return os.environ.get("MIRAGE_VERBOSE", "") not in ("", "0")


def _one_line(error: BaseException) -> str:
    # a KeyError's str() is the repr of its message; the code here raises KeyError with a sentence
    text = error.args[0] if isinstance(error, KeyError) and error.args else str(error)
    if isinstance(error, OSError) and error.filename and str(error.filename) not in text:
        text = f"{error.filename}: {error.strerror or text}"
    return " ".join(str(text).split()) or type(error).__name__


def _run(argv: list[str]) -> int:
    if argv and argv[0] in LIGHTNING_COMMANDS:
        from mirage_gsd.lightning_cli import run_lightning_cli

        run_lightning_cli(argv)
        return 0
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return args.handler(args)


def main(argv: list[str] | None = None) -> None:
    """Run one command; a user error ends it with one line on stderr and exit 2 (``--verbose``:
    the full traceback instead)."""
    argv = _take_global_flags(list(sys.argv[1:] if argv is None else argv))
    from mirage_gsd.console import install_noise_filters

    install_noise_filters()  # known third-party tips, banners and bars off unless --verbose
    try:
        code = _run(argv)
    except USER_ERRORS as error:
        if _verbose():
            raise
        print(f"error: {_one_line(error)} (--verbose shows the traceback)", file=sys.stderr)
        sys.exit(USER_ERROR_EXIT)
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    main()
