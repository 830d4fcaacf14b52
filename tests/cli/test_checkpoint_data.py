"""A checkpoint is data: its hyper-parameters never import anything (a ``class_path`` other than the
GSD loss's is refused before any import, even with a module of that name beside the file), its
structure is budgeted before anything walks it (shared-reference bombs, cycles, deep nesting),
its tensors must fit the rebuilt model, and ``MIRAGE_TRUST_CHECKPOINT`` means what it says.
Every refusal is one line and exit 2 for every command that reads checkpoints."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tracemalloc
from pathlib import Path

import pytest
import torch
import yaml

from mirage_gsd.gsd.checkpoint_format import (
    GSD_LOSS_CLASS,
    MODEL_VALUES,
    CheckpointFormatError,
    read_hparams,
)
from mirage_gsd.gsd.lora import LoRASettings
from mirage_gsd.gsd.module import GSDModule
from mirage_gsd.io import TRUST_ENV, UnsafeCheckpoint, check_structure, read_checkpoint, trust_checkpoints

from _paths import save_trained_checkpoint
from _tiny_runs import REPO, make_run_folder, one_line_error

PLANTED = "run_notes"  # the module a hostile bundle plants beside its checkpoint


@pytest.fixture(autouse=True)
def no_trust(monkeypatch):
    monkeypatch.setenv(TRUST_ENV, "")  # recorded, so whatever a test sets is undone after it
    monkeypatch.delenv(TRUST_ENV)
    monkeypatch.setenv("MIRAGE_VERBOSE", "")
    monkeypatch.delenv("MIRAGE_VERBOSE")


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    """A shared run folder: a run config, a valid checkpoint and, beside them, ``run_notes.py``
    whose import writes ``MARKER``."""
    root = tmp_path_factory.mktemp("bundle")
    config = make_run_folder(root)
    good = save_trained_checkpoint(GSDModule(backbone="dpt_dinov2", lora=LoRASettings(r=4, alpha=8)), root / "good.ckpt")
    marker = root / "MARKER"
    (root / f"{PLANTED}.py").write_text(f"open({str(marker)!r}, 'w').close()\nclass GSDLoss:\n    pass\n")
    return root, config, good, marker


def _variant(good: Path, path: Path, hparams=None, state=None) -> Path:
    """``good`` with its hyper-parameters updated by ``hparams`` (or replaced when not a dict) and
    its state dict by ``state``."""
    checkpoint = torch.load(good, map_location="cpu", weights_only=True)
    if hparams is not None:
        checkpoint["hyper_parameters"] = {**checkpoint["hyper_parameters"], **hparams} if isinstance(hparams, dict) else hparams
    if state is not None:
        checkpoint["state_dict"] = state(dict(checkpoint["state_dict"]))
    torch.save(checkpoint, path)
    return path


def _commands(root: Path, config: Path, ckpt: Path) -> dict[str, list[str]]:
    models = root / f"models_{ckpt.stem}.yaml"
    models.write_text(yaml.safe_dump([{"name": "shared", "kind": "checkpoint", "path": str(ckpt)}]))
    manifest = yaml.safe_load(config.read_text())["data"]["manifest"]
    lightning = ["--config", str(config), f"--ckpt_path={ckpt}"]
    return {
        "export": ["export", "--ckpt_path", str(ckpt), "--out", str(root / "export")],
        "fit": ["fit", *lightning, "--trainer.fast_dev_run=true"],
        "validate": ["validate", *lightning],
        "test": ["test", *lightning],
        "predict": ["predict", *lightning, f"--data.predict_root={root / 'negatives'}", f"--writer.out={root / 'predictions'}"],
        "probe": ["probe", "--manifest", manifest, "--models", str(models), "--out", str(root / f"probe_{ckpt.stem}")],
    }


# --- no import from a checkpoint ------------------------------------------------------------------

# One fresh interpreter started in the bundle's folder runs the commands below one after another, as
# a shell script would: ``-c`` puts that folder first on ``sys.path`` as ``python -m`` does, so a user
# who ``cd``s into a download is who runs them. Importing torch and Lightning once for them all, not
# once each, is most of the suite's time here. The whole-process memory peak is read after the first.
FRESH_PROCESS = """
import json, resource, sys, traceback
from pathlib import Path
from mirage_gsd.cli import main
marker, report = Path(sys.argv[1]), Path(sys.argv[2])
results = {}
for name, args in json.loads(sys.argv[3]):
    print(f"@@@ {name}", file=sys.stderr, flush=True)
    code = 0
    try:
        if name == "load_model":
            from mirage_gsd.inference.api import load_model
            load_model(args[0])
        else:
            main(args)
    except SystemExit as done:
        code = done.code
    except Exception:
        traceback.print_exc()
        code = 1
    sys.stderr.flush()
    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    results[name] = {"code": code, "imported": marker.exists(), "maxrss_kb": peak_kb}
