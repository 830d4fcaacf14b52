"""The paper's configs: the Table 1 probe list (configs/probe_paper.yaml), the ZoeDepth and Marigold
transfer recipes (configs/zoedepth_gsd.yaml, configs/marigold_gsd.yaml) with their LoRA sizes on
the real architectures, and the probe's paper_dcs / paper_ccs columns. Nothing here downloads:
hub ids are only checked for form, and any socket connection fails the test."""

from __future__ import annotations

import csv
import inspect
import io
import json
import shutil
import socket
from pathlib import Path

import pytest
import yaml

from mirage_gsd import probe, registry
from mirage_gsd.cli import main

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
PROBE_PAPER = CONFIGS / "probe_paper.yaml"


@pytest.fixture
def no_network(monkeypatch):
    """Any socket connection or base-model resolution fails the test."""

    def refuse(*args, **kwargs):
        raise AssertionError(f"network access attempted: {args[1:] or kwargs}")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    monkeypatch.setattr(registry, "resolve_pretrained", refuse)


# --- configs/probe_paper.yaml ----------------------------------------------------------------


def _raw_entries() -> list[dict]:
    return yaml.safe_load(PROBE_PAPER.read_text())


def _copy_probe_paper(root: Path) -> Path:
    """probe_paper.yaml at ``root/configs/`` so its relative ``../predictions/...`` land under ``root``."""
    (root / "configs").mkdir(parents=True)
    return Path(shutil.copy(PROBE_PAPER, root / "configs" / PROBE_PAPER.name))


def test_probe_paper_passes_the_probe_check_once_its_predictions_exist(tmp_path, no_network):
    models = _copy_probe_paper(tmp_path)
    # on a fresh machine the predictions rows are refused, in one line naming the missing folder
    with pytest.raises(probe.ProbeError, match=r"depth-pro.*does not exist") as error:
        probe.read_models(models)
    assert str(models) in str(error.value) and "\n" not in str(error.value)

    predictions = [entry for entry in _raw_entries() if entry["kind"] == "predictions"]
    for entry in predictions:
        for view in ("full", "crop"):
            (models.parent / entry["path"] / view).mkdir(parents=True)
    entries = probe.read_models(models)

    assert [e.name for e in entries] == [entry["name"] for entry in _raw_entries()]
    assert {e.name for e in entries if e.kind == "predictions"} == {"depth-pro", "midas-dpt", "depthfm"}
    hub_ids = {e.args["pretrained"] for e in entries if e.kind == "plugin"}
    assert hub_ids == {
        "LiheYoung/depth-anything-small-hf", "LiheYoung/depth-anything-base-hf", "LiheYoung/depth-anything-large-hf",
        "depth-anything/Depth-Anything-V2-Small-hf", "depth-anything/Depth-Anything-V2-Base-hf",
        "depth-anything/Depth-Anything-V2-Large-hf", "depth-anything/Depth-Anything-V2-Metric-Indoor-Large-hf",
        "depth-anything/Depth-Anything-V2-Metric-Outdoor-Large-hf", "Intel/zoedepth-nyu-kitti",
        "prs-eth/marigold-depth-lcm-v1-0",
    }
    assert all(registry.looks_like_hub_id(hub_id) for hub_id in hub_ids)
    # the only paper number filled in is the one issue 20 gives (ZoeDepth's DCS 589); never invented ones
    assert {e.name: e.paper for e in entries if e.paper} == {"zoedepth": {"dcs": 589.0}}


def test_probe_paper_plugins_are_registered_and_take_their_args():
    names = registry.list_backbones()
    plugins = [entry for entry in _raw_entries() if entry["kind"] == "plugin"]
    assert {entry["backbone"] for entry in plugins} == {"dpt_dinov2", "zoedepth", "unet_diffusion"}
    for entry in plugins:
        assert entry["backbone"] in names, entry["name"]
        signature = inspect.signature(registry.get_backbone_class(entry["backbone"]).__init__)
        accepted = set(signature.parameters) - {"self"}
        assert set(entry["args"]) <= accepted, f"{entry['name']}: {set(entry['args']) - accepted} not accepted"
        signature.bind(None, **entry["args"])  # binds as keyword arguments, nothing built


# --- paper_dcs / paper_ccs in the probe -----------------------------------------------------------


