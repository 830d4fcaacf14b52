"""The mirage mask (mirage_gsd/gsd/mask/): labels and paired groups, the balanced loss, the gate chosen
on validation scenes, the gate's tensor ops, and `fit` / `test` of a mask config end to end."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from mirage_gsd import geometry as G
from mirage_gsd.gsd.mask.data import MaskDataModule
from mirage_gsd.gsd.mask.module import MaskModule, balanced_bce, default_mask_optimizer
from mirage_gsd.gsd.mask.network import GateSettings, MaskUNet, load_mask_network, save_mask
from mirage_gsd.world import generate_world

VIEW = (48, 64)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    from mirage_gsd.experiments.pipelines.demo import ensure_manifest

    out = tmp_path_factory.mktemp("mask_world")
    generate_world(out, scenes=16, seed=3, size=(96, 128), progress=False)
    ensure_manifest(out)
    return out


def _datamodule(world, **kwargs):
    options = {"root": str(world / "scenes"), "manifest": str(world / "instances.jsonl"),
               "negatives": [str(world / "negatives")], "batch_size": 6, "full_size": VIEW, "crop_size": VIEW,
               "crops_per_scene": 1, "negative_ratio": 1, "hflip": 0.5, "jitter": 0.0, "paired_twins": True,
               "val_twins": True, "flats": True, "depth": None}
    options.update(kwargs)
    return MaskDataModule(**options)


def test_training_groups_are_a_painting_its_twin_and_its_flat_control_with_only_the_painting_labelled(world):
    datamodule = _datamodule(world)
    datamodule.setup("fit")
    seen = 0
    for batch in datamodule.train_dataloader():
        for k in range(0, len(batch["id"]), 3):
            if batch["is_negative"][k]:
                assert batch["full_roi"][k:k + 3].sum() == 0  # three negatives: all zero
                continue
            key = batch["scene"][k]
            assert batch["scene"][k + 1] == batch["scene"][k + 2] == key
            assert batch["full_roi"][k].sum() > 0
            assert batch["full_roi"][k + 1].sum() == 0
            assert batch["full_roi"][k + 2].sum() == 0
            assert batch["crop_roi"][k + 1].sum() == 0
            assert batch["crop_roi"][k + 2].sum() == 0
            for j in (1, 2):
                torch.testing.assert_close(batch["crop_box"][k + j], batch["crop_box"][k])  # same crop and flip
            # the flat control is the painting without its paint: equal outside the ROI, different inside
            outside = batch["full_roi"][k, 0] < 0.5
            paint, flat = batch["full"][k], batch["full"][k + 2]
            assert (paint - flat).abs()[:, ~outside].mean() > 5 * (paint - flat).abs()[:, outside].mean()
            # the twin's real objects stand where the painting's ROI is (the hard negatives object_weight
            # weighs); the flat control has none
            twin_objects = batch["full_objects"][k + 1, 0] > 0.5
            assert (twin_objects & ~outside).sum() > 0.3 * (~outside).sum()
            assert batch["full_objects"][k + 2].sum() == 0
            seen += 1
    assert seen >= 3


def test_nested_real_objects_inside_a_painting_are_labelled_zero(tmp_path, write_scene):
    outer = [(10, 10), (70, 10), (70, 50), (10, 50)]
    inner = [(30, 20), (50, 20), (50, 40), (30, 40)]  # inside the outer polygon: a real object cut out of the ROI
    for key in ("00000", "00001", "00002", "00003", "00004"):
        write_scene(tmp_path / "scenes", key, [outer, inner], (80, 60))
    datamodule = MaskDataModule(root=str(tmp_path / "scenes"), batch_size=2, full_size=(60, 80), crop_size=(60, 80),
                                crops_per_scene=1, depth=None, held_out_negatives=0.0)
    datamodule.setup("fit")
    item = datamodule.train_dataset[0]
    roi = item["full_roi"][0]
    assert roi[15, 15] == 1
    assert roi[30, 40] == 0
    assert roi[5, 5] == 0


def test_held_out_negatives_are_never_trained_on_and_are_evaluated(world):
    datamodule = _datamodule(world, held_out_negatives=0.5)
    datamodule.setup("fit")
    trained = {str(path) for _, path in datamodule.train_dataset.negatives.items}
    val, test = ({str(path) for _, path in datamodule.eval_negatives[stage].items} for stage in ("val", "test"))
    assert val
    assert test
    assert not trained & (val | test)
    assert not val & test  # the gate is chosen on validation negatives, the test's false positives are others
    assert len(datamodule.val_dataloader()) == 2


def test_balanced_bce_gives_positive_and_negative_pixels_equal_weight():
    label = torch.zeros(1, 1, 20, 50)
    label[..., :2, :5] = 1  # 1% of the pixels
    logits = torch.zeros_like(label, requires_grad=True)
    balanced_bce(logits, label).backward()
    grad = logits.grad
    torch.testing.assert_close(grad[label > 0].sum().abs(), grad[label == 0].sum().abs())
    plain = torch.nn.functional.binary_cross_entropy_with_logits(torch.full_like(label, -4.0), label)
    assert balanced_bce(torch.full_like(label, -4.0), label) > 10 * plain  # "nothing is paint" is expensive


def test_the_gate_chosen_on_validation_keeps_out_a_weak_response_on_twins():
    module = MaskModule(input_size=VIEW, thresholds=(0.3, 0.5, 0.7), dilations=(1, 3), sigmas=(0.0, 1.0))
    roi = torch.zeros(1, 1, *VIEW)
    roi[..., 10:30, 10:40] = 1
    paint = 0.9 * roi + 0.02
    twin = 0.45 * roi  # the prototype's failure: a real object half-masked
    # (group, view, m, region), as validation keeps them
    seen = [("paint", "full", paint, roi), ("twin", "full", twin, roi),
            ("negative", "full", torch.full_like(roi, 0.05), torch.ones_like(roi))]
    gate, iou = module.choose_gate(seen)
    assert gate.threshold > 0.45
    assert iou > 0.8
    gate_low, _ = module.choose_gate([("paint", "full", paint, roi)])  # no twins to keep out: any floor under 0.9 will do
    assert gate_low.threshold <= 0.7


def test_soften_mask_floors_dilates_with_kornia_and_blurs():
    mask = torch.zeros(1, 1, 15, 15)
    mask[0, 0, 7, 7] = 0.8
    mask[0, 0, 2, 2] = 0.2
    hard = G.soften_mask(mask, dilation=3, sigma=0.0, floor=0.5)
    expected = torch.zeros_like(mask)
    expected[0, 0, 6:9, 6:9] = 0.8
    torch.testing.assert_close(hard, expected)
    soft = G.soften_mask(mask, dilation=3, sigma=1.0, floor=0.5)
    assert soft[0, 0, 7, 7] < 0.8
    assert soft[0, 0, 4, 7] > 0
    assert soft[0, 0, 2, 2] == 0
    torch.testing.assert_close(soft.sum(), hard.sum(), rtol=0.02, atol=0)  # a blur moves mass, keeps it
    with pytest.raises(ValueError, match="dilation"):
        G.soften_mask(mask, dilation=2)


def test_a_hard_gate_is_one_wherever_the_mask_passes_its_floor():
    mask = torch.zeros(1, 1, 15, 15)
    mask[0, 0, 7, 7] = 0.6
    mask[0, 0, 2, 2] = 0.2
    hard = G.soften_mask(mask, dilation=3, sigma=0.0, floor=0.5, hard=True)
    expected = torch.zeros_like(mask)
    expected[0, 0, 6:9, 6:9] = 1.0  # the student wholly, not 0.6 of it
    torch.testing.assert_close(hard, expected)


def test_a_mask_saved_before_hard_gates_loads_with_a_soft_gate(tmp_path):
    from safetensors.torch import load_file, save_file

    network = MaskUNet(widths=(4, 8), input_size=(24, 32))
    network.set_gate(GateSettings(0.6, 5, 2.0, hard=True))
    assert load_mask_network(save_mask(network, tmp_path / "new")).gate == GateSettings(0.6, 5, 2.0, True)
    folder = save_mask(network, tmp_path / "old")
    weights = load_file(str(folder / "model.safetensors"))
    weights["gate_settings"] = torch.tensor([0.6, 5.0, 2.0], dtype=torch.float64)  # the three values of old files
    save_file(weights, str(folder / "model.safetensors"))
    config = json.loads((folder / "config.json").read_text())
    del config["gate"]["hard"]
    (folder / "config.json").write_text(json.dumps(config))
    assert load_mask_network(folder).gate == GateSettings(0.6, 5, 2.0, False)


def test_object_weight_shifts_the_negatives_weight_onto_real_objects():
    label = torch.zeros(1, 1, 4, 8)
    label[..., :, :2] = 1
    objects = torch.zeros_like(label)
    objects[..., :, 6:] = 1
    logits = torch.zeros_like(label)
    logits[..., :, 6:] = 3.0  # confident paint on the real object: the loss should care more
    plain = balanced_bce(logits, label)
    torch.testing.assert_close(balanced_bce(logits, label, objects, 1.0), plain)
    assert balanced_bce(logits, label, objects, 4.0) > plain
    logits_off = torch.zeros_like(label)
    logits_off[..., :, 2:4] = 3.0  # the same error on a plain negative pixel now weighs less
    assert balanced_bce(logits_off, label, objects, 4.0) < balanced_bce(logits_off, label)


def test_gated_blend_is_teacher_outside_and_student_inside():
    teacher, student = torch.rand(2, 1, 8, 10), torch.rand(2, 1, 8, 10)
    gate = torch.zeros(2, 1, 4, 5)
    gate[..., :, :2] = 1
    out = G.gated_blend(teacher, student, gate)
    torch.testing.assert_close(out[..., :, :3], student[..., :, :3])
    torch.testing.assert_close(out[..., :, 5:], teacher[..., :, 5:])


MASK_CLASSES = {"model": "mirage_gsd.gsd.mask.module.MaskModule", "data": "mirage_gsd.gsd.mask.data.MaskDataModule"}


def _built(argv: list[str]):
    """The LightningCLI of ``argv`` with its model, data, callbacks and trainer built, nothing run."""
    from mirage_gsd.experiments.lightning.cli import MirageCLI
    from mirage_gsd.experiments.lightning.parsing import parser_kwargs

    class Built(MirageCLI):
        def fit(self, model, datamodule=None, **kwargs):
            return None

    return Built(args=argv, parser_kwargs=parser_kwargs(), save_config_kwargs={"overwrite": True},
                 auto_configure_optimizers=False)


def _mask_config(world, folder, **sections) -> Path:
    config = {"model": {"class_path": MASK_CLASSES["model"], "init_args": {"widths": [4, 8], "input_size": list(VIEW)}},
              "data": {"class_path": MASK_CLASSES["data"],
                       "init_args": {"root": str(world / "scenes"), "manifest": str(world / "instances.jsonl"),
                                     "batch_size": 6, "full_size": list(VIEW), "crop_size": list(VIEW), "depth": None}},
              "trainer": {"accelerator": "cpu", "default_root_dir": str(folder / "run"), "logger": False}, **sections}
    path = folder / "mask.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def test_the_model_class_picks_the_mask_task_and_its_checkpoint_rule(world, tmp_path):
    """A config naming the mask's classes builds them with the mask's own checkpoint rule (highest
    val/mask_iou, mask-*.ckpt), its pictures and no GSD teacher/student panels; what the config sets
    itself stays its own, and the run's saved config says what ran."""
    from mirage_gsd.callbacks.mask_pictures import MaskPictures
    from mirage_gsd.callbacks.run import RunCheckpoint
    from mirage_gsd.callbacks.val_images import ValidationImages

    cli = _built(["fit", "--config", str(_mask_config(world, tmp_path))])
    assert type(cli.model) is MaskModule
    assert type(cli.datamodule) is MaskDataModule
    (checkpoint,) = [c for c in cli.trainer.callbacks if isinstance(c, RunCheckpoint)]
    assert (checkpoint.monitor, checkpoint.mode, checkpoint.filename) == ("val/mask_iou", "max", "mask-{epoch}-{step}")
    assert sum(isinstance(c, MaskPictures) for c in cli.trainer.callbacks) == 1
    assert [c.count for c in cli.trainer.callbacks if isinstance(c, ValidationImages)] == [0]
    assert cli.config.fit.checkpoint.monitor == "val/mask_iou"  # what SaveConfigCallback writes
    # the mask's own defaults, not the GSD defaults of the model class it replaced
    assert cli.model.optimizer_factory is default_mask_optimizer
    # what the command line sets wins, GSD's own values included
    own = _built(["fit", "--config", str(_mask_config(world, tmp_path)), "--checkpoint.monitor=val/mask_recall",
                  "--checkpoint.mode=min", "--checkpoint.filename=gsd-{epoch}-{step}"])
    (checkpoint,) = [c for c in own.trainer.callbacks if isinstance(c, RunCheckpoint)]
    assert (checkpoint.monitor, checkpoint.mode, checkpoint.filename) == ("val/mask_recall", "min", "gsd-{epoch}-{step}")


