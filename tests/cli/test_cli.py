import pytest

from mirage_gsd.cli import main
from mirage_gsd.cli.main import build_parser

COMMANDS = {"fit", "validate", "test", "predict", "instances", "score", "probe", "plot", "export", "world",
            "world-teacher", "world-study", "mask-study", "mask-gate", "mask-views", "demo", "backbones", "data"}


def test_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    missing = [c for c in COMMANDS if f"    {c}" not in text]
    assert not missing, missing
    assert set(build_parser()._subparsers._group_actions[0].choices) == COMMANDS


def test_backbones_lists_the_built_in_plugins(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["backbones"])
    assert exit_.value.code == 0
    lines = capsys.readouterr().out.splitlines()
    names = {line.split()[0] for line in lines[:-1]}
    assert {"dpt_dinov2", "zoedepth", "unet_diffusion"} <= names


def test_top_level_help_does_not_import_torch():
    """`python -m mirage_gsd --help` lists every command without loading torch or Lightning."""
    import subprocess
    import sys

    code = ("import sys\nfrom mirage_gsd.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in ('torch', 'lightning', 'transformers') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "world-study" in done.stdout
    assert "export" in done.stdout
    assert done.stdout.strip().splitlines()[-1] == "[]", done.stdout[-500:]


@pytest.mark.parametrize(("command", "kept"), [("backbones", False), ("fit", True)])
def test_freed_memory_is_kept_only_for_commands_that_loop_over_steps(command, kept, monkeypatch):
    """A step loop keeps freed memory for its next step; a one-shot command (a huge photo's predict)
    hands it back, so its peak is what it holds."""
    import importlib

    import mirage_gsd.threads as threads

    cli_main = importlib.import_module("mirage_gsd.cli.main")  # the module: the package's `main` is the function

    calls = []
    monkeypatch.setattr(threads, "keep_freed_memory", lambda: calls.append("kept"))
    monkeypatch.setattr(cli_main, "_run", lambda argv: 0)
    with pytest.raises(SystemExit):
        main([command])
    assert calls == (["kept"] if kept else [])
    assert "predict" not in cli_main.STEP_COMMANDS
    assert "fit" in cli_main.STEP_COMMANDS
