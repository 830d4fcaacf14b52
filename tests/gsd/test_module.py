"""GSDModule through the LightningCLI: fit (fast_dev_run), test from its checkpoint, every ablation."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml

from mirage_gsd.gsd.lora import is_lora_parameter
from mirage_gsd.gsd.module import GSDModule

from _paths import run_cli, split_benchmark

REPO = Path(__file__).resolve().parents[2]
ABLATIONS = sorted((REPO / "configs" / "ablations").glob("*.yaml"))


@pytest.fixture(scope="module")
def tiny_setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("gsd")
    images, manifest = split_benchmark(root)
    negatives = root / "negatives"
    negatives.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(negatives / f"street_{i}.png"), rng.integers(0, 255, (60, 80, 3), dtype=np.uint8))
    config = {
        "model": {"backbone": "dpt_dinov2", "lora": {"r": 4, "alpha": 8}},
        "data": {
            "root": str(images),
            "manifest": str(manifest),
            "negatives": [str(negatives)],
            "batch_size": 2,
            "full_size": [42, 56],
            "crop_size": [42, 56],
        },
        "trainer": {"accelerator": "cpu", "default_root_dir": str(root / "runs"), "enable_model_summary": False},
    }
    path = root / "tiny.yaml"
    path.write_text(yaml.safe_dump(config))
    return root, path


@pytest.fixture(scope="module")
def fitted_and_tested(tiny_setup):
    """A fast_dev_run fit, then a test from its checkpoint, both through the CLI; the checkpoint."""
    root, config = tiny_setup
    run_cli(["fit", "--config", str(config), "--trainer.fast_dev_run=true"])
    final = root / "runs" / "checkpoints" / "final.ckpt"
    assert final.exists()
    run_cli(["test", "--config", str(config), "--ckpt_path", str(final)])
    return final


def test_fit_fast_dev_run_then_test_from_its_checkpoint(tiny_setup, fitted_and_tested):
    root, _ = tiny_setup
    final = fitted_and_tested
    checkpoint = torch.load(final, map_location="cpu", weights_only=True)
    keys = list(checkpoint["state_dict"])
    assert keys
    assert all(is_lora_parameter(k) or k.startswith("loss.gate.") for k in keys)
    assert any(k.startswith("loss.gate.") for k in keys)
    assert any(is_lora_parameter(k) for k in keys)

    tables = sorted((root / "runs").rglob("mirage_test.json"))
    assert tables, "the test loop wrote no table"
    table = json.loads(tables[-1].read_text())
    for who in ("student", "teacher"):
        assert table[who]["n"] == 4  # the 4 test instances of the one test scene
        for key in ("d_cluster", "d_avg", "dcs", "D_cluster", "D_avg", "ccs", "bg_r2"):
            assert np.isfinite(table[who][key]), (who, key)
    assert set(table["delta_pct"]) >= {"dcs", "ccs"}
    assert table["prediction_size"] == [42, 56]
    # the CLI attaches the second-order-space plot: it lies beside the table it belongs to
    assert tables[-1].with_name("mirage_test_second_order.png").stat().st_size > 10_000


@pytest.mark.parametrize("ablation", ABLATIONS, ids=[p.stem for p in ABLATIONS])
def test_every_ablation_config_runs_one_step(tiny_setup, ablation):
    from mirage_gsd.experiments.lightning.cli import run_lightning_cli

    root, config = tiny_setup
    overlay = yaml.safe_load(ablation.read_text())["model"]
    cli = run_lightning_cli(["fit", "--config", str(config), "--config", str(ablation), "--trainer.fast_dev_run=true",
                             f"--trainer.default_root_dir={root / ablation.stem}"])  # a run folder each: a finished run is kept
    assert cli.trainer.global_step == 1
    assert list(cli._subcommand_parsers) == ["fit"]  # the other three subcommands' parsers are never built
    # the overlay really reaches the module that trained: weights, loss mode and finetuning mode as written
    if "loss" in overlay:
        args = overlay["loss"]["init_args"]
        for key, value in args["weights"].items():
            assert getattr(cli.model.loss.weights, key) == value, key
        assert cli.model.loss.mode == args["mode"]
    if "finetune" in overlay:
        assert cli.model.finetune == overlay["finetune"]
        assert not any(is_lora_parameter(n) for n, _ in cli.model.named_parameters())


def test_paper_recipe_parses():
    # parse only: instantiating would load the real DAv2-L weights
    from jsonargparse import ArgumentParser

    parser = ArgumentParser()
    parser.add_class_arguments(GSDModule, "model")
    recipe = yaml.safe_load((REPO / "configs" / "dav2_large_gsd.yaml").read_text())
    parsed = parser.parse_object({"model": recipe["model"]})
    assert parsed.model.lora.r == 16
    assert parsed.model.lora.alpha == 32
    assert parsed.model.loss.init_args.weights.plane == 0.4
    assert recipe["trainer"]["gradient_clip_val"] == 1.0
    assert recipe["data"]["batch_size"] == 8


def tiny_batch(batch=2, size=(42, 56)):
    h, w = size
    roi = torch.zeros(batch, 1, h, w)
    roi[:, :, 10:30, 15:40] = 1
    return {
        "full": torch.rand(batch, 3, h, w),
        "crop": torch.rand(batch, 3, h, w),
        "full_roi": roi,
        "crop_roi": roi,
        "full_instances": roi.clone(),
        "crop_instances": roi.clone(),
        "is_negative": torch.tensor([False, True]),
    }


@pytest.mark.parametrize("finetune", ["lora", "encoder", "decoder"])
def test_gradients_reach_only_what_the_mode_trains(finetune):
    torch.manual_seed(0)
    module = GSDModule(finetune=finetune)
    loss = module.training_step(tiny_batch(), 0)
    loss.backward()
    trained = {n for n, p in module.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert trained, "no gradient reached any parameter"
    encoder = {id(p) for p in module.student.encoder_parameters()}
    decoder = {id(p) for p in module.student.decoder_parameters()}
    for name, parameter in module.named_parameters():
        if name not in trained:
            continue
        if name.startswith("loss.gate."):
            continue
        if finetune == "lora":
            assert is_lora_parameter(name), name
        elif finetune == "encoder":
            assert id(parameter) in encoder, name
        else:
            assert id(parameter) in decoder, name
    assert any(n.startswith("loss.gate.") for n in trained)
    assert not any(n.startswith("teacher.") for n in trained)


def test_the_test_loop_and_probe_of_saved_predictions_agree(tiny_setup, fitted_and_tested, tmp_path):
    """The Lightning test loop and `probe` (predictions saved, then scored like `score`) give one number."""
    from mirage_gsd.benchmark.probe import run_probe
    from mirage_gsd.inference.probe_loader import probe_network

    root, _ = tiny_setup
    final = fitted_and_tested
    (newest,) = (root / "runs").rglob("mirage_test.json")  # the one test of the checkpoint
    table = json.loads(newest.read_text())
    models = tmp_path / "models.yaml"
    models.write_text(yaml.safe_dump([
        {"name": "teacher", "kind": "checkpoint", "path": str(final), "who": "teacher"},
        {"name": "student", "kind": "checkpoint", "path": str(final), "who": "student"},
    ]))
    probe = run_probe(root / "instances.jsonl", models, tmp_path / "probe", size=(42, 56), panels=0,
                      load_checkpoint=probe_network)
    by_name = {entry["name"]: entry for entry in probe["models"]}
    for who in ("teacher", "student"):
        scores = by_name[who]["scores"]
        for key in ("dcs", "ccs"):
            assert scores[key] == pytest.approx(table[who][key], rel=1e-6), (who, key)
