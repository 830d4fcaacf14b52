"""Export: the merged backbone, reloaded by plain transformers/diffusers, equals the unmerged student.

Also the whole loop through the CLI for every built-in backbone: fit (fast_dev_run), test from the
written checkpoint, export that checkpoint.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
import yaml
from lightning.pytorch import Trainer

from mirage_gsd.cli import main
from mirage_gsd.gsd.lora import LoRASettings
from mirage_gsd.gsd.module import GSDModule
from mirage_gsd.inference.export import EXPORT_RECORD, export_checkpoint, saved_tensor_names

from _paths import run_cli, split_benchmark

BUILT_INS = ("dpt_dinov2", "zoedepth", "unet_diffusion")
# what each adapter predicts, from the models' definitions (relative Depth-Anything: disparity)
PREDICTION_TYPE = {"dpt_dinov2": "disparity", "zoedepth": "depth", "unet_diffusion": "depth"}
TOLERANCE = 1e-4


def tiny_module(backbone: str, finetune: str = "lora") -> GSDModule:
    # a tiny dpt_dinov2 draws its random base from the global RNG: seed it so export rebuilds the same one
    torch.manual_seed(0)
    return GSDModule(backbone=backbone, finetune=finetune, lora=LoRASettings(r=4, alpha=8))


def perturb_trained(module: GSDModule, std: float = 0.2) -> None:
    """Move every trained student tensor off its init (peft's lora_B starts at zero: merged == unmerged)."""
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for parameter in module.student.parameters():
            if parameter.requires_grad:
                parameter.add_(torch.randn(parameter.shape, generator=generator) * std)


def save_checkpoint(module: GSDModule, path: Path) -> Path:
    trainer = Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
                      enable_model_summary=False)
    trainer.strategy.connect(module)
    trainer.save_checkpoint(path)
    return path


def probe_images(batch: int = 2, size: tuple[int, int] = (48, 72)) -> torch.Tensor:
    return torch.rand(batch, 3, *size, generator=torch.Generator().manual_seed(5))


