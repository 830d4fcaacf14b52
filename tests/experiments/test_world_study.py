"""world-study: the variant cache, the table and the figure (the border-band diagnostic and the
selectivity the study reports are tests/benchmark/test_world_truth_study.py's)."""

import csv
import json
from pathlib import Path

import pytest
import torch

from mirage_gsd.experiments.studies import world_study as study

H, W = 40, 48


def _result(name, paint_drop, twin_drop):
    row = {"dcs": 6.0, "ccs": 4e-4, "bg_r2": 0.97, "n": 10}
    teacher = {"dcs": 10.0, "ccs": 8e-4, "bg_r2": 0.97, "n": 10}
    world = {"roi_gt_absrel": 0.05, "real_absrel": 0.1, "object_absrel": 0.1, "relief_gain": 0.5}
    return {
        "name": name, "steps": 20, "wall_s": 90.0,
        "mirage": {"student": row, "teacher": teacher, "delta_pct": {"dcs": -40.0, "ccs": -50.0}, "prediction_size": [H, W]},
        "world": {"teacher": world, "student": {"roi_gt_absrel": 0.025, "real_absrel": 0.12, "object_absrel": 0.15,
                                                "relief_gain": 0.2}},
        "selectivity": {"paint_drop_pct": paint_drop, "twin_drop_pct": twin_drop, "selectivity_pp": paint_drop - twin_drop,
                        "selectivity_ci95": [paint_drop - twin_drop - 3, paint_drop - twin_drop + 3], "scenes": 5, "draws": 100},
        "border_band": {"student": {"dcs": 6.0, "dcs_without_band": 2.0, "band_share": 0.6},
                        "teacher": {"dcs": 10.0, "dcs_without_band": 5.0, "band_share": 0.5},
                        "ground_truth": {"dcs": 3.0, "dcs_without_band": 1.0, "band_share": 0.7}},
        "border_band_px": 2,
        "reference_rows": {who: {"dcs": dcs, "ccs": ccs, "ci95": {"dcs": [dcs - 0.5, dcs + 0.5], "ccs": [0.0, 2 * ccs]}}
                           for who, dcs, ccs in (("tilted_plane", 4.25, 0.0), ("ground_truth", 7.0, 3e-4),
                                                 ("ground_truth_plane", 4.5, 3e-5))},
    }


def test_table_has_reference_rows_then_one_row_per_variant_and_the_figure_is_written(tmp_path):
    results = [_result("paper", 54.0, 58.0), _result("paired", 50.0, 20.0)]
    md, csv_path = study.write_table(results, tmp_path)
    rows = list(csv.reader(csv_path.open()))
    assert [r[0] for r in rows[1:]] == ["ref: a tilted plane (the metric's floor)", "ref: ground truth",
                                        "ref: ground truth, ROI = plane (flat answer)", "ref: teacher", "paper", "paired"]
    flat = dict(zip(rows[0], rows[3], strict=True))
    assert flat["DCS"] == "4.50 [4.00, 5.00]"
    assert flat["CCS x1e-4"] == "0.30"
    assert dict(zip(rows[0], rows[4], strict=True))["DCS"] == "10.00"  # the teacher's own test-loop DCS
    paired = dict(zip(rows[0], rows[6], strict=True))
    assert paired["selectivity pp [95%]"] == "+30.0 [+27.0, +33.0]"
    assert paired["DCS chg"] == "-40.0%"
    assert paired["ROI GT AbsRel chg"] == "-50.0%"
    assert paired["real AbsRel chg"] == "+20.0%"
    assert paired["object AbsRel chg"] == "+50.0%"
    assert paired["relief kept"] == "40%"
    assert paired["steps"] == "20"  # the final checkpoint was tested
    assert all(len(row) == len(rows[0]) for row in rows)
    best = {**_result("paper", 54.0, 58.0), "steps": 200, "tested_step": 77}
    assert study._row(best)[1] == "200 (best val: 77)"  # the table says which checkpoint it scored
    assert study._step_of_checkpoint(Path("gsd-epoch=0-step=77.ckpt"), 200) == 77
    assert study._step_of_checkpoint(Path("final.ckpt"), 200) == 200
    assert "| paired |" in md.read_text()
    figure = study.plot_paint_vs_twin(results, tmp_path / "paint_vs_twin.png")
    assert figure.stat().st_size > 1000


