"""Opening a checkpoint never runs its code: every command and the API read checkpoints with
``torch.load(weights_only=True)`` and refuse, in one line and exit 2, a file whose unpickling would
call anything outside the allow-list; ``--trust-checkpoint`` is the explicit opt-in."""

from __future__ import annotations

import os

import pytest
import torch
import yaml

from mirage_gsd.cli import main
from mirage_gsd.gsd.lora import LoRASettings
from mirage_gsd.gsd.module import GSDModule
from mirage_gsd.io import TRUST_ENV, UnsafeCheckpoint, read_checkpoint

from _paths import save_trained_checkpoint
from _tiny_runs import make_run_folder, one_line_error


class _Payload:
    """Unpickles as ``os.system("touch MARKER")``: what a hostile shared adapter would carry."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch '{self.marker}'",))


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("safe")
    config = make_run_folder(root)
    marker = root / "MARKER"
    hostile = root / "evil.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {"backbone": "dpt_dinov2", "note": _Payload(marker)}}, hostile)
    return root, config, hostile, marker


@pytest.fixture(autouse=True)
def no_trust(monkeypatch):
    monkeypatch.setenv(TRUST_ENV, "")  # recorded, so a --trust-checkpoint below is undone after the test
    monkeypatch.delenv(TRUST_ENV)
    monkeypatch.setenv("MIRAGE_VERBOSE", "")
    monkeypatch.delenv("MIRAGE_VERBOSE")


def _commands(root, config, hostile) -> dict[str, list[str]]:
    models = root / "models.yaml"
    models.write_text(yaml.safe_dump([{"name": "shared", "kind": "checkpoint", "path": str(hostile)}]))
    manifest = yaml.safe_load(config.read_text())["data"]["manifest"]
    lightning = ["--config", str(config), f"--ckpt_path={hostile}"]
    return {
        "export": ["export", "--ckpt_path", str(hostile), "--out", str(root / "export")],
        "fit": ["fit", *lightning, "--trainer.fast_dev_run=true"],
        "validate": ["validate", *lightning],
        "test": ["test", *lightning],
        "predict": ["predict", *lightning, f"--data.predict_root={root / 'negatives'}",
                    f"--writer.out={root / 'predictions'}"],
        "probe": ["probe", "--manifest", manifest, "--models", str(models), "--out", str(root / "probe")],
    }


@pytest.mark.parametrize("command", ["export", "fit", "validate", "test", "predict", "probe"])
def test_a_hostile_checkpoint_is_refused_in_one_line_and_never_runs(folder, capsys, command):
    root, config, hostile, marker = folder
    line = one_line_error(_commands(root, config, hostile)[command], capsys)
    assert not marker.exists(), f"{command} ran the checkpoint's code"
    assert "evil.ckpt" in line, line
    assert "posix.system" in line, line
    assert "--trust-checkpoint" in line, line


def test_the_api_refuses_a_hostile_checkpoint(folder):
    from mirage_gsd.inference.api import load_model

    _, _, hostile, marker = folder
    with pytest.raises(UnsafeCheckpoint, match="evil.ckpt.*posix.system"):
        load_model(hostile)
    assert not marker.exists()


def test_lightning_restore_is_weights_only_too(folder, capsys, monkeypatch):
    """Past the config merge (which reads the file first), Lightning's own restore refuses it."""
    import mirage_gsd.experiments.lightning.cli as lightning_cli

    root, config, hostile, marker = folder
    monkeypatch.setattr(lightning_cli, "read_checkpoint", lambda *args, **kwargs: {"state_dict": {}})
    line = one_line_error(["test", "--config", str(config), f"--ckpt_path={hostile}"], capsys)
    assert not marker.exists()
    assert "ckpt_path" in line, line
    assert "evil.ckpt" in line, line
    assert "posix.system" in line, line


def test_trust_checkpoint_is_the_opt_in(folder, capsys, tmp_path):
    """The flag reaches the unpickler: this file's payload runs (a marker of its own here)."""
    root, _, _, _ = folder
    marker = tmp_path / "TRUSTED"
    own = tmp_path / "own.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {"note": _Payload(marker)}}, own)
    with pytest.raises(SystemExit):
        main(["--trust-checkpoint", "export", "--ckpt_path", str(own), "--out", str(tmp_path / "export")])
    assert marker.exists()
    assert os.environ[TRUST_ENV] == "1"


def test_todays_checkpoints_load_weights_only(tmp_path):
    """A module built from Python with a LoRASettings dataclass stores plain hyper-parameters; a
    checkpoint an older version wrote with the dataclass inside loads through the allow-list."""
    module = GSDModule(backbone="dpt_dinov2", lora=LoRASettings(r=4, alpha=8))
    ckpt = save_trained_checkpoint(module, tmp_path / "today.ckpt")
    hparams = torch.load(ckpt, map_location="cpu", weights_only=True)["hyper_parameters"]
    assert hparams["lora"] == {**vars(LoRASettings(r=4, alpha=8))}
    older = tmp_path / "older.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {"lora": LoRASettings(r=8)}}, older)
    assert read_checkpoint(older)["hyper_parameters"]["lora"] == LoRASettings(r=8)
    from mirage_gsd.inference.api import load_model

    assert load_model(ckpt).output == module.student.output


def test_the_weights_a_fork_launcher_hands_back_are_read_as_data_even_when_trusted(tmp_path, monkeypatch):
    """``ddp_fork`` / ``ddp_spawn`` rank 0 writes its final weights to ``.temp.ckpt`` for the launching
    process: a bare state dict, read through the checked IO without a Lightning wrapper, never unpickled."""
    from mirage_gsd.experiments.lightning.restore import LAUNCHER_WEIGHTS, CheckedCheckpointIO

    weights = {"student.layer.weight": torch.arange(6.0).reshape(2, 3), "teacher.bias": torch.ones(2)}
    good = tmp_path / "good" / LAUNCHER_WEIGHTS
    good.parent.mkdir()
    torch.save(weights, good)
    loaded = CheckedCheckpointIO().load_checkpoint(good)
    assert loaded.keys() == weights.keys()
    assert all(torch.equal(loaded[k], weights[k]) for k in weights)

    marker = tmp_path / "MARKER"
    hostile = tmp_path / "hostile" / LAUNCHER_WEIGHTS
    hostile.parent.mkdir()
    torch.save({"student.layer.weight": torch.ones(1), "note": _Payload(marker)}, hostile)
    monkeypatch.setenv(TRUST_ENV, "1")  # the user's trust is for their own files, not this hand-off
    with pytest.raises(UnsafeCheckpoint, match="posix.system"):
        CheckedCheckpointIO().load_checkpoint(hostile)
    assert not marker.exists()

    not_tensors = tmp_path / "odd" / LAUNCHER_WEIGHTS
    not_tensors.parent.mkdir()
    torch.save({"student.layer.weight": [1.0, 2.0]}, not_tensors)
    with pytest.raises(ValueError, match=r"odd/\.temp\.ckpt: state_dict\['student.layer.weight'\] is a list"):
        CheckedCheckpointIO().load_checkpoint(not_tensors)
