"""``probe`` on the small benchmark with three models, its cache, its tables and plots; ``plot``."""

import csv
import io
import json
import math
import os
import shutil
import stat
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest
import torch
import yaml

import mirage_gsd.benchmark.probe as probe
import mirage_gsd.benchmark.probe.runner as probe_runner  # run_probe looks load_model up there: patched there
from mirage_gsd.benchmark.scoring import instance_views, load_prediction
from mirage_gsd.benchmark.viz import plot_second_order_space
from mirage_gsd.cli import main
from mirage_gsd.inference.probe_loader import probe_network
from mirage_gsd.scenes.annotations import load_scene
from mirage_gsd.scenes.instances import read_manifest

from _paths import FIXTURE_ROOT

FIXTURE = FIXTURE_ROOT
SIZE = (42, 56)


def run(args) -> int:
    with pytest.raises(SystemExit) as exit_:
        main([str(a) for a in args])
    return exit_.value.code


def _writable_copy(source: Path, target: Path) -> Path:
    shutil.copytree(source, target)
    for folder, _, files in os.walk(target):
        os.chmod(folder, os.stat(folder).st_mode | stat.S_IWUSR)
        for name in files:
            os.chmod(os.path.join(folder, name), os.stat(os.path.join(folder, name)).st_mode | stat.S_IWUSR)
    return target


def _consistent_predictions(root: Path, records) -> Path:
    """A model whose crop prediction IS its full prediction resampled to the crop: t_crop = t_full."""
    folder = root / "consistent"
    (folder / "full").mkdir(parents=True)
    (folder / "crop").mkdir()
    for record in records:
        full = load_prediction(root / "predictions" / "full" / f"{record['scene']}.npy")
        np.save(folder / "full" / f"{record['scene']}.npy", full)
        crop = load_prediction(root / "predictions" / "crop" / f"{record['id']}.npy")
        full_in_crop = instance_views(load_scene(record["annotation_path"]), record["crop_box"], full, crop)[0]
        np.save(folder / "crop" / f"{record['id']}.npy", full_in_crop[0, 0].numpy())
    return folder


class LoadCounter:
    def __init__(self, real):
        self.real, self.calls = real, []

    def __call__(self, entry, device="cpu", load_checkpoint=None):
        self.calls.append(entry.name)
        return self.real(entry, device, load_checkpoint)


@pytest.fixture(scope="module")
def probed(tmp_path_factory):
    if not FIXTURE.is_dir():
        pytest.skip(f"{FIXTURE}: benchmark fixture not found")
    root = _writable_copy(FIXTURE, tmp_path_factory.mktemp("probe") / "mirage_small")
    records = read_manifest(root / "instances.jsonl")
    _consistent_predictions(root, records)
    models = root / "models.yaml"
    models.write_text(yaml.safe_dump([
        {"name": "fixture", "kind": "predictions", "path": "predictions"},
        {"name": "consistent", "kind": "predictions", "path": "consistent"},
        {"name": "tiny", "kind": "plugin", "backbone": "dpt_dinov2", "args": {}},
    ]))
    out = root / "out"
    args = ["probe", "--manifest", root / "instances.jsonl", "--models", models, "--out", out,
            "--size", *SIZE, "--panels", 1]
    counter = LoadCounter(probe.load_model)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(probe_runner, "load_model", counter)
        code = run(args)
    assert code == 0
    return {"root": root, "out": out, "args": args, "loads": counter.calls, "records": records,
            "expected": json.loads((root / "expected.json").read_text())}


def _csv_rows(out):
    with open(out / "table.csv", newline="") as handle:
        return list(csv.DictReader(handle))


def test_tables_one_row_per_model_and_fixture_matches_expected(probed):
    rows = _csv_rows(probed["out"])
    assert [r["model"] for r in rows] == ["fixture", "consistent", "tiny"]
    fixture = rows[0]
    expected = probed["expected"]
    for key in ("dcs", "ccs", "d_cluster", "d_avg", "D_cluster", "D_avg"):
        assert float(fixture[key]) == pytest.approx(expected[key], rel=1e-4), key
        assert float(fixture[f"delta_{key}_pct"]) == 0.0  # the baseline against itself
    assert int(fixture["n"]) == expected["n"] == 24
    markdown = (probed["out"] / "table.md").read_text()
    table_lines = [line for line in markdown.splitlines() if line.startswith("| ")]
    assert len(table_lines) == 1 + 3  # header + one row per model
    assert "DCS" in table_lines[0]
    assert "CCS" in table_lines[0]
    assert "42x56" in markdown