def test_probe_tables_show_paper_numbers_and_the_ratio(mirage_small, capsys):
    from rich.console import Console

    expected = json.loads((mirage_small / "expected.json").read_text())
    models = mirage_small / "models.yaml"
    paper_dcs, paper_ccs = 2 * expected["dcs"], 4 * expected["ccs"] * 1e4  # CCS as the paper prints it, x1e-4
    models.write_text(yaml.safe_dump([
        {"name": "fixture", "kind": "predictions", "path": "predictions", "paper_dcs": paper_dcs, "paper_ccs": paper_ccs},
        {"name": "no_paper", "kind": "predictions", "path": "predictions"},
    ]))
    out = mirage_small / "out"
    with pytest.raises(SystemExit) as exit_:
        main(["probe", "--manifest", str(mirage_small / "instances.jsonl"), "--models", str(models),
              "--out", str(out), "--panels", "0"])
    assert exit_.value.code == 0

    lines = [line for line in (out / "table.md").read_text().splitlines() if line.startswith("| ")]
    header = [cell.strip() for cell in lines[0].strip("|").split("|")]
    rows = {line.split(" | ")[0].lstrip("| "): [cell.strip() for cell in line.strip("|").split("|")] for line in lines[1:]}
    for column, fixture, no_paper in (("paper DCS", f"{paper_dcs:.2f}", "-"), ("DCS / paper", "0.50", "-"),
                                      ("paper CCS x1e-4", f"{paper_ccs:.2f}", "-"), ("CCS / paper", "0.25", "-")):
        assert rows["fixture"][header.index(column)] == fixture, column
        assert rows["no_paper"][header.index(column)] == no_paper, column

    with open(out / "table.csv", newline="") as handle:
        table = {row["model"]: row for row in csv.DictReader(handle)}
    assert float(table["fixture"]["paper_dcs"]) == pytest.approx(paper_dcs)
    assert float(table["fixture"]["paper_ccs"]) == pytest.approx(4 * expected["ccs"])  # raw, like the ccs column
    assert float(table["fixture"]["dcs_over_paper"]) == pytest.approx(0.5, rel=1e-4)
    assert float(table["fixture"]["ccs_over_paper"]) == pytest.approx(0.25, rel=1e-4)
    assert table["no_paper"]["paper_dcs"] == table["no_paper"]["dcs_over_paper"] == ""

    scores = json.loads((out / "scores.json").read_text())
    fixture = scores["models"][0]
    assert fixture["paper_ratio"]["dcs"] == pytest.approx(fixture["scores"]["dcs"] / paper_dcs)
    assert fixture["spec"] == {"name": "fixture", "kind": "predictions", "path": str(mirage_small / "predictions")}
    assert scores["models"][1]["paper"] == scores["models"][1]["paper_ratio"] == {}

    printed = capsys.readouterr().out
    assert "paper" in printed and "0.50" in printed and "0.25" in printed
    scores["models"][1]["name"] = "final_student_of_a_rather_long_run_name"
    screen = Console(width=80, record=True, file=io.StringIO())
    probe.print_probe_table(scores, screen)
    text = screen.export_text().splitlines()
    assert max(len(line) for line in text) <= 80 and "…" not in "".join(text)  # the ratio columns still fit


@pytest.mark.parametrize(("key", "value"), [
    ("paper_dcs", "589"), ("paper_dcs", "many"), ("paper_dcs", True), ("paper_dcs", -1.0),
    ("paper_dcs", float("nan")), ("paper_ccs", [4.5]),
])
def test_a_paper_score_that_is_not_a_number_is_refused_in_one_line(mirage_small, capsys, key, value):
    models = mirage_small / "models.yaml"
    models.write_text(yaml.safe_dump([{"name": "fixture", "kind": "predictions", "path": "predictions", key: value}]))
    with pytest.raises(probe.ProbeError, match=f"entry 0 \\(fixture\\): {key} must be a finite number") as error:
        probe.read_models(models)
    assert str(error.value).startswith(f"{models}: ") and "\n" not in str(error.value)

    with pytest.raises(SystemExit) as exit_:
        main(["probe", "--manifest", str(mirage_small / "instances.jsonl"), "--models", str(models),
              "--out", str(mirage_small / "out")])
    assert exit_.value.code == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and str(models) in errors[0] and key in errors[0]