def test_a_variants_own_arguments_reach_its_fit_and_its_test(tmp_path, monkeypatch):
    import mirage_gsd.experiments.lightning.cli as lightning_cli

    base = tmp_path / "base.yaml"
    base.write_text("trainer: {max_epochs: 1}\n")
    spec = {"base": str(base), "max_steps": 5}
    variant = {"name": "wide", "args": ["--model.backbone_args.input_size=196"]}
    folder, calls = tmp_path / "variants" / "wide", []

    def fake_cli(argv):
        calls.append(argv)
        if argv[0] == "fit":
            (folder / "checkpoints").mkdir(parents=True)
            torch.save({"state_dict": {}, "global_step": 3}, folder / "checkpoints" / "final.ckpt")
        else:
            (folder / "study_test.json").write_text(json.dumps(_result("wide", 1.0, 2.0)))

    monkeypatch.setattr(lightning_cli, "run_lightning_cli", fake_cli)
    study.run_variant(variant, spec, study.StudyOptions(out=tmp_path, world=tmp_path, max_steps=None), [])
    assert [argv[0] for argv in calls] == ["fit", "test"]
    assert all("--model.backbone_args.input_size=196" in argv for argv in calls)  # else the checkpoint refuses the test


def test_a_cached_variant_is_not_fitted_again_unless_its_configs_changed(tmp_path, monkeypatch):
    import mirage_gsd.experiments.lightning.cli as lightning_cli

    base = tmp_path / "base.yaml"
    base.write_text("trainer: {max_epochs: 1}\n")
    spec = {"base": str(base), "max_steps": 5}
    cached = tmp_path / "variants" / "paper" / "result.json"
    cached.parent.mkdir(parents=True)
    cached.write_text(json.dumps({**_result("paper", 1.0, 2.0),
                                  "fingerprint": study.variant_fingerprint({"name": "paper"}, spec, 5)}))

    def refuse(argv):
        raise AssertionError(f"a cached variant was run again: {argv[:1]}")

    monkeypatch.setattr(lightning_cli, "run_lightning_cli", refuse)
    args = study.StudyOptions(out=tmp_path, world=tmp_path, max_steps=None)
    got = study.run_variant({"name": "paper"}, spec, args, [])
    assert got["selectivity"]["paint_drop_pct"] == 1.0
    with pytest.raises(AssertionError, match="run again"):  # a variant without a result is run
        study.run_variant({"name": "other"}, spec, args, [])
    base.write_text("trainer: {max_epochs: 2}\n")  # the base changed: the cached figures are stale
    with pytest.raises(AssertionError, match="run again"):
        study.run_variant({"name": "paper"}, spec, args, [])


@pytest.mark.parametrize("name", ["world_study.yaml", "world_study_144x192.yaml"])
def test_the_shipped_study_names_unique_variants_whose_overlays_exist(name):
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    spec = study.load_study(root / "configs" / name)
    assert (root / spec["base"]).is_file()
    names = [v["name"] for v in spec["variants"]]
    assert {"paper", "no_nkp", "no_hkr"} <= set(names)
    for variant in spec["variants"]:
        for overlay in variant.get("configs", []):
            assert (root / overlay).is_file(), overlay


@pytest.mark.parametrize("overlay", ["world_study_paired.yaml", "world_study_paired_objects.yaml"])
def test_paired_overlays_reach_the_datamodule_and_the_loss(tmp_path, overlay):
    from pathlib import Path

    import yaml

    from mirage_gsd.experiments.lightning.cli import MirageCLI

    from _paths import split_benchmark

    images, manifest = split_benchmark(tmp_path)
    base = tmp_path / "tiny.yaml"
    base.write_text(yaml.safe_dump({"model": {"lora": {"r": 2, "alpha": 4}},
                                    "data": {"root": str(images), "manifest": str(manifest)},
                                    "trainer": {"accelerator": "cpu", "default_root_dir": str(tmp_path / "runs")}}))
    config = Path(__file__).resolve().parents[2] / "configs" / overlay
    cli = MirageCLI(args=["--config", str(base), "--config", str(config)], run=False)
    assert cli.datamodule.paired_twins is True
    assert cli.model.loss.weights.objects == (1.0 if "objects" in overlay else 0.0)