def test_consistent_model_has_zero_ccs_and_known_dcs(probed):
    # crop = full resampled to the crop, so every t_i = (t_full, t_full) and mu_i = (mu, mu):
    # CCS = 0 and DCS = ||mean t|| sqrt(2) + mean ||t|| = 2 sqrt(2) mean t_full (t from expected.json)
    t_full = np.array([item["top10sum"][0] for item in probed["expected"]["per_instance"]])
    scores = json.loads((probed["out"] / "scores.json").read_text())
    consistent = next(m for m in scores["models"] if m["name"] == "consistent")
    assert consistent["n"] == 24
    assert consistent["scores"]["ccs"] == pytest.approx(0.0, abs=1e-12)
    assert consistent["scores"]["dcs"] == pytest.approx(2 * math.sqrt(2) * t_full.mean(), rel=1e-4)
    assert consistent["delta_pct"]["ccs"] == pytest.approx(-100.0)
    fixture_dcs = probed["expected"]["dcs"]
    expected_change = 100 * (consistent["scores"]["dcs"] - fixture_dcs) / fixture_dcs
    assert consistent["delta_pct"]["dcs"] == pytest.approx(expected_change, rel=1e-4)


def test_plugin_predictions_are_cached_in_the_score_layout(probed):
    cache = probed["out"] / "cache" / "tiny"
    assert sorted(p.stem for p in (cache / "full").glob("*.npy")) == [f"{i:04d}" for i in range(6)]
    crops = sorted(p.stem for p in (cache / "crop").glob("*.npy"))
    assert crops == sorted(r["id"] for r in probed["records"])
    array = np.load(cache / "crop" / "0003_c2.npy")
    assert array.shape == SIZE
    assert array.dtype == np.float32
    assert np.isfinite(array).all()
    assert not list(cache.rglob("*.partial"))
    assert probed["loads"] == ["tiny"]  # predictions entries are never loaded
    tiny = next(m for m in json.loads((probed["out"] / "scores.json").read_text())["models"] if m["name"] == "tiny")
    assert tiny["n"] == 24
    assert tiny["prediction_size"] == "42x56"
    assert all(item["crop_size"] == list(SIZE) for item in tiny["per_instance"])


def test_plots_have_every_instance_and_are_drawn(probed, tmp_path):
    out = probed["out"]
    scores = probe.scores_for_plot(out / "scores.json")
    data = plot_second_order_space(scores, tmp_path / "again.png")
    assert {name: len(points["top10sum"]) for name, points in data.items()} == {"fixture": 24, "consistent": 24, "tiny": 24}
    np.testing.assert_allclose(data["consistent"]["top10sum"][:, 0], data["consistent"]["top10sum"][:, 1], rtol=1e-9)
    expected_t = [item["top10sum"] for item in probed["expected"]["per_instance"]]
    np.testing.assert_allclose(data["fixture"]["top10sum"], expected_t, rtol=1e-4)
    first = probed["records"][0]["id"]
    for png, min_width in ((out / "second_order_space.png", 900), (out / "panels" / "consistent" / f"{first}.png", 1200),
                           (out / "panels" / "tiny" / f"{first}.png", 1200)):
        assert png.stat().st_size > 30_000, png
        pixels = mpimg.imread(png)
        assert pixels.shape[1] >= min_width, png
        assert pixels.shape[0] >= 300, png
        assert pixels[..., :3].std() > 0.05, png
    assert len(list((out / "panels" / "tiny").glob("*.png"))) == 1  # --panels 1


