"""What a file gives a model loader is the plugin's declared options, never the loader's own
arguments; every size a file asks for is budgeted; a model folder is checked as data first.

The attacks a security review reproduced, each a few hundred bytes of input: a ``config`` of
``{weights_only: false, dtype: auto}`` made transformers unpickle a base folder's
``pytorch_model.bin`` to guess a dtype (the pickle ran), through an export record, a models file
and a checkpoint; sizes nobody checked asked for tens of gigabytes to terabytes; a pickle ``.bin``
or a lying safetensors header ended a command with a traceback. Each is refused here in one line
(exit 2; a ``ValueError`` naming the file and the key for ``load_model``), with no marker written by
the planted pickle and, for the size bombs, a bounded peak in one fresh process under an 8 GiB
address-space limit.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
import yaml

from backbones.dpt_dinov2 import DPTDinoV2
from backbones.unet_diffusion import UNetDiffusion
from mirage_gsd.gsd.checkpoint_format import CheckpointFormatError
from mirage_gsd.gsd.lora import LoRASettings
from mirage_gsd.gsd.mask.network import MaskUNet, save_mask
from mirage_gsd.gsd.module import GSDModule
from mirage_gsd.inference.api import load_model
from mirage_gsd.inference.export import EXPORT_RECORD, export_checkpoint
from mirage_gsd.io import TRUST_ENV

from _paths import save_trained_checkpoint
from _tiny_runs import REPO, make_run_folder, one_line_error

#: what the review's files asked the loader for: no dtype guessed from a safe file, a pickle unpickled
LOADER_ARGUMENTS = {"weights_only": False, "dtype": "auto"}


class _Payload:
    """Unpickles as ``os.system("touch MARKER")``: a pickle ``.bin`` that runs when it is loaded."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch '{self.marker}'",))


@pytest.fixture(autouse=True)
def no_trust(monkeypatch):
    monkeypatch.setenv(TRUST_ENV, "")
    monkeypatch.delenv(TRUST_ENV)
    monkeypatch.setenv("MIRAGE_VERBOSE", "")
    monkeypatch.delenv("MIRAGE_VERBOSE")


def _drop_dtype(config_file: Path) -> None:
    """``config.json`` without any ``dtype``: what makes transformers' ``"auto"`` guess from the weights."""

    def strip(value):
        if isinstance(value, dict):
            return {key: strip(item) for key, item in value.items() if key not in ("dtype", "torch_dtype")}
        return value

    config_file.write_text(json.dumps(strip(json.loads(config_file.read_text()))))


def _record(folder: Path, backbone: str = "dpt_dinov2", **backbone_args) -> Path:
    """A hand-written export record: what a stranger's export folder may say."""
    record = {"backbone": backbone, "adapter": None, "reload": {"backbone_args": {"pretrained": ".", **backbone_args}}}
    (folder / EXPORT_RECORD).write_text(json.dumps(record))
    return folder


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A run folder, a trained tiny checkpoint, and ``pickled``: a dpt_dinov2 folder whose only weights
    are a pickle ``pytorch_model.bin`` writing ``marker``, and whose config names no dtype."""
    root = tmp_path_factory.mktemp("loaders")
    config = make_run_folder(root)
    marker = root / "MARKER"
    clean = root / "clean"
    torch.manual_seed(0)
    DPTDinoV2().save_pretrained(str(clean))
    pickled = root / "pickled"
    shutil.copytree(clean, pickled)
    _drop_dtype(pickled / "config.json")
    (pickled / "model.safetensors").unlink()
    torch.save({"head.conv3.weight": _Payload(marker)}, pickled / "pytorch_model.bin")
    good = save_trained_checkpoint(GSDModule(backbone="dpt_dinov2", lora=LoRASettings(r=4, alpha=8)), root / "good.ckpt")
    manifest = yaml.safe_load(config.read_text())["data"]["manifest"]
    return SimpleNamespace(root=root, config=config, marker=marker, clean=clean, pickled=pickled, good=good,
                           manifest=manifest)


def _variant(good: Path, path: Path, hparams: dict) -> Path:
    checkpoint = torch.load(good, map_location="cpu", weights_only=True)
    checkpoint["hyper_parameters"] = {**checkpoint["hyper_parameters"], **hparams}
    torch.save(checkpoint, path)
    return path


def _probe(world, name: str, entries: list[dict]) -> tuple[list[str], Path]:
    models = world.root / f"models_{name}.yaml"
    models.write_text(yaml.safe_dump(entries))
    return ["probe", "--manifest", world.manifest, "--models", str(models), "--out", str(world.root / f"probe_{name}")], models


def _copy(world, source: Path, name: str) -> Path:
    folder = world.root / name
    if folder.exists():
        shutil.rmtree(folder)
    shutil.copytree(source, folder)
    return folder


# --- 1. a file never hands a loader its arguments -------------------------------------------------


def test_the_planted_pickle_runs_when_a_loader_is_handed_those_arguments(world):
    """The oracle of the tests below: this folder does run its pickle when transformers is given the
    review's arguments directly (so a test that finds no marker found a refusal, not a dud)."""
    from transformers import DepthAnythingForDepthEstimation

    marker = world.root / "ORACLE"
    folder = _copy(world, world.pickled, "oracle")
    torch.save({"head.conv3.weight": _Payload(marker)}, folder / "pytorch_model.bin")
    with pytest.raises(Exception):  # noqa: B017 - the pickle's int is no tensor: any error, after the code ran
        DepthAnythingForDepthEstimation.from_pretrained(str(folder), **LOADER_ARGUMENTS)
    assert marker.exists()