@pytest.mark.parametrize(("argv", "expected"), [
    (["--data.class_path=mirage_gsd.gsd.data.datamodule.MirageDataModule"],
     "data.class_path: mirage_gsd.gsd.data.datamodule.MirageDataModule is not the data MaskModule trains on; use "
     "data: {class_path: mirage_gsd.gsd.mask.data.MaskDataModule"),
    (["--model=lightning.pytorch.demos.boring_classes.BoringModel"],
     "model.class_path: lightning.pytorch.demos.boring_classes.BoringModel is not a model this command runs"),
])
def test_a_model_beside_the_other_tasks_data_or_neither_task_is_refused_in_one_line(world, tmp_path, argv, expected):
    config = _mask_config(world, tmp_path)
    with pytest.raises(ValueError) as refused:
        _built(["fit", "--config", str(config), *argv])
    assert str(refused.value).startswith(expected)
    assert "\n" not in str(refused.value)


def test_a_task_key_of_the_earlier_configs_is_refused_saying_what_to_write(tmp_path):
    """``task: mask`` (a config's key, or ``--task``) picked the mask before the classes did: no
    silent alias, one line naming the file and the classes to write instead."""
    old = tmp_path / "old_mask.yaml"
    old.write_text(yaml.safe_dump({"task": "mask", "model": {"widths": [4, 8]}}))
    with pytest.raises(ValueError) as refused:
        _built(["fit", "--config", str(old)])
    message = str(refused.value)
    assert message.startswith(f"{old}: task: mask is no longer a key")
    assert "\n" not in message
    assert f"model: {{class_path: {MASK_CLASSES['model']}" in message
    assert f"data: {{class_path: {MASK_CLASSES['data']}" in message
    with pytest.raises(ValueError, match=r"^--task: mask is no longer a flag: name the mask's classes"):
        _built(["fit", "--task=mask"])
    with pytest.raises(ValueError, match=r"^--task: gsd is no longer a flag: .* one without class_path is GSD$"):
        _built(["fit", "--task", "gsd"])