def test_rerun_resumes_from_the_cache(probed, monkeypatch):
    out = probed["out"]
    cache = out / "cache" / "tiny"
    before = {p: p.stat().st_mtime_ns for p in cache.rglob("*.npy")}
    first_scores = json.loads((out / "scores.json").read_text())
    counter = LoadCounter(probe.load_model)
    monkeypatch.setattr(probe_runner, "load_model", counter)
    rerun = list(probed["args"])
    rerun[rerun.index("--panels") + 1] = 0  # the panels are the first run's (and not in the cache's record)
    assert run(rerun) == 0
    assert counter.calls == []  # a complete cache: the model is not even loaded
    assert {p: p.stat().st_mtime_ns for p in cache.rglob("*.npy")} == before
    # an interrupted run: two crops missing; only they are recomputed, with the same values
    lost = [cache / "crop" / "0001_c1.npy", cache / "crop" / "0004_c3.npy"]
    kept = {p: m for p, m in before.items() if p not in lost}
    values = {p: np.load(p) for p in lost}
    for path in lost:
        path.unlink()
    assert run(rerun) == 0
    assert counter.calls == ["tiny"]
    assert all(p.stat().st_mtime_ns == m for p, m in kept.items())
    for path in lost:
        np.testing.assert_allclose(np.load(path), values[path], rtol=1e-5, atol=1e-6)
    again = json.loads((out / "scores.json").read_text())
    assert again["models"][2]["scores"]["dcs"] == pytest.approx(first_scores["models"][2]["scores"]["dcs"], rel=1e-5)


def test_a_cache_made_at_another_size_is_refused(probed, capsys):
    args = list(probed["args"])
    args[args.index("--size") + 1: args.index("--size") + 3] = [28, 42]
    assert run(args) == 2
    assert "probe.json" in capsys.readouterr().err


def test_models_yaml_errors_name_the_file_and_entry(tmp_path):
    path = tmp_path / "models.yaml"
    cases = [
        ([{"name": "a", "kind": "magic"}], "unknown kind 'magic'"),
        ([{"name": "a", "kind": "plugin"}], "required: backbone"),
        ([{"name": "a", "kind": "checkpoint", "path": "nowhere"}], "does not exist"),
        ([{"name": "a", "kind": "plugin", "backbone": "x", "paper_row": "DAv3-L"}], "no reported row 'DAv3-L'"),
        ([{"name": "a", "kind": "plugin", "backbone": "x", "paper_row": "DA-S", "paper_dcs": 500}],
         "paper_dcs 500 disagrees with paper_row 'DA-S'"),
        ([{"name": "a/b", "kind": "plugin", "backbone": "x"}], "cannot name a cache folder"),
        ([{"name": "a", "kind": "plugin", "backbone": "x"}, {"name": "a", "kind": "plugin", "backbone": "y"}], "used twice"),
        ([{"name": "a", "kind": "plugin", "backbone": "x", "pth": 1}], "does not accept option 'pth'"),
        ([{"name": "a", "kind": "plugin", "backbone": "x", "paper_dsc": 1}], "did you mean 'paper_dcs'"),
        ([{"name": "a", "kind": "checkpoint", "path": ".", "who": "me"}], "who.*student.*teacher"),
        ([{"name": "a", "kind": "checkpoint", "path": ".", "who": "teacher", "mask": "."}], "a mask gates the student"),
        ([{"name": "a", "kind": "checkpoint", "path": ".", "mask": "nowhere"}], "mask .*nowhere does not exist"),
        ([{"name": "a", "kind": "plugin", "backbone": "x", "args": 3}], "args"),
        ({"not": "a list"}, "non-empty list"),
    ]
    for document, message in cases:
        path.write_text(yaml.safe_dump(document))
        with pytest.raises(probe.ProbeError, match=message) as error:
            probe.read_models(path)
        assert str(path) in str(error.value)
        assert "\n" not in str(error.value)