report.write_text(json.dumps(results))
"""
PLANTED_COMMANDS = ("export", "test", "probe", "load_model")


@pytest.fixture(scope="module")
def fresh_process(bundle, bombs):
    """``{command: (exit code, its stderr, the planted module imported by then, the process's peak
    RSS in KiB by then)}`` for ``test`` on the 2^28-reference bomb, then each command in
    ``PLANTED_COMMANDS`` on ``model.ckpt``, whose loss names a class in the planted module."""
    root, config, good, marker = bundle
    ckpt = _variant(good, root / "model.ckpt", {"loss": {"class_path": f"{PLANTED}.GSDLoss", "init_args": {}}})
    planted = _commands(root, config, Path(ckpt.name))
    commands = [("bomb", ["test", "--config", str(config), f"--ckpt_path={bombs['2^28 shared references']}"])]
    commands += [(name, [ckpt.name] if name == "load_model" else planted[name]) for name in PLANTED_COMMANDS]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    env.pop(TRUST_ENV, None)
    report = root / "fresh_process.json"
    done = subprocess.run([sys.executable, "-c", FRESH_PROCESS, str(marker), str(report), json.dumps(commands)],
                          capture_output=True, text=True, timeout=600, env=env, cwd=str(root))
    assert done.returncode == 0, done.stderr[-3000:]
    assert report.is_file(), done.stderr[-3000:]
    results = json.loads(report.read_text())
    said = dict(part.split("\n", 1) for part in done.stderr.split("@@@ ")[1:])
    assert list(results) == list(said) == [name for name, _ in commands], done.stderr[-3000:]
    return {name: (result["code"], said[name], result["imported"], result["maxrss_kb"])
            for name, result in results.items()}


@pytest.mark.slow
@pytest.mark.parametrize("command", PLANTED_COMMANDS)
def test_a_module_planted_beside_the_checkpoint_never_runs(fresh_process, command):
    code, stderr, imported, _ = fresh_process[command]
    assert not imported, f"{command} imported {PLANTED}.py from the checkpoint's folder"
    assert f"{PLANTED}.GSDLoss" in stderr, stderr[-2000:]
    assert GSD_LOSS_CLASS in stderr, stderr[-2000:]
    if command != "load_model":  # the API raises; the commands end in one line
        assert code == 2, stderr[-2000:]
        assert "Traceback" not in stderr, stderr[-2000:]
        assert len([line for line in stderr.splitlines() if line.startswith("error:")]) == 1, stderr[-2000:]
    else:
        assert "CheckpointFormatError" in stderr, stderr[-2000:]
        assert "model.ckpt" in stderr, stderr[-2000:]


@pytest.fixture
def planted_on_path(tmp_path, monkeypatch):
    """A module ``mirage_planted`` importable from ``sys.path`` whose import writes a marker."""
    marker = tmp_path / "IMPORTED"
    (tmp_path / "mirage_planted.py").write_text(f"open({str(marker)!r}, 'w').close()\nclass Loss:\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "mirage_planted", raising=False)
    return marker


@pytest.mark.parametrize("command", ["export", "fit", "validate", "test", "predict", "probe"])
@pytest.mark.parametrize("class_path", ["this.Nothing", "mirage_planted.Loss"])
def test_a_foreign_class_path_is_refused_before_any_import(bundle, planted_on_path, capsys, command, class_path):
    root, config, good, _ = bundle
    ckpt = _variant(good, root / f"foreign_{class_path.split('.')[0]}.ckpt",
                    {"loss": {"class_path": class_path, "init_args": {}}})
    line = one_line_error(_commands(root, config, ckpt)[command], capsys)
    assert not planted_on_path.exists()
    assert "mirage_planted" not in sys.modules
    assert ckpt.name in line, line
    assert f"hyper_parameters.loss.class_path: refused '{class_path}'" in line, line


def test_the_api_refuses_a_foreign_class_path(bundle, planted_on_path):
    from mirage_gsd.inference.api import load_model

    root, _, good, _ = bundle
    ckpt = _variant(good, root / "api_foreign.ckpt", {"loss": {"class_path": "mirage_planted.Loss"}})
    with pytest.raises(CheckpointFormatError, match="api_foreign.ckpt: hyper_parameters.loss.class_path"):
        load_model(ckpt)
    assert not planted_on_path.exists()


def test_lightning_restore_checks_the_hyper_parameters_too(bundle, planted_on_path, capsys, monkeypatch):
    """Past the config merge (which reads the file first), Lightning's own restore reads it through
    the same checks."""
    import mirage_gsd.experiments.lightning.cli as lightning_cli

    root, config, good, _ = bundle
    ckpt = _variant(good, root / "restore_foreign.ckpt", {"loss": {"class_path": "mirage_planted.Loss"}})
    monkeypatch.setattr(lightning_cli, "read_checkpoint", lambda *args, **kwargs: {"state_dict": {}})
    line = one_line_error(["test", "--config", str(config), f"--ckpt_path={ckpt}"], capsys)
    assert not planted_on_path.exists()
    assert "ckpt_path" in line, line
    assert "restore_foreign.ckpt" in line, line
    assert "mirage_planted.Loss" in line, line


@pytest.mark.parametrize(("hparams", "expected"), [
    ({"lorra": {"r": 4}}, "unknown option 'lorra' (did you mean 'lora'?)"),
    ({"lora": {"r": 4, "alpah": 8}}, "hyper_parameters.lora: unknown option 'alpah' (did you mean 'alpha'?)"),
    ({"loss": {"class_path": GSD_LOSS_CLASS, "init_args": {"gate_hiden": 16}}},
     "hyper_parameters.loss.init_args: unknown option 'gate_hiden' (did you mean 'gate_hidden'?)"),
    ({"loss": {"init_args": {"weights": {"curvatur": 1.0}}}}, "init_args.weights: unknown option 'curvatur'"),
    ({"backbone": "dpt_dinov3"}, "'dpt_dinov3' is not a registered backbone (did you mean 'dpt_dinov2'?)"),
    ({"backbone_args": {"inputsize": 56}}, "takes no option 'inputsize'"),
    ({"finetune": "everything"}, "hyper_parameters.finetune: expected one of lora, encoder, decoder"),
    ({"loss": {"init_args": {"gate_hidden": 10**9}}}, "init_args.gate_hidden: expected an integer in [1, 4096]"),
    ({"lora": {"r": 10**9}}, "hyper_parameters.lora.r: expected an integer in [1, 4096]"),
    ({"optimizer": {"class_path": "torch.optim.SGD"}}, "unknown option 'optimizer'"),
])
def test_hyper_parameters_outside_the_format_are_refused_naming_the_key(hparams, expected):
    base = {"backbone": "dpt_dinov2", "lora": {"r": 4, "alpha": 8}, "_instantiator": "x.y"}
    with pytest.raises(CheckpointFormatError) as refused:
        read_hparams({**base, **hparams}, "shared.ckpt")
    assert str(refused.value).startswith("shared.ckpt: hyper_parameters")
    assert expected in str(refused.value)
    assert "\n" not in str(refused.value)


def test_the_format_names_every_argument_a_checkpoint_keeps():
    """The checked keys are GSDModule's arguments (its optimizer, a callable, is never kept, nor
    predict_who, a run's choice of network), and each literal's choices are the signature's."""
    import inspect
    import typing

    parameters = inspect.signature(GSDModule.__init__).parameters
    assert set(MODEL_VALUES) == set(parameters) - {"self", "optimizer", "predict_who"}
    hints = typing.get_type_hints(GSDModule.__init__)
    literals = [key for key, hint in hints.items() if typing.get_origin(hint) is typing.Literal and key in MODEL_VALUES]
    assert literals  # the signature has literal choices to compare, or the loop below checks nothing
    for key in literals:
        check = MODEL_VALUES[key][0]
        assert all(check(choice) for choice in typing.get_args(hints[key])), key
        assert not check("other"), key