def test_mask_folder_round_trip_keeps_weights_and_gate(tmp_path):
    network = MaskUNet(widths=(4, 8), input_size=(24, 32))
    network.set_gate(GateSettings(0.6, 5, 2.0))
    save_mask(network, tmp_path / "mirage_mask")
    again = load_mask_network(tmp_path / "mirage_mask")
    images = torch.rand(2, 3, 30, 40)
    torch.testing.assert_close(again.probability(images), network.eval().probability(images))
    assert again.gate == GateSettings(0.6, 5, 2.0)
    with pytest.raises(ValueError, match="not a mirage mask folder"):
        load_mask_network(tmp_path)


def test_fit_then_test_of_a_mask_config(world, tmp_path):
    from mirage_gsd.experiments.lightning.cli import run_lightning_cli
    from mirage_gsd.io import read_checkpoint

    repo = Path(__file__).resolve().parents[3]
    config = yaml.safe_load((repo / "configs" / "mask_world.yaml").read_text())
    assert (config["model"]["class_path"], config["data"]["class_path"]) == (MASK_CLASSES["model"], MASK_CLASSES["data"])
    config["model"]["init_args"]["input_size"] = list(VIEW)
    config["model"]["init_args"]["widths"] = [4, 8]
    config["data"]["init_args"].update(root=str(world / "scenes"), manifest=str(world / "instances.jsonl"),
                          negatives=[str(world / "negatives")], batch_size=6, full_size=list(VIEW),
                          crop_size=list(VIEW), held_out_negatives=0.5)
    config["trainer"].update(max_epochs=1, check_val_every_n_epoch=1, default_root_dir=str(tmp_path / "run"),
                             logger=False, enable_progress_bar=False)
    path = tmp_path / "mask.yaml"
    path.write_text(yaml.safe_dump(config))
    cli = run_lightning_cli(["fit", "--config", str(path)])
    chosen = cli.model.last_results["val"]["gate"]
    checkpoints = sorted((tmp_path / "run" / "checkpoints").glob("mask-*.ckpt"))
    assert len(checkpoints) == 1
    record = read_checkpoint(checkpoints[0])["mirage_mask"]
    assert record["gate"] == chosen
    assert record["widths"] == [4, 8]
    assert load_mask_network(checkpoints[0]).gate == GateSettings(**chosen)
    people = tmp_path / "people"  # held-out real people: a negative image with a pedestrian mask
    (people / "masks").mkdir(parents=True)
    (people / "images").mkdir()
    negative = sorted((world / "negatives").glob("*.png"))[0]
    (people / "images" / "p1.png").write_bytes(negative.read_bytes())
    pedestrian = np.zeros((96, 128), np.uint8)
    pedestrian[20:80, 40:60] = 1
    import cv2

    cv2.imwrite(str(people / "masks" / "p1_mask.png"), pedestrian)
    run_lightning_cli(["test", "--config", str(path), "--ckpt_path", str(checkpoints[0]),
                       "--model.results_dir", str(tmp_path / "results"), "--data.people", str(people)])
    table = json.loads((tmp_path / "results" / "mirage_mask_test.json").read_text())
    assert table["gate"] == chosen
    assert table["gate_chosen_on"] == "validation scenes"
    for key in ("iou", "recall", "precision", "twin_mean", "twin_share", "flat_mean", "negative_mean", "people_mean"):
        assert np.isfinite(table[key]), key
    # the mask predicts through GSD, and a checkpoint meets only its own task's model: one line each
    with pytest.raises(ValueError, match=r"^predict: a mask config predicts through GSD: python -m mirage_gsd predict "
                                         r"--config GSD\.yaml --model\.mask MASK\.ckpt"):
        run_lightning_cli(["predict", "--config", str(path), "--ckpt_path", str(checkpoints[0])])
    with pytest.raises(ValueError, match=rf"^ckpt_path: {checkpoints[0]} is a mirage mask checkpoint but the config's "
                                         r"model is mirage_gsd\.gsd\.module\.GSDModule; give the config it was trained with"):
        run_lightning_cli(["test", "--ckpt_path", str(checkpoints[0])])