def test_export_and_checkpoint_entries_rebuild_the_same_networks(tmp_path):
    from backbones.dpt_dinov2 import DPTDinoV2
    from mirage_gsd.gsd.lora import LoRASettings, is_lora_parameter
    from mirage_gsd.gsd.module import GSDModule

    images = torch.rand(2, 3, *SIZE, generator=torch.Generator().manual_seed(0))
    model = DPTDinoV2().eval()
    model.save_pretrained(str(tmp_path / "export"))
    (tmp_path / "models.yaml").write_text(yaml.safe_dump([
        # a folder loads as a pretrained model, processed at 518 unless told the tiny model's 56
        {"name": "merged", "kind": "export", "path": "export", "args": {"input_size": 56}},
        {"name": "student", "kind": "checkpoint", "path": "gsd.ckpt", "who": "student"},
        {"name": "teacher", "kind": "checkpoint", "path": "gsd.ckpt", "who": "teacher"},
        {"name": "gated", "kind": "checkpoint", "path": "gsd.ckpt", "mask": "mirage_mask"},
    ]))
    from mirage_gsd.gsd.mask.network import GateSettings, MaskUNet, save_mask

    mask = MaskUNet(widths=(4, 8), input_size=SIZE)
    with torch.no_grad():  # paint on the left half only: the gated answer is the student there, the teacher on the right
        mask.head.weight.zero_()
        mask.head.bias.fill_(-30.0)
    mask.set_gate(GateSettings(0.5, 1, 0.0, hard=True))
    save_mask(mask, tmp_path / "mirage_mask")
    torch.manual_seed(probe.MODEL_SEED)  # the tiny base is random: the probe rebuilds it from this seed
    module = GSDModule(backbone="dpt_dinov2", lora=LoRASettings(r=2, alpha=4)).eval()
    with torch.no_grad():
        for name, parameter in module.named_parameters():
            if is_lora_parameter(name) and "lora_B" in name:
                parameter.normal_(0.0, 0.5)  # B starts at zero: make the student differ from the teacher
    trained = {name for name, p in module.named_parameters() if p.requires_grad}
    state = {k: v for k, v in module.state_dict().items() if k in trained}
    torch.save({"hyper_parameters": {**dict(module.hparams), "_instantiator": "x"}, "state_dict": state}, tmp_path / "gsd.ckpt")

    merged, student_entry, teacher_entry, gated_entry = probe.read_models(tmp_path / "models.yaml")
    assert gated_entry.mask == (tmp_path / "mirage_mask").resolve()
    assert gated_entry.describe()["mask"]
    with torch.no_grad():
        torch.testing.assert_close(probe.load_model(merged)(images), model(images))
        student = probe.load_model(student_entry, load_checkpoint=probe_network)
        torch.testing.assert_close(student(images), module.student(images))
        teacher = probe.load_model(teacher_entry, load_checkpoint=probe_network)
        torch.testing.assert_close(teacher(images), module.teacher(images))
        assert not torch.allclose(student(images), teacher(images))
        gated = probe.load_model(gated_entry, load_checkpoint=probe_network)
        torch.testing.assert_close(gated(images), module.teacher(images))  # a closed mask: the teacher everywhere
        gated.mask.head.bias.fill_(30.0)
        torch.testing.assert_close(gated(images), module.student(images))  # an open one: the student
    broken = dict(state)
    broken.pop(next(k for k in sorted(broken) if is_lora_parameter(k)))
    torch.save({"hyper_parameters": dict(module.hparams), "state_dict": broken}, tmp_path / "gsd.ckpt")
    with pytest.raises(probe.ProbeError, match="gsd.ckpt.*missing"):
        probe.load_model(student_entry, load_checkpoint=probe_network)


def test_plot_command_redraws_scores_and_draws_masks(probed, tmp_path):
    assert run(["plot", "--scores", probed["out"] / "scores.json", "--out", tmp_path / "space"]) == 0
    assert mpimg.imread(tmp_path / "space" / "second_order_space.png").shape[1] >= 900
    assert run(["plot", "--masks", "--root", probed["root"] / "images", "--out", tmp_path / "masks",
                "--limit", 2, "--size", 96, 128, "--predictions", probed["out"] / "cache" / "tiny"]) == 0
    written = sorted(p.name for p in (tmp_path / "masks").glob("*.png"))
    assert written == ["0000_masks.png", "0001_masks.png"]
    assert mpimg.imread(tmp_path / "masks" / "0000_masks.png")[..., :3].std() > 0.05
    assert run(["plot", "--out", tmp_path / "none"]) == 2