def plain_outputs(backbone: str, folder: Path, student, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(output of the exported folder loaded by the library alone, the unmerged student's on the same input)."""
    if backbone in ("dpt_dinov2", "zoedepth"):
        from transformers import DepthAnythingForDepthEstimation, ZoeDepthForDepthEstimation

        library_class = DepthAnythingForDepthEstimation if backbone == "dpt_dinov2" else ZoeDepthForDepthEstimation
        pixels = student.preprocess(images)
        pixels = pixels[0] if isinstance(pixels, tuple) else pixels  # zoedepth also returns its padding
        plain = library_class.from_pretrained(folder).eval()
        return plain(pixel_values=pixels).predicted_depth, student.model(pixel_values=pixels).predicted_depth
    from diffusers import AutoencoderKL, UNet2DConditionModel

    unet = UNet2DConditionModel.from_pretrained(folder, subfolder="unet").eval()
    vae = AutoencoderKL.from_pretrained(folder, subfolder="vae").eval()
    text = torch.load(folder / "empty_text_embedding.pt", weights_only=True)
    pixels = images * 2 - 1
    latent = torch.cat([vae.encode(pixels).latent_dist.mean] * 2, dim=1)  # image + depth latent channels
    timestep = torch.full((images.shape[0],), 999)
    got = unet(latent, timestep, encoder_hidden_states=text.expand(images.shape[0], -1, -1)).sample
    expected_latent = torch.cat([student.vae.encode(pixels).latent_dist.mean] * 2, dim=1)
    expected = student.model(expected_latent, timestep, encoder_hidden_states=student.empty_text_embedding.expand(
        images.shape[0], -1, -1)).sample
    return got, expected


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    """Per built-in backbone: (perturbed unmerged module, export folder, export record)."""
    root = tmp_path_factory.mktemp("export")
    made = {}
    for backbone in BUILT_INS:
        module = tiny_module(backbone)
        perturb_trained(module)
        ckpt = save_checkpoint(module, root / f"{backbone}.ckpt")
        torch.manual_seed(0)  # the same random base as tiny_module's
        record = export_checkpoint(ckpt, root / backbone)
        made[backbone] = (module.eval(), root / backbone, record)
    return made


def within_tolerance(got: torch.Tensor, expected: torch.Tensor) -> bool:
    # float32 rounding of the merged weights is relative: metric depth in metres gets a wider band
    return got.shape == expected.shape and float((got - expected).abs().max()) < TOLERANCE * max(1.0, float(expected.abs().max()))


def assert_adapted(module: GSDModule, images: torch.Tensor) -> None:
    """The trained tensors move the prediction far beyond the tolerance: equality is not the base twice."""
    with torch.no_grad():
        student, teacher = module.student(images), module.teacher(images)
    assert (student - teacher).abs().max() > 50 * TOLERANCE * max(1.0, float(student.abs().max()))


@pytest.mark.parametrize("backbone", BUILT_INS)
def test_plain_library_model_equals_the_unmerged_student(exports, backbone):
    module, folder, record = exports[backbone]
    images = probe_images()
    with torch.no_grad():
        got, expected = plain_outputs(backbone, folder, module.student, images)
    assert within_tolerance(got, expected)
    assert_adapted(module, images)
    assert record["max_abs_diff"] < TOLERANCE * max(1.0, record["prediction_scale"])
    assert record["reload"]["max_abs_diff"] < TOLERANCE * max(1.0, record["prediction_scale"])


@pytest.mark.parametrize("backbone", BUILT_INS)
def test_export_folder_holds_no_adapter_and_no_gate(exports, backbone):
    _, folder, record = exports[backbone]
    names = saved_tensor_names(folder)
    assert names
    assert not [n for n in names if "lora" in n.lower() or "gate" in n.lower()]
    for config in folder.rglob("config.json"):
        assert "auto_map" not in json.loads(config.read_text())  # no custom code to import
    stored = json.loads((folder / EXPORT_RECORD).read_text())
    assert stored == json.loads(json.dumps(record))
    assert stored["backbone"] == backbone
    assert stored["prediction_type"] == PREDICTION_TYPE[backbone]
    assert stored["gate_exported"] is False
    assert stored["reload"]["backbone_args"]["pretrained"] == str(folder)


@pytest.mark.slow
def test_exports_load_without_importing_mirage_gsd(plain_process):
    assert not plain_process["api exports"], plain_process["api exports"]


@pytest.mark.parametrize(("backbone", "finetune"), [("dpt_dinov2", "encoder"), ("zoedepth", "decoder")])
def test_finetuned_group_is_saved_as_it_is(tmp_path, backbone, finetune):
    module = tiny_module(backbone, finetune)
    perturb_trained(module, std=0.01)
    ckpt = save_checkpoint(module, tmp_path / "finetuned.ckpt")
    torch.manual_seed(0)
    record = export_checkpoint(ckpt, tmp_path / "export")
    images = probe_images()
    with torch.no_grad():
        got, expected = plain_outputs(backbone, tmp_path / "export", module.eval().student, images)
    assert within_tolerance(got, expected)
    assert_adapted(module, images)
    assert record["max_abs_diff"] == 0.0  # nothing to merge
    assert record["reload"]["max_abs_diff"] < TOLERANCE * max(1.0, record["prediction_scale"])
    assert record["finetune"] == finetune


def test_export_refuses_a_checkpoint_of_other_adapters(tmp_path):
    ckpt = save_checkpoint(tiny_module("zoedepth"), tmp_path / "r4.ckpt")
    config = tmp_path / "r8.yaml"
    config.write_text(yaml.safe_dump({"model": {"backbone": "zoedepth", "lora": {"r": 4, "alpha": 8, "include_attention": True}}}))
    with pytest.raises(KeyError, match="trained tensors missing"):
        export_checkpoint(ckpt, tmp_path / "out", config=config)


# --- the CLI loop per backbone, in a clone-like folder with relative paths ----------------------


def _fit_test_export(clone: Path, backbone: str) -> dict:
    """In ``clone`` (the working directory): save a tiny base, fit fast_dev_run on it, test, export."""
    from mirage_gsd.registry import create_backbone

    torch.manual_seed(0)
    create_backbone(backbone).save_pretrained(str(clone / "base" / backbone))
    config = {
        "model": {"backbone": backbone, "backbone_args": {"pretrained": f"base/{backbone}"}, "lora": {"r": 4, "alpha": 8}},
        "data": {"root": "data/images", "manifest": "data/instances.jsonl", "batch_size": 2,
                 "full_size": [42, 56], "crop_size": [42, 56]},
        "trainer": {"accelerator": "cpu", "default_root_dir": f"runs/{backbone}", "enable_model_summary": False},
    }
    (clone / f"{backbone}.yaml").write_text(yaml.safe_dump(config))
    run_cli(["fit", "--config", f"{backbone}.yaml", "--trainer.fast_dev_run=true"])
    final = Path("runs", backbone, "checkpoints", "final.ckpt")

    # one AdamW step barely moves lora_B: make the merge matter before testing and exporting
    checkpoint = torch.load(final, map_location="cpu", weights_only=True)
    generator = torch.Generator().manual_seed(3)
    for key, value in checkpoint["state_dict"].items():
        if ".lora_B." in key:
            checkpoint["state_dict"][key] = torch.randn(value.shape, generator=generator) * 0.05
    torch.save(checkpoint, final)
    run_cli(["test", "--config", f"{backbone}.yaml", "--ckpt_path", str(final)])  # the card quotes this file's scores
    run_cli(["export", "--ckpt_path", str(final), "--out", f"exports/{backbone}"])
    return {"ckpt": final, "export": Path("exports", backbone), "base": Path("base", backbone),
            "hparams": checkpoint["hyper_parameters"]}


@pytest.fixture(scope="module")
def clone(tmp_path_factory):
    """A clone-like folder after fit/test/export of every built-in (data, bases, runs, exports, all relative)."""
    root = tmp_path_factory.mktemp("clone")
    split_benchmark(root / "data")
    made = {}
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(root)
        for backbone in BUILT_INS:
            made[backbone] = _fit_test_export(root, backbone)
    return root, made


@pytest.mark.parametrize("backbone", BUILT_INS)
def test_cli_fit_test_export(clone, backbone):
    root, made = clone
    run = made[backbone]
    table = json.loads(sorted((root / "runs" / backbone).rglob("mirage_test.json"))[-1].read_text())
    assert table["student"]["n"] == table["teacher"]["n"] == 4  # the one test scene's 4 crops
    assert all(torch.isfinite(torch.tensor(table[who]["dcs"])) for who in ("student", "teacher"))
    assert run["hparams"]["backbone_args"]["pretrained"] == f"base/{backbone}"  # as given, not absolute

    record = json.loads((root / run["export"] / EXPORT_RECORD).read_text())
    assert record["backbone"] == backbone
    assert record["base_model"] == f"base/{backbone}"
    band = TOLERANCE * max(1.0, record["prediction_scale"])
    assert record["max_abs_diff"] < band
    assert record["reload"]["max_abs_diff"] < band
    # nothing in the export points at the folder the clone happens to be in
    text_files = [f for f in (root / run["export"]).rglob("*") if f.suffix in (".json", ".md", ".txt", ".yaml")]
    assert text_files  # the export's record and card at least
    for text_file in text_files:
        assert str(root.resolve()) not in text_file.read_text(), text_file
    assert record["source_checkpoint"] == run["ckpt"].as_posix()

    card = (root / run["export"] / "README.md").read_text()
    assert f"base/{backbone}" in card
    assert "LoRA r=4, alpha=8" in card
    assert "mirage_test.json" in card
    assert "CCS x1e-4" in card
    assert "data/images" in card  # the run's LightningCLI config
    adapter_config = json.loads((root / run["export"] / "adapter" / "adapter_config.json").read_text())
    assert adapter_config["base_model_name_or_path"] == f"base/{backbone}"
    assert adapter_config["r"] == 4


def _expected_outputs(root: Path, made: dict) -> Path:
    """The unmerged students' outputs on fixed inputs, saved for a process that never imports mirage_gsd."""
    from mirage_gsd.inference.checkpoint import load_module

    expected = {}
    images = probe_images(1, (48, 72))
    with pytest.MonkeyPatch.context() as patch, torch.no_grad():
        patch.chdir(root)
        for backbone, run in made.items():
            student = load_module(run["ckpt"]).student
            if backbone == "unet_diffusion":
                latent = torch.randn(1, 8, 12, 16, generator=torch.Generator().manual_seed(2))
                timestep = torch.tensor([999])
                unet_output = student.model(latent, timestep, encoder_hidden_states=student.empty_text_embedding).sample
                expected[backbone] = {"images": images, "prediction": student(images), "latent": latent,
                                      "unet_output": unet_output, "resolution": student.processing_resolution}
            else:
                pixels = student.preprocess(images)
                pixels = pixels[0] if isinstance(pixels, tuple) else pixels
                expected[backbone] = {"pixels": pixels, "depth": student.model(pixel_values=pixels).predicted_depth}
    torch.save(expected, root / "expected.pt")
    return root / "expected.pt"


API_EXPORTS = textwrap.dedent("""
    import sys
    from transformers import AutoModelForDepthEstimation
    from diffusers import AutoencoderKL, UNet2DConditionModel
    for name in ("dpt_dinov2", "zoedepth"):
        AutoModelForDepthEstimation.from_pretrained(folders[name])
    UNet2DConditionModel.from_pretrained(folders["unet_diffusion"], subfolder="unet")
    AutoencoderKL.from_pretrained(folders["unet_diffusion"], subfolder="vae")
    ours = sorted(m for m in sys.modules if m.split(".")[0] in ("mirage_gsd", "backbones"))
    assert not ours, ours
""")


STANDARD_LOADERS = textwrap.dedent("""
    import sys
    import numpy as np
    import torch
    from PIL import Image
    from diffusers import MarigoldDepthPipeline, UNet2DConditionModel
    from peft import PeftModel
    from transformers import AutoModelForDepthEstimation, pipeline

    expected = torch.load("expected.pt", weights_only=True)
    worst = {}

    def gap(got, want):
        return float((got - want).abs().max()) / max(1.0, float(want.abs().max()))

    for name in ("dpt_dinov2", "zoedepth"):
        pixels, depth = expected[name]["pixels"], expected[name]["depth"]
        with torch.no_grad():
            merged = AutoModelForDepthEstimation.from_pretrained(f"exports/{name}").eval()
            base = AutoModelForDepthEstimation.from_pretrained(f"base/{name}").eval()
            assert gap(base(pixel_values=pixels).predicted_depth, depth) > 1e-3  # the adapter changes the output
            adapted = PeftModel.from_pretrained(base, f"exports/{name}/adapter").eval()
            worst[name] = max(gap(merged(pixel_values=pixels).predicted_depth, depth),
                              gap(adapted(pixel_values=pixels).predicted_depth, depth))
    photo = Image.fromarray((np.random.RandomState(0).rand(40, 70, 3) * 255).astype("uint8"))
    assert pipeline("depth-estimation", model="exports/dpt_dinov2")(photo)["predicted_depth"].shape == (40, 70)

    marigold = expected["unet_diffusion"]
    pipe = MarigoldDepthPipeline.from_pretrained("exports/unet_diffusion")
    pipe.set_progress_bar_config(disable=True)
    height, width = marigold["images"].shape[-2:]
    scale = marigold["resolution"] / max(height, width)
    latent_size = [-(-int(side * scale) // 2) for side in (height, width)]  # processed, padded to the VAE factor 2
    prediction = pipe(marigold["images"], num_inference_steps=1, ensemble_size=1,
                      processing_resolution=marigold["resolution"], latents=torch.zeros(1, 4, *latent_size),
                      output_type="pt").prediction
    base_unet = UNet2DConditionModel.from_pretrained("base/unet_diffusion", subfolder="unet")
    adapted_unet = PeftModel.from_pretrained(base_unet, "exports/unet_diffusion/adapter").eval()
    with torch.no_grad():
        text = pipe.empty_text_embedding
        unet_output = adapted_unet(marigold["latent"], torch.tensor([999]), encoder_hidden_states=text).sample
    worst["unet_diffusion"] = max(gap(prediction, marigold["prediction"]), gap(unet_output, marigold["unet_output"]))
    ours = sorted(m for m in sys.modules if m.split(".")[0] in ("mirage_gsd", "backbones"))
    assert not ours, ours
    print(worst)
    assert max(worst.values()) < 1e-4, worst
""")


# One fresh interpreter that never imports mirage_gsd runs both parts in turn: importing torch,
# transformers and diffusers once for the two, not once each, is most of their time.
PLAIN_PROCESS = textwrap.dedent("""
    import json, sys, traceback
    parts, report = json.loads(sys.argv[1]), {}
    for name, (code, names) in parts.items():
        try:
            exec(code, {"__name__": name, **names})
            report[name] = ""
        except Exception:
            report[name] = traceback.format_exc()
    print("@@@ " + json.dumps(report))
""")


@pytest.fixture(scope="module")
def plain_process(exports, clone) -> dict[str, str]:
    """``{part: "" or its traceback}`` for loading the API's exports (``exports``) and for the
    standard loaders in the clone (cwd, offline), run one after the other in one fresh process."""
    root, made = clone
    _expected_outputs(root, made)
    folders = {name: str(folder) for name, (_, folder, _) in exports.items()}
    parts = {"api exports": (API_EXPORTS, {"folders": folders}), "standard loaders": (STANDARD_LOADERS, {})}
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    done = subprocess.run([sys.executable, "-c", PLAIN_PROCESS, json.dumps(parts)], cwd=root, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "@@@ " in done.stdout, done.stderr[-3000:]
    return json.loads(done.stdout.rsplit("@@@ ", 1)[1])


@pytest.mark.slow
def test_standard_loaders_reproduce_the_student_without_mirage_gsd(plain_process):
    assert not plain_process["standard loaders"], plain_process["standard loaders"]


def test_a_moved_clone_still_tests_and_exports(clone, tmp_path, monkeypatch, capsys):
    root, made = clone
    moved = tmp_path / "moved"
    for part in ("data", "base", "runs", "dpt_dinov2.yaml"):
        source = root / part
        (shutil.copytree if source.is_dir() else shutil.copy2)(source, moved / part)
    away = root.with_name(root.name + "-away")
    root.rename(away)  # nothing may still point at the old folder
    try:
        monkeypatch.chdir(moved)
        final = made["dpt_dinov2"]["ckpt"]
        run_cli(["test", "--config", "dpt_dinov2.yaml", "--ckpt_path", str(final)])
        run_cli(["export", "--ckpt_path", str(final), "--out", "exports/dpt_dinov2"])
        assert json.loads(Path("exports/dpt_dinov2", EXPORT_RECORD).read_text())["base_model"] == "base/dpt_dinov2"

        shutil.move("base/dpt_dinov2", "elsewhere")  # a base that is not where the checkpoint says
        capsys.readouterr()
        start = time.perf_counter()
        with pytest.raises(SystemExit) as exit_:
            main(["export", "--ckpt_path", str(final), "--out", "exports/again"])
        assert exit_.value.code == 2
        assert time.perf_counter() - start < 5.0
        error = capsys.readouterr().err.strip()
        assert len(error.splitlines()) == 1
        assert "base/dpt_dinov2" in error
        assert "--pretrained" in error
        run_cli(["export", "--ckpt_path", str(final), "--out", "exports/again", "--pretrained", "elsewhere"])
        assert json.loads(Path("exports/again", EXPORT_RECORD).read_text())["base_model"] == "elsewhere"
    finally:
        away.rename(root)


@pytest.mark.parametrize("flag", ["--ckpt_path", "--ckpt"])
def test_cli_export_names_a_missing_checkpoint(tmp_path, capsys, flag):
    """``--ckpt_path`` as in test/predict; the old ``--ckpt`` still works, with one deprecation line."""
    with pytest.raises(SystemExit) as exit_:
        main(["export", flag, str(tmp_path / "nope.ckpt"), "--out", str(tmp_path / "out")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "nope.ckpt: no such checkpoint" in err
    notes = [line for line in err.splitlines() if line.startswith("note:")]
    assert notes == (["note: --ckpt is deprecated, use --ckpt_path"] if flag == "--ckpt" else [])
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(("config_text", "result"), [
    ("- a list\n- not a mapping\n", ["a list"]),
    ("data: [1, 2]\n", {"scored": {"checkpoint": "not a mapping"}}),
    ("data: {root: [unclosed\n", {"scored": {"checkpoint": {"sha256": "SHA"}, "split": "test"},
                                  "student": ["n"], "teacher": {"dcs": "high"}, "delta_pct": 3,
                                  "prediction_size": "big"}),
])
def test_the_card_reads_a_strangers_side_files_without_failing(tmp_path, config_text, result):
    """A downloaded run folder's config.yaml and mirage_test.json may hold anything: the card is
    written from what is a mapping of the expected shape, and a malformed file counts as absent."""
    import json

    from mirage_gsd.inference import export
    from mirage_gsd.io import file_digest

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    ckpt = run / "checkpoints" / "final.ckpt"
    ckpt.write_bytes(b"weights")
    (run / "config.yaml").write_text(config_text)
    if isinstance(result, dict) and isinstance(result["scored"]["checkpoint"], dict):
        result["scored"]["checkpoint"]["sha256"] = file_digest(ckpt)
    (run / "mirage_test.json").write_text(json.dumps(result))
    data = export._data_section(ckpt)
    assert data[0].startswith("Training data: not recorded"), data
    scores = export._scores_section(ckpt)
    if isinstance(result, dict) and isinstance(result["scored"]["checkpoint"], dict):
        # the hash matches, so the table is quoted; its malformed cells read as not measured
        assert "scored on this checkpoint" in scores[0], scores
        assert "an unrecorded size" in scores[0], scores
        assert "| teacher | - | - | - |" in scores
        assert not any(line.startswith("| change") for line in scores)
    else:
        assert scores[0].startswith("Not measured"), scores