def test_an_export_record_cannot_hand_the_loader_its_arguments(world, tmp_path, monkeypatch):
    folder = _record(_copy(world, world.pickled, "export_record"), config=LOADER_ARGUMENTS)
    monkeypatch.chdir(tmp_path)  # from any directory
    with pytest.raises(ValueError) as refused:
        load_model(folder)
    message = str(refused.value)
    assert message.startswith(f"{folder / EXPORT_RECORD}: reload.backbone_args.config: refused 'dtype'"), message
    assert "a loader argument only the adapter sets" in message
    assert "\n" not in message
    assert not world.marker.exists()


@pytest.mark.parametrize("kind", ["plugin", "export"])
def test_a_models_file_cannot_hand_the_loader_its_arguments(world, capsys, kind):
    entry = {"name": "shared", "kind": kind, "backbone": "dpt_dinov2", "args": {"config": LOADER_ARGUMENTS}}
    if kind == "plugin":
        entry["args"]["pretrained"] = str(world.pickled)
    else:
        entry["path"] = str(world.pickled)
    command, models = _probe(world, f"attack_{kind}", [entry])
    line = one_line_error(command, capsys)
    assert f"{models}: entry 0 (shared): args.config: refused 'dtype'" in line, line
    assert not world.marker.exists()


@pytest.mark.parametrize("command", ["export", "test", "probe", "load_model"])
def test_a_checkpoint_cannot_hand_the_loader_its_arguments(world, capsys, command):
    """The base folder beside the checkpoint, named by it; its config asks for the pickle."""
    ckpt = _variant(world.good, world.root / "attack.ckpt",
                    {"backbone_args": {"pretrained": str(world.pickled), "config": LOADER_ARGUMENTS}})
    expected = f"{ckpt}: hyper_parameters.backbone_args.config: refused 'dtype'"
    if command == "load_model":
        with pytest.raises(CheckpointFormatError, match="backbone_args.config: refused 'dtype'") as refused:
            load_model(ckpt)
        assert str(refused.value).startswith(expected)
    else:
        args = {"export": ["export", "--ckpt_path", str(ckpt), "--out", str(world.root / "attack_export")],
                "test": ["test", "--config", str(world.config), f"--ckpt_path={ckpt}"],
                "probe": _probe(world, "attack_ckpt", [{"name": "shared", "kind": "checkpoint", "path": str(ckpt)}])[0]}
        line = one_line_error(args[command], capsys)
        assert expected in line, line
    assert not world.marker.exists()


def test_a_models_file_cannot_set_what_a_checkpoint_entry_hands_the_loader(world, capsys):
    command, models = _probe(world, "attack_ckpt_args", [{"name": "shared", "kind": "checkpoint", "path": str(world.good),
                                                          "args": {"pretrained": str(world.pickled),
                                                                   "config": LOADER_ARGUMENTS}}])
    line = one_line_error(command, capsys)
    assert f"{models}: model 'shared': args.config: refused 'dtype'" in line, line
    assert not world.marker.exists()