def test_console_and_markdown_show_ccs_x1e4_and_whole_names(probed):
    from rich.console import Console

    expected_ccs = f"{probed['expected']['ccs'] * 1e4:.2f}"  # the paper's unit
    fixture_row = next(line for line in (probed["out"] / "table.md").read_text().splitlines() if line.startswith("| fixture"))
    assert expected_ccs in fixture_row.split(" | ")
    result = json.loads((probed["out"] / "scores.json").read_text())
    result["models"][2]["name"] = "final_student_of_a_rather_long_run_name"
    screen = Console(width=80, record=True, file=io.StringIO())
    probe.print_probe_table(result, screen)
    lines = screen.export_text().splitlines()
    assert max(len(line) for line in lines) <= 80
    assert "…" not in "".join(lines)
    cells = "".join(line.split("│")[1].strip() for line in lines if line.startswith("│"))
    assert "final_student_of_a_rather_long_run_name" in cells  # folded over lines, never cut
    assert any(expected_ccs in line for line in lines)
    assert any("x1e-4" in line for line in lines)


@pytest.mark.parametrize("name", ["ok\n", "../x", "/abs", "", "a b", "x/../../y"])
def test_a_model_name_is_checked_like_a_folder_name(tmp_path, capsys, name):
    models = tmp_path / "models.yaml"
    models.write_text(yaml.safe_dump([{"name": name, "kind": "plugin", "backbone": "dpt_dinov2"}]))
    with pytest.raises(probe.ProbeError, match="cannot name a cache folder") as error:
        probe.read_models(models)
    assert "\n" not in str(error.value)
    assert repr(name) in str(error.value)
    assert run(["probe", "--manifest", FIXTURE / "instances.jsonl", "--models", models, "--out", tmp_path / "out"]) == 2
    assert not (tmp_path / "out").exists()  # no folder made from the name


def test_an_absent_predictions_folder_is_listed_as_not_run(tmp_path, capsys, monkeypatch):
    root = _writable_copy(FIXTURE, tmp_path / "mirage_small")
    models = root / "models.yaml"
    models.write_text(yaml.safe_dump([
        {"name": "fixture", "kind": "predictions", "path": "predictions", "paper_row": "DA-S"},
        {"name": "depth-pro", "kind": "predictions", "path": "../nowhere/depth-pro",
         "how_to_make": "run make_depth_pro.py into it"},
        {"name": "bare", "kind": "predictions", "path": "absent"},
        {"name": "tiny", "kind": "plugin", "backbone": "dpt_dinov2"},
    ]))
    counter = LoadCounter(probe.load_model)
    monkeypatch.setattr(probe_runner, "load_model", counter)
    out = root / "out"
    args = ["probe", "--manifest", root / "instances.jsonl", "--models", models, "--out", out, "--size", *SIZE,
            "--panels", 0, "--only", "fixture", "depth-pro", "bare"]
    assert run(args) == 0
    assert counter.calls == []  # --only: tiny is not in the subset
    assert [r["model"] for r in _csv_rows(out)] == ["fixture"]
    err = " ".join(capsys.readouterr().err.split())  # rich wraps at the console width
    assert "not run: depth-pro:" in err
    assert "to run it, run make_depth_pro.py into it" in err
    assert "not run: bare:" in err
    assert "crop/<id>.npy" in err
    assert err.rstrip().endswith(probe.DEFAULT_HOW_TO_MAKE.split()[-1])  # the not-run lines come last
    scores = json.loads((out / "scores.json").read_text())
    assert [m["name"] for m in scores["not_run"]] == ["depth-pro", "bare"]
    assert "- not run: depth-pro:" in (out / "table.md").read_text()
    assert scores["models"][0]["paper"]["dcs"] == pytest.approx(459.8)  # paper_row filled it from the shipped data
    assert run([*args[:-3], "fixtur"]) == 2
    assert "did you mean 'fixture'" in capsys.readouterr().err


def test_an_unreachable_base_names_the_probes_own_setting(tmp_path, capsys, monkeypatch):
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)  # as with no network: the cache only
    models = tmp_path / "models.yaml"
    models.write_text(yaml.safe_dump([{"name": "hub-model", "kind": "plugin", "backbone": "dpt_dinov2",
                                       "args": {"pretrained": "nobody-here/no-such-model-hf"}}]))
    assert run(["probe", "--manifest", FIXTURE / "instances.jsonl", "--models", models, "--out", tmp_path / "out",
                "--size", *SIZE]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "no-such-model-hf" in err
    assert "--model.backbone_args" not in err
    assert "'pretrained' in the args of entry 'hub-model'" in err
