"""A user's mistake (a missing or unreadable file, an unwritable folder, a typo in a nested option,
a garbage checkpoint) ends the command with one line naming the file or option and exit 2; the
traceback comes back with ``--verbose``."""

from __future__ import annotations

import pytest
import yaml

from mirage_gsd.cli import main

from _tiny_runs import make_run_folder, one_line_error

FIT = ["--trainer.fast_dev_run=true"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("errors")
    config = make_run_folder(root)
    (root / "empty").mkdir()
    (root / "in_the_way").write_text("a file where a folder should be")
    (root / "garbage.ckpt").write_bytes(b"\x80\x02 this is no checkpoint" * 20)
    (root / "text.ckpt").write_text("not a checkpoint either\n")
    from mirage_gsd.scenes.instances import read_manifest, write_manifest

    manifest = yaml.safe_load(config.read_text())["data"]["manifest"]
    records = read_manifest(manifest)
    records[0]["annotation"] = "/dev/zero"  # read whole, it never ended
    write_manifest(records, root / "escape.jsonl")
    return root, config


CASES = {
    "missing manifest": (["fit", "--data.manifest={root}/nope.jsonl", *FIT], ["nope.jsonl", "not found"]),
    "manifest path outside its root": (["fit", "--data.manifest={root}/escape.jsonl", *FIT],
                                       ["escape.jsonl:1: annotation: '/dev/zero'", "outside the data root"]),
    "empty negatives": (["fit", "--data.negatives=[{root}/empty]", *FIT], ["empty", "no image found"]),
    "missing negatives": (["fit", "--data.negatives=[{root}/absent]", *FIT], ["absent", "not a folder"]),
    "unwritable run folder": (["fit", "--trainer.default_root_dir={root}/in_the_way/run", *FIT],
                              ["trainer.default_root_dir", "in_the_way"]),
    "unwritable results folder": (["test", "--model.results_dir={root}/in_the_way/results"],
                                  ["model.results_dir", "in_the_way"]),
    "typo in model.lora": (["fit", "--model.lora.rank=4", *FIT], ["model.lora", "'rank'"]),
    "typo in model.backbone_args": (["fit", "--model.backbone_args.inputsize=56", *FIT],
                                    ["model.backbone_args", "'inputsize'"]),
    "garbage checkpoint to test": (["test", "--ckpt_path={root}/garbage.ckpt"], ["garbage.ckpt", "not a readable checkpoint"]),
    "text checkpoint to predict": (["predict", "--ckpt_path={root}/text.ckpt", "--data.predict_root={root}/negatives",
                                    "--writer.out={root}/predictions"], ["text.ckpt", "not a readable checkpoint"]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_lightning_commands_fail_in_one_line(folder, capsys, case):
    root, config = folder
    args, expected = CASES[case]
    args = [args[0], "--config", str(config), *(a.format(root=root) for a in args[1:])]
    line = one_line_error(args, capsys)
    for text in expected:
        assert text in line, (case, line)


@pytest.mark.parametrize("name", ["garbage.ckpt", "text.ckpt"])
def test_export_and_probe_name_a_garbage_checkpoint(folder, capsys, name):
    root, config = folder
    line = one_line_error(["export", "--ckpt", str(root / name), "--out", str(root / "export")], capsys)
    assert name in line
    assert "checkpoint" in line
    models = root / "models.yaml"
    models.write_text(yaml.safe_dump([{"name": "student", "kind": "checkpoint", "path": str(root / name)}]))
    manifest = yaml.safe_load(config.read_text())["data"]["manifest"]
    with pytest.raises(SystemExit) as stop:
        main(["probe", "--manifest", manifest, "--models", str(models), "--out", str(root / f"probe_{name}")])
    assert stop.value.code == 2
    # probe prints its own error through rich, which wraps at the console width: compare unwrapped
    err = " ".join(capsys.readouterr().err.split())
    assert "Traceback" not in err
    assert f"{name}: not a readable checkpoint" in err


def test_verbose_shows_the_traceback(folder, monkeypatch):
    root, config = folder
    monkeypatch.setenv("MIRAGE_VERBOSE", "")  # recorded, so the "1" that --verbose sets is undone after the test
    monkeypatch.delenv("MIRAGE_VERBOSE")
    with pytest.raises(ValueError, match="model.lora"):
        main(["--verbose", "fit", "--config", str(config), "--model.lora.rank=4", *FIT])
    import os

    assert os.environ["MIRAGE_VERBOSE"] == "1"


@pytest.mark.parametrize("argv", [["--max-image-pixels", "lots"], ["--max-image-pixels=0"], ["--max-image-pixels"]],
                         ids=["not-a-number", "zero", "no-value"])
def test_a_bad_pixel_budget_is_one_line(argv, monkeypatch, capsys):
    from mirage_gsd.io import PIXEL_BUDGET_ENV

    monkeypatch.setenv(PIXEL_BUDGET_ENV, "")  # recorded, so what the flag sets is undone after the test
    line = one_line_error([*argv, "backbones"], capsys)
    assert "--max-image-pixels" in line, line


def test_the_pixel_budget_flag_reaches_every_reader(monkeypatch, capsys):
    from mirage_gsd.io import PIXEL_BUDGET_ENV, pixel_budget

    monkeypatch.setenv(PIXEL_BUDGET_ENV, "")
    monkeypatch.setenv("MIRAGE_VERBOSE", "")  # recorded: the --verbose below is undone after the test
    for argv in (["--max-image-pixels", "60000000"], ["--max-image-pixels=60000000"]):
        with pytest.raises(SystemExit) as stop:
            main([*argv, "--verbose", "backbones"])
        assert stop.value.code in (0, None)
        assert pixel_budget() == 60_000_000  # the environment carries it to workers and DDP ranks too
        monkeypatch.setenv(PIXEL_BUDGET_ENV, "")