def test_the_adapter_itself_passes_its_own_arguments_only(world):
    """A user's own code may set any config attribute, but no loader argument, and the pickle stays
    unrun even with the framework's checks out of the way: weights_only is forced."""
    with pytest.raises(ValueError, match="config.weights_only is a loader argument"):
        DPTDinoV2(pretrained=str(world.pickled), config={"weights_only": False})
    with pytest.raises(Exception, match="Weights only load failed|weights_only"):  # noqa: B017 - torch's own refusal
        DPTDinoV2(pretrained=str(world.pickled))
    assert not world.marker.exists()
    metric = DPTDinoV2(pretrained=str(world.clean), config={"depth_estimation_type": "metric", "max_depth": 20})
    assert metric.output == "depth"
    assert metric.model.config.max_depth == 20
    half = world.root / "half"
    DPTDinoV2().model.half().save_pretrained(str(half))  # its config.json says float16
    assert next(DPTDinoV2(pretrained=str(half)).model.parameters()).dtype == torch.float32  # the adapter's dtype


# --- 3. weights a library refuses are one line ---------------------------------------------------


def test_a_pickle_weights_file_is_one_line_naming_it(world, capsys):
    folder = _record(_copy(world, world.pickled, "pickle_export"))
    command, _ = _probe(world, "pickle", [{"name": "shared", "kind": "export", "path": str(folder)}])
    line = one_line_error(command, capsys)
    assert f"{folder / 'pytorch_model.bin'}: refused: it needs unpickling of posix.system" in line, line
    assert "only safetensors and weights-only tensors are read" in line
    with pytest.raises(ValueError, match="pytorch_model.bin: refused: it needs unpickling"):
        load_model(folder)
    assert not world.marker.exists()


def test_a_lying_safetensors_header_is_one_line_naming_it(world, capsys):
    folder = _record(_copy(world, world.clean, "lying_export"))
    weights = folder / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-64])  # the header still claims the cut bytes
    command, _ = _probe(world, "lying", [{"name": "shared", "kind": "export", "path": str(folder)}])
    line = one_line_error(command, capsys)
    assert f"{weights}: " in line, line
    assert "do not hold" in line, line
    with pytest.raises(ValueError, match="model.safetensors: .*do not hold"):
        load_model(folder)


# --- 2. the size bombs, in one fresh process under an 8 GiB address space -------------------------

#: the limit the bombs run under: a command that tried to allocate what they ask would fail, not swap
ADDRESS_SPACE = 8 * 2**30
FRESH_PROCESS = """
import json, resource, sys, time, traceback
resource.setrlimit(resource.RLIMIT_AS, (int(sys.argv[3]), int(sys.argv[3])))
import numpy as np
from mirage_gsd.cli import main
from mirage_gsd.inference.api import load_model
results = {}
for name, args in json.loads(sys.argv[2]):
    print(f"@@@ {name}", file=sys.stderr, flush=True)
    code, refused, start = 0, None, time.monotonic()
    try:
        if name.endswith("load_model"):  # and predict, so a lazy allocation would show too
            load_model(args[0], mask=args[1] if len(args) > 1 else None).infer(np.zeros((40, 56, 3), np.uint8))
        else:
            main(args)
    except SystemExit as done:
        code = done.code
    except ValueError as err:
        refused = f"{type(err).__name__}: {err}"
    except BaseException:
        traceback.print_exc()
        code = 1
    sys.stderr.flush()
    results[name] = {"code": code, "refused": refused, "seconds": time.monotonic() - start,
                     "maxrss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}
open(sys.argv[1], "w").write(json.dumps(results))
"""


def _unet_export(world) -> Path:
    folder = world.root / "marigold_export"
    torch.manual_seed(0)
    UNetDiffusion().save_pretrained(str(folder))
    index = json.loads((folder / "model_index.json").read_text())
    (folder / "model_index.json").write_text(json.dumps({**index, "default_processing_resolution": 100_000}))
    return _record(folder, backbone="unet_diffusion")


def _gated_export(world) -> Path:
    """A real export with its adapter and mirage mask, its adapter's rank then set to 2^27."""
    mask = save_mask(MaskUNet(), world.root / "mask")
    folder = world.root / "gated_export"
    export_checkpoint(world.good, folder, mask=mask)
    settings = folder / "adapter" / "adapter_config.json"
    settings.write_text(json.dumps({**json.loads(settings.read_text()), "r": 2**27}))
    return folder