def test_a_projects_own_hyper_parameters_read_back(bundle):
    _, _, good, _ = bundle
    saved = torch.load(good, map_location="cpu", weights_only=True)["hyper_parameters"]
    loss = {"class_path": GSD_LOSS_CLASS, "init_args": {"gate_hidden": 16, "weights": {"objects": 0.5}}}
    hparams = read_hparams({**saved, "loss": loss}, "good.ckpt")
    assert "_instantiator" not in hparams
    assert hparams["lora"]["r"] == 4
    assert hparams["loss"] == loss
    module = GSDModule(**hparams)
    assert module.loss.gate.net[0].out_features == 16
    assert module.loss.weights.objects == 0.5


# --- MIRAGE_TRUST_CHECKPOINT ----------------------------------------------------------------------


@pytest.mark.parametrize(("value", "trusted"), [("1", True), ("TRUE", True), ("yes", True), ("On", True),
                                            ("", False), ("0", False), ("false", False), ("No", False), ("off", False)])
def test_the_trust_variable_reads_yes_and_no(monkeypatch, value, trusted):
    monkeypatch.setenv(TRUST_ENV, value)
    assert trust_checkpoints() is trusted


class _Payload:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch '{self.marker}'",))


def test_false_means_no_trust_and_maybe_is_refused(tmp_path, monkeypatch, capsys):
    marker = tmp_path / "RAN"
    hostile = tmp_path / "evil.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {"note": _Payload(marker)}}, hostile)
    monkeypatch.setenv(TRUST_ENV, "false")
    with pytest.raises(UnsafeCheckpoint):
        read_checkpoint(hostile)
    assert not marker.exists()
    monkeypatch.setenv(TRUST_ENV, "maybe")
    line = one_line_error(["export", "--ckpt_path", str(hostile), "--out", str(tmp_path / "x")], capsys)
    assert f"{TRUST_ENV}='maybe'" in line, line
    assert "not understood" in line, line
    assert not marker.exists()


