"""``--ckpt_path`` against the config: output folders and evaluation options are the config's, what
the trained tensors depend on comes from the checkpoint, and a conflict there is refused in one line."""

from __future__ import annotations

import pytest
import torch

from mirage_gsd.cli import main

from _paths import run_cli
from _tiny_runs import make_run_folder


@pytest.fixture(scope="module")
def gate16(tmp_path_factory):
    """A checkpoint trained with a non-default loss shape (gate_hidden 16) and LoRA r 4."""
    root = tmp_path_factory.mktemp("precedence")
    config = make_run_folder(root)
    run_cli(["fit", "--config", str(config), "--trainer.fast_dev_run=true",
             "--model.loss=mirage_gsd.gsd.losses.GSDLoss", "--model.loss.gate_hidden=16"])
    return root, config, root / "runs" / "checkpoints" / "final.ckpt"


def _refused(args: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as stop:
        main(args)
    assert stop.value.code == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, errors
    return errors[0]


def test_the_loss_settings_travel_in_the_checkpoint(gate16):
    _, _, checkpoint = gate16
    saved = torch.load(checkpoint, map_location="cpu", weights_only=True)
    assert saved["hyper_parameters"]["loss"]["init_args"]["gate_hidden"] == 16
    assert saved["state_dict"]["loss.gate.net.0.weight"].shape[0] == 16


def test_default_config_tests_a_non_default_loss_and_writes_to_the_given_folder(gate16):
    root, config, checkpoint = gate16
    results = root / "elsewhere" / "results"
    run_cli(["test", "--config", str(config), "--ckpt_path", str(checkpoint), f"--model.results_dir={results}"])
    assert (results / "mirage_test.json").is_file()


def test_a_conflicting_lora_rank_is_refused_naming_both_values(gate16, capsys):
    root, config, checkpoint = gate16
    line = _refused(["test", "--config", str(config), "--ckpt_path", str(checkpoint), "--model.lora.r=8"], capsys)
    assert "model.lora.r" in line
    assert str(checkpoint) in line
    assert "with 4" in line
    assert "asks for 8" in line


def test_a_conflicting_loss_shape_is_refused_naming_both_values(gate16, capsys):
    root, config, checkpoint = gate16
    line = _refused(["test", "--config", str(config), "--ckpt_path", str(checkpoint),
                     "--model.loss=mirage_gsd.gsd.losses.GSDLoss", "--model.loss.gate_hidden=8"], capsys)
    assert "model.loss.gate_hidden" in line
    assert "with 16" in line
    assert "asks for 8" in line
