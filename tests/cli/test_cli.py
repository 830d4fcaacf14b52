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