# --- the structure budget -------------------------------------------------------------------------


def _shared_references(levels: int, width: int = 2) -> list:
    """``levels`` nested lists, each holding ``width`` references to the one below: width^levels
    elements to a walk, a few hundred bytes pickled."""
    value: list = [0]
    for _ in range(levels):
        value = [value] * width
    return value


def _cycle() -> list:
    value: list = [1]
    value.append(value)
    return value


def test_the_budget_counts_shared_references_without_walking_them():
    with pytest.raises(ValueError, match="more than 1,000 elements"):
        check_structure(_shared_references(25, width=4), "bomb", max_elements=1_000, max_depth=32)  # 4^25 = 2^50
    with pytest.raises(ValueError, match="deeper than 32 levels"):
        check_structure(_shared_references(40), "deep")
    with pytest.raises(ValueError, match="contains itself"):
        check_structure({"a": [_cycle()]}, "cycle")
    # 9 levels: each list is itself plus twice the one below, the innermost [0] two elements: 3 * 2^9 - 1 in all
    check_structure(_shared_references(9), "fits", max_elements=3 * 2**9 - 1, max_depth=10)
    with pytest.raises(ValueError, match="more than 1,534 elements"):
        check_structure(_shared_references(9), "one too many", max_elements=3 * 2**9 - 2, max_depth=10)
    with pytest.raises(ValueError, match="deeper than 9 levels"):
        check_structure(_shared_references(9), "one too deep", max_depth=9)