def test_a_study_of_cached_variants_only_writes_the_table_in_the_studys_order(tmp_path, monkeypatch):
    import mirage_gsd.experiments.lightning.cli as lightning_cli

    world, teacher, out = tmp_path / "world", tmp_path / "teacher", tmp_path / "out"
    (world / "train_twins").mkdir(parents=True)
    (world / "instances.jsonl").write_text("")
    teacher.mkdir()
    (teacher / "config.json").write_text("{}")
    base = tmp_path / "base.yaml"
    base.write_text("trainer: {max_epochs: 1}\n")
    spec = tmp_path / "study.yaml"
    spec.write_text(f"base: {base}\nmax_steps: 5\nvariants:\n  - name: first\n  - name: second\n  - name: missing\n")
    args = study.StudyOptions(study=spec, out=out, world=world, teacher=teacher, max_steps=None, only=["first", "second"])
    for name, drops in (("second", (10.0, 5.0)), ("first", (50.0, 40.0))):
        folder = out / "variants" / name
        folder.mkdir(parents=True)
        fingerprint = study.variant_fingerprint({"name": name}, study.load_study(spec), 5, study._inputs(args))
        (folder / "result.json").write_text(json.dumps({**_result(name, *drops), "fingerprint": fingerprint}))
    monkeypatch.setattr(lightning_cli, "run_lightning_cli", lambda argv: (_ for _ in ()).throw(AssertionError("ran")))
    assert study.run_world_study(args) == 0
    rows = list(csv.reader((out / "study.csv").open()))
    assert [r[0] for r in rows[5:]] == ["first", "second"]
    assert (out / "paint_vs_twin.png").exists()
    assert (out / "study.md").exists()
    (teacher / "config.json").write_text('{"hidden_size": 2}')  # another teacher: every cached variant is stale
    with pytest.raises(AssertionError, match="ran"):
        study.run_world_study(args)