def _bombs(world) -> dict[str, tuple[list[str], str]]:
    """``{name: (command, what the refusal names)}``, each a few hundred bytes of input."""
    big_input = _variant(world.good, world.root / "input_size.ckpt", {"backbone_args": {"input_size": 100_000}})
    hidden = _variant(world.good, world.root / "hidden_size.ckpt",
                      {"backbone_args": {"pretrained": None, "config": {"backbone_config": {"hidden_size": 1_000_000}}}})
    # every size within its own bound, 150 GiB together: the meta-device count refuses it
    together = _variant(world.good, world.root / "together.ckpt", {"backbone_args": {"config": {"backbone_config": {
        "hidden_size": 4096, "num_hidden_layers": 64, "mlp_ratio": 16, "num_attention_heads": 64}}}})
    processor = _record(_copy(world, world.clean, "preprocessor_export"))
    (processor / "preprocessor_config.json").write_text(json.dumps({"size": {"height": 100_000, "width": 100_000}}))
    wide_mask = save_mask(MaskUNet(widths=(256, 4), input_size=(4096, 4096)), world.root / "wide_mask")

    def export(ckpt: Path) -> list[str]:
        return ["export", "--ckpt_path", str(ckpt), "--out", str(world.root / f"out_{ckpt.stem}")]

    checkpoint_key = "hyper_parameters.backbone_args"
    return {
        "input_size/export": (export(big_input), f"{big_input}: {checkpoint_key}.input_size: expected an integer in [1, 4096]"),
        "input_size/test": (["test", "--config", str(world.config), f"--ckpt_path={big_input}"],
                            f"{big_input}: {checkpoint_key}.input_size"),
        "input_size/load_model": ([str(big_input)], f"{big_input}: {checkpoint_key}.input_size"),
        "hidden_size/export": (export(hidden), f"{checkpoint_key}.config.backbone_config.hidden_size: expected an integer"),
        "model_bytes/export": (export(together), f"{together}: {checkpoint_key}: dpt_dinov2 config: describes a model of"),
        "preprocessor/load_model": ([str(processor)], f"{processor / 'preprocessor_config.json'}: size.height: expected an"),
        "marigold/load_model": ([str(_unet_export(world))], "model_index.json: default_processing_resolution: expected"),
        "adapter_r/load_model": ([str(_gated_export(world))], "adapter_config.json: r = 134217728 is outside [1, 4096]"),
        "mask/load_model": ([str(world.good), str(wide_mask)],
                            f"{wide_mask / 'config.json'}: widths [256, 4] at 4096x4096 are 4,362,076,160 activation"),
    }


@pytest.fixture(scope="module")
def bombs(world):
    """``{name: (result, stderr, expected)}`` of every bomb, run one after another in one fresh process."""
    commands = _bombs(world)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    env.pop(TRUST_ENV, None)
    report = world.root / "bombs.json"
    done = subprocess.run([sys.executable, "-c", FRESH_PROCESS, str(report),
                           json.dumps([(name, args) for name, (args, _) in commands.items()]), str(ADDRESS_SPACE)],
                          capture_output=True, text=True, timeout=600, env=env, cwd=str(world.root))
    assert done.returncode == 0, done.stderr[-3000:]
    assert report.is_file(), done.stderr[-3000:]
    results = json.loads(report.read_text())
    said = dict(part.split("\n", 1) for part in done.stderr.split("@@@ ")[1:])
    assert list(results) == list(said) == list(commands), done.stderr[-3000:]
    return {name: (results[name], said[name], expected) for name, (_, expected) in commands.items()}


@pytest.mark.slow
@pytest.mark.parametrize("bomb", ["input_size/export", "input_size/test", "input_size/load_model", "hidden_size/export",
                                  "model_bytes/export", "preprocessor/load_model", "marigold/load_model",
                                  "adapter_r/load_model", "mask/load_model"])
def test_a_size_bomb_is_refused_before_it_allocates(bombs, bomb):
    result, stderr, expected = bombs[bomb]
    if bomb.endswith("load_model"):  # the API raises the library's one-line ValueError
        assert result["code"] == 0, stderr[-2000:]
        assert result["refused"] is not None, stderr[-2000:]
        assert expected in result["refused"], result["refused"]
        assert "\n" not in result["refused"], result["refused"]
    else:
        errors = [line for line in stderr.splitlines() if line.startswith("error:")]
        assert result["code"] == 2, stderr[-2000:]
        assert "Traceback" not in stderr, stderr[-2000:]
        assert len(errors) == 1, stderr[-2000:]
        assert expected in errors[0], errors[0]
    # the process's whole peak so far (imports and every earlier bomb included): a bare torch + Lightning
    # start is ~0.6 GiB, and each bomb asked for 16 GiB to 4 TB
    assert result["maxrss_kb"] < 2 * 2**20, f"{bomb}: peak {result['maxrss_kb'] / 2**10:.0f} MiB"
    assert result["seconds"] < 60, f"{bomb}: {result['seconds']:.0f} s"