BOMBS = {
    "2^28 shared references": lambda: _shared_references(28),  # depth 29: refused by the count
    "40 levels of [x, x]": lambda: _shared_references(40),  # refused by the depth
    "a self-referencing list": _cycle,
    "a bomb inside backbone_args": lambda: {"backbone_args": {"pretrained": _shared_references(14)}},  # the hparams budget
}


@pytest.fixture(scope="module")
def bombs(bundle):
    root, _, good, _ = bundle
    return {name: _variant(good, root / f"bomb_{index}.ckpt", make()) for index, (name, make) in enumerate(BOMBS.items())}


@pytest.mark.parametrize("command", ["export", "test", "fit"])
@pytest.mark.parametrize("bomb", sorted(BOMBS))
def test_a_structure_bomb_is_one_line_in_bounded_memory(bundle, bombs, capsys, command, bomb):
    root, config, _, _ = bundle
    ckpt = bombs[bomb]
    tracemalloc.start()
    try:
        line = one_line_error(_commands(root, config, ckpt)[command], capsys)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert ckpt.name in line, line
    assert "refused" in line, line
    assert peak < 200 * 2**20, f"{command} on {bomb}: {peak / 2**20:.0f} MiB of Python allocations"


def test_a_command_line_checkpoint_is_refused_before_the_parser_is_built(bundle, bombs, capsys, monkeypatch):
    """``--ckpt_path`` is read before LightningCLI builds its parser; a ``ckpt_path`` a config file
    gives (or may give: a ``--config`` after the flag) is read after parsing, with the same checks."""
    from mirage_gsd.experiments.lightning.cli import MirageCLI

    root, config, _, _ = bundle
    bomb = bombs["a self-referencing list"]
    built = []
    monkeypatch.setattr(MirageCLI, "setup_parser", lambda self, *a, **k: built.append(1) or pytest.fail("parser built"))
    line = one_line_error(["test", "--config", str(config), f"--ckpt_path={bomb}"], capsys)
    assert line.startswith(f"error: ckpt_path: {bomb}: "), line
    assert "refused" in line, line
    assert not built, line
    monkeypatch.undo()
    with_ckpt = root / "names_the_bomb.yaml"
    with_ckpt.write_text(yaml.safe_dump({"ckpt_path": str(bomb)}))
    for args in (["--config", str(with_ckpt)], [f"--ckpt_path={bombs['40 levels of [x, x]']}", "--config", str(with_ckpt)]):
        line = one_line_error(["test", "--config", str(config), *args], capsys)
        assert line.startswith(f"error: ckpt_path: {bomb}: "), line
        assert "refused" in line, line


@pytest.mark.slow
def test_the_command_that_grew_past_3_gb_stays_small(fresh_process):
    """``test`` on the 2^28 list as a fresh process's first command: the process's whole peak
    (imports included) stays near a bare start's, measured with ``resource.getrusage``."""
    code, stderr, _, peak_kb = fresh_process["bomb"]
    assert code == 2, stderr[-2000:]
    assert "Traceback" not in stderr, stderr[-2000:]
    assert "bomb_0.ckpt" in stderr, stderr[-2000:]
    assert peak_kb < 2 * 2**20, f"peak {peak_kb / 2**10:.0f} MiB"  # a bare import of torch + Lightning: ~0.6 GiB