@pytest.mark.slow
def test_jobs_run_variants_in_their_own_processes_and_a_failure_spares_the_others(tmp_path):
    import os

    from _study_jobs import fake_job

    base = tmp_path / "base.yaml"
    base.write_text("trainer: {max_epochs: 1}\n")
    spec = {"base": str(base), "max_steps": 5}
    args = study.StudyOptions(out=tmp_path, world=tmp_path, max_steps=None, teacher=None)
    todo = [{"name": "first"}, {"name": "broken"}, {"name": "second"}]
    failed = study.run_variants_in_parallel(todo, spec, args, [], 2, 0.0, job=fake_job)
    assert failed == ["broken"]
    results = [json.loads((tmp_path / "variants" / n / "result.json").read_text()) for n in ("first", "second")]
    assert all(r["pid"] != os.getpid() for r in results)  # fitted in worker processes
    assert all(r["threads"] == max(1, (os.cpu_count() or 1) // 2) for r in results)
    assert not (tmp_path / "variants" / "broken" / "result.json").exists()


def test_study_validation_must_divide_the_step_budget():
    from mirage_gsd.experiments.studies.world_study import budget_args, check_val_every

    assert budget_args({}, 200) == ["--trainer.max_steps=200", "--trainer.max_epochs=-1"]  # the first study: unchanged
    assert "--trainer.val_check_interval=50" in budget_args({"val_every": 50}, 200)
    with pytest.raises(ValueError, match="never scored"):
        check_val_every({"val_every": 77}, 200)


def test_the_selective_study_validates_every_trained_step_and_its_overlays_reach_the_module(tmp_path):
    import yaml

    from mirage_gsd.experiments.lightning.cli import MirageCLI

    from _paths import split_benchmark

    root = Path(__file__).resolve().parents[2]
    spec = study.load_study(root / "configs" / "world_study_selective.yaml")
    assert spec["max_steps"] % spec["val_every"] == 0
    variants = {v["name"]: v for v in spec["variants"]}
    assert {"paired", "difference", "difference_gap", "difference_gap_selective"} <= set(variants)
    images, manifest = split_benchmark(tmp_path)
    base = tmp_path / "tiny.yaml"
    base.write_text(yaml.safe_dump({"model": {"lora": {"r": 2, "alpha": 4}},
                                    "data": {"root": str(images), "manifest": str(manifest)},
                                    "trainer": {"accelerator": "cpu", "default_root_dir": str(tmp_path / "runs")}}))
    # every variant's overlays and arguments parse and say what its note says
    built = {}
    for name, variant in variants.items():
        args = ["--config", str(base), *(a for c in variant["configs"] for a in ("--config", str(root / c))), *variant.get("args", [])]
        built[name] = MirageCLI(args=args, run=False)
    assert variants["difference_gap_selective"]["args"]
    cli = built["difference_gap_selective"]
    assert cli.datamodule.paired_twins
    assert cli.datamodule.val_twins
    weights = cli.model.loss.weights
    assert (weights.difference, weights.objects, cli.model.feature_gap_weight) == (3.0, 0.5, 1.0)
    assert cli.config["checkpoint"]["monitor"] == "val/selective"
    for seed in (1, 2):  # a replicate draws the model's and the data's randomness anew
        replicate = built[f"difference_gap_seed{seed}"]
        assert replicate.config["seed_everything"] == seed
        assert replicate.datamodule.seed == seed
    assert built["gap_share_1.5"].model.feature_gap_share == 1.5
    assert built["difference_6_gap"].model.loss.weights.difference == 6.0
    assert built["difference_6_gap"].model.feature_gap_weight == 1.0
    decoder = built["gap_decoder"].model.student
    assert any(".head." in n and "lora_" in n for n, _ in decoder.named_parameters())
    embedding = built["gap_patch_embedding"].model.student
    assert any("modules_to_save" in n and p.requires_grad for n, p in embedding.named_parameters())


def test_the_table_shows_the_feature_gap_where_a_variant_measured_it():
    measured = {**_result("gap", 50.0, 20.0),
                "feature_gap": {"teacher": {"relative": 0.25, "gap": 2.0}, "student": {"relative": 0.03, "gap": 0.25},
                                "kept": 0.125}}
    assert study._row(measured)[-1] == "3.0% / 25.0% (12%)"
    assert study._row(_result("old", 50.0, 20.0))[-1] == "-"  # a result from before the column


def test_the_console_table_keeps_the_key_columns_in_80_characters_and_the_csv_keeps_all(tmp_path):
    long_name = "paired_objects_capacity_with_a_name_longer_than_the_screen"
    results = [_result("paper", 54.0, 58.0), {**_result(long_name, 50.0, 20.0), "steps": 200, "tested_step": 155}]
    lines = study.console_table(results)
    assert max(map(len, lines)) <= 80
    header = lines[2].split()
    assert header[:2] == ["variant", "ckpt"]
    assert "selectivity" in header
    assert "R²" in header
    paper = lines[3].split()
    assert paper[0] == "paper"
    assert paper[1] == "20"
    assert paper[2:4] == ["6.00", "(-40.0%)"]
    assert lines[4].split()[1] == "155"
    assert lines[4].startswith("paired_objects_")
    assert "\u2026" in lines[4]
    assert "+30.0 [+27.0,+33.0]" in lines[4]
    _, csv_path = study.write_table(results, tmp_path)
    rows = list(csv.reader(csv_path.open()))
    assert tuple(rows[0]) == study.COLUMNS
    assert len(study.COLUMNS) > len(study.CONSOLE_COLUMNS)
    assert rows[-1][0] == long_name  # the CSV keeps the full name and every column
