"""``python -m mirage_gsd``: the dispatcher, the top-level flags and the one-line error rule.

``fit``, ``validate``, ``test`` and ``predict`` go to the LightningCLI
(:mod:`mirage_gsd.experiments.lightning.cli`: configs, ``class_path`` injection, ``--trainer.*``);
the other commands are registered in :mod:`mirage_gsd.cli.commands`. Nothing here imports torch,
so ``python -m mirage_gsd --help`` starts fast. Ctrl-C and SIGTERM end every command with exit
status 130 / 143 and one line saying what stopped and how to go on (:mod:`mirage_gsd.interrupts`).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys

from mirage_gsd import interrupts
from mirage_gsd.cli.commands import COMMANDS

LIGHTNING_COMMANDS = {
    "fit": "train the LoRA student with Grounded Self-Distillation (LightningCLI)",
    "validate": "run the validation loop: DCS/CCS/BG R^2 for student and teacher (LightningCLI)",
    "test": "run the test loop and write Table 1 (student vs teacher) as JSON (LightningCLI)",
    "predict": "write depth maps, previews and second-order maps for a photo, a folder or a glob (LightningCLI)",
}


# --- dispatch --------------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    """argparse with a user error as one line (the closest valid option named), never the usage
    dump; abbreviations are not expanded."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def _options(self) -> list[str]:
        found = [o for a in self._actions for o in a.option_strings if o.startswith("--")]
        for action in self._actions:
            for parser in getattr(action, "_name_parser_map", {}).values():
                found += [o for a in parser._actions for o in a.option_strings if o.startswith("--")]
        return found

    def parse_known_args(self, args=None, namespace=None):
        # kept for error(): a misspelt flag also leaves its required twin missing, and argparse then
        # reports only "required: --manifest", never the "--manifst" that caused it
        self._given = list(sys.argv[1:] if args is None else args)
        return super().parse_known_args(args, namespace)

    def error(self, message: str):
        import difflib
        import re

        options = self._options()
        unknown = re.search(r"unrecognized arguments: (--[\w.\-]+)", message)
        flag = unknown.group(1).split("=")[0] if unknown else None
        if flag is None and "required" in message:
            strays = [t.split("=")[0] for t in getattr(self, "_given", []) if t.startswith("--") and t.split("=")[0] not in options]
            if strays:
                flag = strays[0]
                message = f"{message} ({flag} is not an option)"
        close = difflib.get_close_matches(flag, options, n=1, cutoff=0.75) if flag else []
        hint = f" (did you mean {close[0]}?)" if close else ""
        raise ValueError(f"{self.prog}: {message}{hint}; {self.prog} --help lists the options")



def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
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
    parser.add_argument("--max-image-pixels", metavar="N", type=int,
                        help="the pixel budget (width x height) of every image read, checked from its header "
                             "before decoding; default 50000000 (sets MIRAGE_MAX_IMAGE_PIXELS)")
    sub = parser.add_subparsers(dest="command", metavar="<command>")
    for name, help_text in LIGHTNING_COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    for add in COMMANDS:
        add(sub)
    parser.commands = tuple(sub.choices)
    return parser


#: top-level flags (before the command) and the environment variable each sets
GLOBAL_FLAGS = {"--verbose": "MIRAGE_VERBOSE", "--trust-checkpoint": "MIRAGE_TRUST_CHECKPOINT"}


#: top-level flags that take a value (``--flag N`` or ``--flag=N``) and the variable each sets
GLOBAL_VALUE_FLAGS = {"--max-image-pixels": "MIRAGE_MAX_IMAGE_PIXELS"}


def _take_global_flags(argv: list[str]) -> list[str]:
    """Strip the top-level flags (before the command) and publish them to every module and to
    DDP child processes and data-loader workers through the environment."""
    while argv:
        flag, equals, value = argv[0].partition("=")
        if argv[0] in GLOBAL_FLAGS:
            os.environ[GLOBAL_FLAGS[argv[0]]] = "1"
            argv = argv[1:]
        elif flag in GLOBAL_VALUE_FLAGS:
            if not equals:
                if len(argv) < 2:
                    raise ValueError(f"python -m mirage_gsd: {flag} needs a value ({flag} N)")
                value, argv = argv[1], argv[1:]
            os.environ[GLOBAL_VALUE_FLAGS[flag]] = value
            argv = argv[1:]
        else:
            return argv
    return argv


def _check_global_values() -> None:
    """A pixel budget that is no number fails here, in one line, not inside every image read."""
    if os.environ.get("MIRAGE_MAX_IMAGE_PIXELS", "").strip():
        from mirage_gsd.io import pixel_budget

        pixel_budget()


#: what a user's input (a file, a folder, an option) raises: shown as one line, exit 2
USER_ERRORS = (ValueError, OSError, KeyError)
USER_ERROR_EXIT = 2


def _verbose() -> bool:
    from mirage_gsd.console import verbose

    return verbose()


def _one_line(error: BaseException) -> str:
    # a KeyError's str() is the repr of its message; the code here raises KeyError with a sentence
    text = error.args[0] if isinstance(error, KeyError) and error.args else str(error)
    if isinstance(error, OSError) and error.filename and str(error.filename) not in text:
        text = f"{error.filename}: {error.strerror or text}"
    return " ".join(str(text).split()) or type(error).__name__