# --- the tensors ----------------------------------------------------------------------------------


def _lora_key(state: dict) -> str:
    return next(key for key in sorted(state) if ".lora_A." in key)


def _wrong_shape(state: dict) -> dict:
    key = _lora_key(state)
    return {**state, key: torch.zeros(state[key].shape[0] + 1, state[key].shape[1])}


def _unknown_key(state: dict) -> dict:
    key = _lora_key(state)
    return {**state, key.replace(".lora_A.", ".lora_C."): state[key]}


def _not_a_tensor(state: dict) -> dict:
    return {**state, _lora_key(state): [1.0, 2.0]}


@pytest.mark.parametrize("command", ["export", "test", "probe"])
@pytest.mark.parametrize(("damage", "expected"), [(_wrong_shape, "has shape (5, "), (_unknown_key, "lora_C"),
                                              (_not_a_tensor, "is a list, not a tensor")])
def test_tensors_that_do_not_fit_are_one_line_naming_the_key(bundle, capsys, command, damage, expected):
    root, config, good, _ = bundle
    ckpt = _variant(good, root / f"{damage.__name__.strip('_')}.ckpt", state=damage)
    line = one_line_error(_commands(root, config, ckpt)[command], capsys)
    assert ckpt.name in line, line
    assert expected in line, line
    assert "state_dict" in line, line


@pytest.mark.parametrize(("command", "damage"), [("test", "no Lightning version"), ("fit", "loop state of the wrong type")])
def test_malformed_lightning_state_is_one_line_naming_the_file(bundle, capsys, command, damage):
    """What Lightning's own restore reads (its version key, loop and optimizer state) ends in one line too."""
    root, config, good, _ = bundle
    checkpoint = torch.load(good, map_location="cpu", weights_only=True)
    if damage == "no Lightning version":
        del checkpoint["pytorch-lightning_version"]
    else:
        checkpoint["loops"] = {"fit_loop": 5}
    ckpt = root / f"lightning_{command}.ckpt"
    torch.save(checkpoint, ckpt)
    line = one_line_error(_commands(root, config, ckpt)[command], capsys)
    assert f"ckpt_path: {ckpt}: cannot be restored" in line, line


def test_the_mask_format_names_every_argument_a_mask_checkpoint_keeps_and_bounds_its_sizes(tmp_path):
    """A mask checkpoint's hyper-parameters are MaskModule's arguments, checked like GSD's before
    Lightning's own restore: a width of 10^9 or an unknown key is one line naming the file."""
    import inspect

    from mirage_gsd.experiments.lightning.restore import CheckedCheckpointIO
    from mirage_gsd.gsd.checkpoint_format import MASK_MODEL_VALUES, read_mask_hparams
    from mirage_gsd.gsd.mask.module import MaskModule

    parameters = inspect.signature(MaskModule.__init__).parameters
    assert set(MASK_MODEL_VALUES) == set(parameters) - {"self", "optimizer"}
    defaults = {name: p.default for name, p in parameters.items() if name not in ("self", "optimizer")}
    assert read_mask_hparams(defaults, "K.ckpt")["widths"] == list(defaults["widths"])  # what fit writes reads back
    for bad, named in (({"widths": [10 ** 9]}, "widths"), ({"class_path": "os.system"}, "class_path"),
                       ({"views": "all"}, "views"),
                       # each within its bound, 16 GiB of activations for one image together
                       ({"widths": [256, 4], "input_size": [4096, 4096]}, "widths: widths \\[256, 4\\] at 4096x4096")):
        ckpt = tmp_path / "mask.ckpt"
        torch.save({"mirage_mask": {"widths": [4, 8]}, "hyper_parameters": {**defaults, **bad}, "state_dict": {}}, ckpt)
        with pytest.raises(ValueError, match=named) as caught:
            CheckedCheckpointIO().load_checkpoint(ckpt)
        assert str(ckpt) in str(caught.value)
        assert "\n" not in str(caught.value)