@pytest.mark.parametrize("name", ["mask_world.yaml", "mask_3d_mirage.yaml"])
def test_the_shipped_mask_configs_parse_as_mask_tasks(name, capsys):
    from mirage_gsd.experiments.lightning.cli import run_lightning_cli

    config = Path(__file__).resolve().parents[3] / "configs" / name
    with pytest.raises(SystemExit) as done:  # --print_config parses every option and exits
        run_lightning_cli(["fit", "--config", str(config), "--print_config"])
    assert done.value.code in (0, None)
    printed = yaml.safe_load(capsys.readouterr().out)
    assert (printed["model"]["class_path"], printed["data"]["class_path"]) == (MASK_CLASSES["model"], MASK_CLASSES["data"])
    # printed with the mask's own defaults: the parse that prints is the one with the task's defaults
    checkpoint = printed["checkpoint"]
    assert (checkpoint["monitor"], checkpoint["mode"], checkpoint["filename"]) == ("val/mask_iou", "max", "mask-{epoch}-{step}")
    assert printed["val_images"]["count"] == 0
    with pytest.raises(SystemExit) as done:
        run_lightning_cli(["fit", "--config", str(config), "--help"])
    assert done.value.code in (0, None)
    shown = " ".join(capsys.readouterr().out.split())
    assert "--model.help" in shown
    assert "val/mask_iou" in shown
    assert "val/student/dcs" not in shown