def _unknown_command(argv: list[str]) -> str | None:
    """The one line for a misspelt command (``fti``), ``None`` when ``argv`` names a command or none."""
    import difflib

    if not argv or argv[0].startswith("-") or argv[0] in LIGHTNING_COMMANDS:
        return None
    known = build_parser().commands
    if argv[0] in known:
        return None
    close = difflib.get_close_matches(argv[0], known, n=1, cutoff=0.6)
    hint = f"did you mean {close[0]}?" if close else "python -m mirage_gsd --help lists the commands"
    return f"error: unknown command {argv[0]!r} ({hint})"


def _run(argv: list[str]) -> int:
    if argv and argv[0] in LIGHTNING_COMMANDS:
        from mirage_gsd.experiments.lightning.cli import run_lightning_cli

        run_lightning_cli(argv)
        return 0
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return args.handler(args)


#: what running an interrupted command again keeps (the others start over), in the one line
RERUN_KEEPS = {
    "demo": "the same command resumes it (world, manifest, teacher and an interrupted fit are kept)",
    "world-study": "the same command resumes it (finished variants are cached; an interrupted one is fitted again)",
    "probe": "the same command resumes it (the predictions cached under --out are kept)",
    "data": "the same command resumes it (the files already copied are kept)",
    "world": "it wrote no world.json, so nothing takes the folder for a world; the same command renders it again",
}


def _stopped_line(stop: interrupts.Interrupted, name: str, given: list[str]) -> str:
    """The one line of an interrupted command ``name`` run as ``given``: what stopped, what it saved,
    and the command that goes on."""
    import shlex

    again = shlex.join(["python", "-m", "mirage_gsd", *given])
    head = f"interrupted by {stop.signal_name}: {name} stopped"
    if stop.checkpoint is not None and name == "fit":
        resume = shlex.join(["python", "-m", "mirage_gsd", *_without_ckpt_path(given), "--ckpt_path", stop.checkpoint])
        return f"{head} after step {stop.step}, its state saved in {stop.checkpoint}; resume with: {resume}"
    if stop.checkpoint is not None:  # the demo's fit, resumed by the demo itself
        head += f" (its fit after step {stop.step}, the state saved in {stop.checkpoint})"
    elif name == "fit":
        head += " before its first training step (nothing to resume)"
    keeps = RERUN_KEEPS.get(name, "its outputs are missing or incomplete; run it again")
    return f"{head}; {keeps}: {again}"


def _without_ckpt_path(argv: list[str]) -> list[str]:
    """``argv`` without its ``--ckpt_path X`` / ``--ckpt_path=X`` (the resume line gives its own)."""
    kept, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg == "--ckpt_path":
            skip = True
        elif not arg.startswith("--ckpt_path="):
            kept.append(arg)
    return kept


def _is_ddp_child() -> bool:
    # a rank Lightning launched: rank zero says what stopped, once
    return os.environ.get("LOCAL_RANK", "0") != "0"


#: the commands that run model steps in a loop, where freed memory is kept for the next step; the rest
#: (predict of a huge photo, score, probe, ...) hand it back, so their peak is what they hold
STEP_COMMANDS = ("fit", "validate", "test", "demo", "world-teacher", "world-study", "mask-gate", "mask-study",
                 "mask-views")


def main(argv: list[str] | None = None) -> None:
    """Run one command; a user error ends it with one line on stderr and exit 2, Ctrl-C / SIGTERM
    with one line and 130 / 143 (``--verbose``: the full traceback too)."""
    from mirage_gsd.console import install_noise_filters
    from mirage_gsd.threads import keep_freed_memory

    given = list(sys.argv[1:] if argv is None else argv)
    try:
        argv = _take_global_flags(list(given))
    except ValueError as error:
        print(f"error: {_one_line(error)}", file=sys.stderr)
        sys.exit(USER_ERROR_EXIT)
    unknown = _unknown_command(argv)
    if unknown is not None:
        print(unknown, file=sys.stderr)
        sys.exit(USER_ERROR_EXIT)
    install_noise_filters()  # known third-party tips, banners and bars off unless --verbose
    if argv and argv[0] in STEP_COMMANDS:
        keep_freed_memory()  # a step's activations reuse the last step's memory instead of faulting fresh pages in
    with interrupts.handled():
        try:
            _check_global_values()
            code = _run(argv)
            interrupts.raise_pending()  # a signal held to the very end: the command still did not finish
        except BaseException as error:
            # whatever ends a stopping command (Lightning's own SIGTERM exit, an error on the way out) is the stop
            stop = interrupts.received()
            if stop is None and isinstance(error, KeyboardInterrupt):
                stop = error if isinstance(error, interrupts.Interrupted) else interrupts.Interrupted(signal.SIGINT)
            if stop is None:
                if isinstance(error, USER_ERRORS) and not _verbose():
                    print(f"error: {_one_line(error)} (--verbose shows the traceback)", file=sys.stderr)
                    sys.exit(USER_ERROR_EXIT)
                raise
            if _verbose():
                import traceback

                traceback.print_exception(error)
            if not _is_ddp_child():
                print(_stopped_line(stop, argv[0] if argv else "python -m mirage_gsd", given), file=sys.stderr, flush=True)
            sys.exit(stop.exit_code)
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    main()
