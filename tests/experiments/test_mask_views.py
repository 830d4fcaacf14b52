"""The mask-views study (mirage_gsd/experiments/studies/mask_views.py): each (design, seed) is gated on the
validation scenes and studied on the held-out ones, a design that reuses another's fits changes only
the scales, the CSV's figures are the studies' own JSON, and the shipped mask is the one the
validation figures pick, with a record of how to remake it."""

import csv
import json
import shutil
from pathlib import Path

import pytest
import torch
import yaml

from mirage_gsd.experiments.studies.mask_study import study_rows
from mirage_gsd.experiments.studies.mask_views import (
    CSV_COLUMNS,
    RECORD_STUDIES,
    MaskViewsOptions,
    choose_shipped,
    fit_command,
    load_views_study,
    run_mask_views,
)
from mirage_gsd.gsd.lora import LoRASettings
from mirage_gsd.gsd.mask.module import MaskModule
from mirage_gsd.gsd.mask.network import load_mask_network
from mirage_gsd.gsd.module import GSDModule

from _paths import save_trained_checkpoint, world_with_validation

SIZE = (48, 64)
REPO = Path(__file__).resolve().parents[2]


def _fitted(folder, seed):
    """What a finished fit leaves: ``fit/checkpoints/final.ckpt`` and the FINISHED marker."""
    torch.manual_seed(seed)
    module = MaskModule(widths=(4, 8), input_size=SIZE)
    checkpoint = {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}
    module.on_save_checkpoint(checkpoint)
    (folder / "fit" / "checkpoints").mkdir(parents=True)
    torch.save(checkpoint, folder / "fit" / "checkpoints" / "final.ckpt")
    (folder / "fit" / "FINISHED").write_text("done\n")


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = tmp_path_factory.mktemp("mask_views")
    world = world_with_validation(root, scenes=10)  # 3 validation scenes and a test one: what the gate and the study read
    torch.manual_seed(0)
    ckpt = save_trained_checkpoint(GSDModule(backbone="dpt_dinov2", lora=LoRASettings(r=4, alpha=8)), root / "a.ckpt")
    spec = {"ckpt_path": str(ckpt), "world": str(world), "size": list(SIZE), "config": "configs/mask_world.yaml",
            "seeds": [1], "draws": 10,  # one seed: each (design, seed) runs the same code
            "gate_grid": {"thresholds": [0.4], "dilations": [1, 3], "sigmas": [1.0], "hard": [True], "shares": [[0.3, 0.1]]},
            "designs": [{"name": "plain", "args": ["--model.widths=[4, 8]"]},
                                         {"name": "plain_half", "from": "plain", "scales": [1.0, 0.5]}]}
    path = root / "study.yaml"
    path.write_text(yaml.safe_dump(spec))
    out = root / "out"
    for seed in spec["seeds"]:
        _fitted(out / "plain" / f"s{seed}", seed)
    code = run_mask_views(MaskViewsOptions(path, out, jobs=1, ship=root / "shipped", record=root / "record"))
    return spec, path, out, root, code


def test_every_design_and_seed_is_gated_and_studied(study):
    spec, path, out, _, code = study
    assert code == 0
    for design in ("plain", "plain_half"):
        for seed in spec["seeds"]:
            folder = out / design / f"s{seed}"
            assert (folder / "gate" / "mask_gate.json").is_file()
            assert (folder / "study" / "mask_study.json").is_file()
    assert load_mask_network(out / "plain_half" / "s1" / "mask").scales == (1.0, 0.5)
    assert load_mask_network(out / "plain" / "s1" / "mask").scales == (1.0,)
    # the gated mask carries the gate mask-gate chose
    chosen = json.loads((out / "plain" / "s1" / "gate" / "mask_gate.json").read_text())["chosen"]["gate"]
    assert load_mask_network(out / "plain" / "s1" / "gate" / "mirage_mask").gate.__dict__ == chosen