@pytest.mark.parametrize(("tamper", "expected"), [
    (lambda config, folder: ["not", "a", "mapping"], "not a mapping"),
    (lambda config, folder: {**config, "widths": [10 ** 9, 8]}, "widths must be"),
    (lambda config, folder: {**config, "input_size": [24]}, "input_size must be"),
    (lambda config, folder: {**config, "gate": {"dilation": "wide"}}, "gate.dilation"),
    (lambda config, folder: {**config, "class_path": "os.system"}, "unknown mask config key 'class_path'"),
    (lambda config, folder: {**config, "widths": [4, 16]}, "has shape"),  # weights of another network
])
def test_a_strangers_mask_folder_is_refused_in_one_line_naming_the_file(tmp_path, tamper, expected):
    """A mask folder is a file from someone else: its config is checked as data before a network
    is built (a width of 10^9 would take the machine down), its tensors against that network."""
    folder = save_mask(MaskUNet(widths=(4, 8), input_size=(24, 32)), tmp_path / "mirage_mask")
    config_file = folder / "config.json"
    config_file.write_text(json.dumps(tamper(json.loads(config_file.read_text()), folder)))
    with pytest.raises(ValueError, match=expected) as caught:
        load_mask_network(folder, option="--model.mask")
    message = str(caught.value)
    assert message.startswith("--model.mask: ")
    assert str(folder) in message
    assert "\n" not in message