def test_the_csv_is_the_studies_own_json(study):
    spec, _, out, _, _ = study
    with (out / "mask_views.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert {(r["design"], r["seed"]) for r in rows} == {(d, str(s)) for d in ("plain", "plain_half") for s in spec["seeds"]}
    assert {r["view"] for r in rows} == {"full", "crop"}
    assert {r["row"] for r in rows} - {"teacher"}  # student rows, whose selectivity the loop compares
    for r in rows:
        report = json.loads((out / r["design"] / f"s{r['seed']}" / "study" / "mask_study.json").read_text())
        figures = report["views"][r["view"]][r["row"]]
        assert float(r["object_absrel"]) == pytest.approx(figures["object_absrel"], rel=1e-5)
        assert float(r["dcs"]) == pytest.approx(report["reference_rows"][r["row"]]["dcs"], rel=1e-5)
        if r["row"] != "teacher":
            assert float(r["selectivity_pp"]) == pytest.approx(figures["selectivity"]["selectivity_pp"], rel=1e-5, abs=1e-6)
        assert float(r["mask_recall"]) == pytest.approx(report["mask_quality"][r["view"]]["recall"], rel=1e-5, abs=1e-9)
    assert len({(r["design"], r["seed"]) for r in rows if r["shipped"] == "yes"}) == 1


def record_mismatches(record) -> tuple[int, list[str]]:
    """``(rows, problems)``: each row of a record's ``mask_views.csv`` against the figures of its own
    study JSON (``RECORD_STUDIES/<design>_s<seed>.json``), and its ``shipped`` column against the
    validation rule applied to ``mask_views.json``."""
    with (record / "mask_views.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    validation = json.loads((record / "mask_views.json").read_text())["validation"]
    best = choose_shipped([{**v, "gate": {"chosen": v, "max_dcs": v["max_dcs"]}} for v in validation])
    problems = []
    for row in rows:
        report = json.loads((record / RECORD_STUDIES / f"{row['design']}_s{row['seed']}.json").read_text())
        (source,) = [r for r in study_rows(report) if (r["view"], r["row"]) == (row["view"], row["row"])]
        for column in CSV_COLUMNS[5:]:
            want, got = source.get(column), row[column]
            if want is None or (isinstance(want, float) and want != want):
                continue  # not defined for this row (the teacher's own change)
            if float(got) != pytest.approx(want, rel=1e-5, abs=1e-6):
                problems.append(f"{row['design']} s{row['seed']} {row['view']} {row['row']} {column}: {got} != {want}")
        shipped = (row["design"], int(row["seed"])) == (best["design"], int(best["seed"]))
        if (row["shipped"] == "yes") != shipped:
            problems.append(f"{row['design']} s{row['seed']}: shipped={row['shipped']}, the rule says {shipped}")
    return len(rows), problems


def test_the_record_holds_the_table_and_the_json_it_comes_from(study):
    *_, root, _ = study
    count, problems = record_mismatches(root / "record")
    assert count > 0
    assert not problems
    # a figure changed in the table is caught
    table = (root / "record" / "mask_views.csv").read_text().splitlines()
    header, first = table[0].split(","), table[1].split(",")
    first[header.index("object_absrel")] = "9.99"
    broken = root / "broken"
    shutil.copytree(root / "record", broken)
    (broken / "mask_views.csv").write_text("\n".join([table[0], ",".join(first), *table[2:]]) + "\n")
    assert any("object_absrel" in p for p in record_mismatches(broken)[1])


def test_the_committed_mask_views_table_is_its_studies_own_json():
    """docs/world_study/mask_views.csv, as `mask-views --record docs/world_study` wrote it, holds the
    figures of the study JSONs committed beside it, and marks the rule's pick as shipped."""
    count, problems = record_mismatches(REPO / "docs" / "world_study")
    assert count >= 8 * 8
    assert not problems


def test_the_shipped_mask_is_the_validation_rules_pick_with_its_record(study):
    spec, path, out, root, _ = study
    record = json.loads((out / "mask_views.json").read_text())
    validation = record["validation"]
    # the rule, recomputed from the validation figures: within the DCS limit first, then the worse view's score
    best = max(validation, key=lambda v: (v["dcs"] <= v["max_dcs"], v["two_sided_pp"], -v["dcs"]))
    assert record["shipped"] == {"design": best["design"], "seed": best["seed"]}
    shipped = json.loads((root / "shipped" / "mask.json").read_text())
    assert (shipped["design"], shipped["seed"]) == (best["design"], best["seed"])
    assert load_mask_network(root / "shipped").gate.__dict__ == best["gate"]
    assert shipped["commands"][0] == " ".join(fit_command(load_views_study(path), spec["designs"][0], best["seed"],
                                                          out / "plain" / f"s{best['seed']}"))
    assert set(shipped["test"]["views"]) == {"full", "crop"}
    assert set(shipped["test"]["mask_quality"]) == {"full", "crop"}


def test_choice_prefers_a_gate_within_the_limit():
    def result(pp, dcs, limit=10.0):
        return {"gate": {"chosen": {"two_sided_pp": pp, "dcs": dcs}, "max_dcs": limit}}

    within, over = result(20.0, 9.0), result(60.0, 30.0)
    assert choose_shipped([over, within]) is within
    assert choose_shipped([result(20.0, 9.0), result(20.0, 8.0)])["gate"]["chosen"]["dcs"] == 8.0