def test_a_mask_checkpoint_with_a_foreign_record_is_refused(tmp_path):
    from mirage_gsd.gsd.mask.network import check_mask_config

    with pytest.raises(ValueError, match="unknown architecture"):
        check_mask_config({"architecture": "transformer"}, "K.ckpt")
    ckpt = tmp_path / "K.ckpt"
    torch.save({"mirage_mask": {"widths": [4, 8], "input_size": [24, 32]}, "state_dict": {"network.x": torch.ones(1)}},
               ckpt)
    with pytest.raises(ValueError, match="lack|unknown tensor") as caught:
        load_mask_network(ckpt)
    assert str(ckpt) in str(caught.value)


def test_the_mask_views_studys_fit_commands_parse_with_the_mask_config(capsys, monkeypatch):
    """Each design of configs/mask_views.yaml is a `fit` of configs/mask_world.yaml with its own
    options: they reach the mask's model under its class (printed, not trained)."""
    from mirage_gsd.experiments.lightning.cli import run_lightning_cli
    from mirage_gsd.experiments.studies.mask_views import fit_command, load_views_study

    root = Path(__file__).resolve().parents[3]
    monkeypatch.chdir(root)  # the study names its config from the repository's root, as `make` runs it
    study = load_views_study(root / "configs" / "mask_views.yaml")
    (zoom,) = [design for design in study["designs"] if design["name"] == "zoom"]
    command = fit_command(study, zoom, 7, Path("runs/views"))
    assert command[:4] == ["python", "-m", "mirage_gsd", "fit"]
    with pytest.raises(SystemExit) as done:
        run_lightning_cli([*command[3:], "--print_config"])
    assert done.value.code in (0, None)
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed["model"]["class_path"] == MASK_CLASSES["model"]
    assert printed["seed_everything"] == 7
    assert (printed["model"]["init_args"]["zoom_out"], printed["model"]["init_args"]["zoom_in"]) == (0.5, 0.25)
