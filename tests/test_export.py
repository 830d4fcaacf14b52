"""Export: the merged backbone, reloaded by plain transformers/diffusers, equals the unmerged student.

Also the whole loop through the CLI for every built-in backbone: fit (fast_dev_run), test from the
written checkpoint, export that checkpoint.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
import yaml
from lightning.pytorch import Trainer

from mirage_gsd.cli import main
from mirage_gsd.export import EXPORT_RECORD, export_checkpoint, saved_tensor_names
from mirage_gsd.lora import LoRASettings
from mirage_gsd.module import GSDModule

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
        for name, parameter in module.student.named_parameters():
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
    assert names and not [n for n in names if "lora" in n.lower() or "gate" in n.lower()]
    for config in folder.rglob("config.json"):
        assert "auto_map" not in json.loads(config.read_text())  # no custom code to import
    stored = json.loads((folder / EXPORT_RECORD).read_text())
    assert stored == json.loads(json.dumps(record))
    assert stored["backbone"] == backbone and stored["prediction_type"] == PREDICTION_TYPE[backbone]
    assert stored["gate_exported"] is False and stored["reload"]["backbone_args"]["pretrained"] == str(folder)


def test_exports_load_without_importing_mirage_gsd(exports, tmp_path):
    folders = {name: str(folder) for name, (_, folder, _) in exports.items()}
    code = textwrap.dedent(f"""
        import sys
        from transformers import AutoModelForDepthEstimation
        from diffusers import AutoencoderKL, UNet2DConditionModel
        folders = {folders!r}
        for name in ("dpt_dinov2", "zoedepth"):
            AutoModelForDepthEstimation.from_pretrained(folders[name])
        UNet2DConditionModel.from_pretrained(folders["unet_diffusion"], subfolder="unet")
        AutoencoderKL.from_pretrained(folders["unet_diffusion"], subfolder="vae")
        ours = sorted(m for m in sys.modules if m.split(".")[0] in ("mirage_gsd", "backbones"))
        assert not ours, ours
    """)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]


@pytest.mark.parametrize("backbone,finetune", [("dpt_dinov2", "encoder"), ("zoedepth", "decoder")])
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


# --- the CLI loop per backbone ---------------------------------------------------------------


@pytest.fixture(scope="module")
def benchmark(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    images, manifest = split_benchmark(root)
    return root, images, manifest


@pytest.mark.parametrize("backbone", BUILT_INS)
def test_cli_fit_test_export(benchmark, tmp_path, backbone, capsys):
    root, images, manifest = benchmark
    config = {
        "model": {"backbone": backbone, "lora": {"r": 4, "alpha": 8}},
        "data": {"root": str(images), "manifest": str(manifest), "batch_size": 2,
                 "full_size": [42, 56], "crop_size": [42, 56]},
        "trainer": {"accelerator": "cpu", "default_root_dir": str(tmp_path / "runs"), "enable_model_summary": False},
    }
    config_path = tmp_path / "tiny.yaml"
    config_path.write_text(yaml.safe_dump(config))
    run_cli(["fit", "--config", str(config_path), "--trainer.fast_dev_run=true"])
    final = tmp_path / "runs" / "checkpoints" / "final.ckpt"
    assert final.is_file()

    run_cli(["test", "--config", str(config_path), "--ckpt_path", str(final)])
    table = json.loads(sorted((tmp_path / "runs").rglob("mirage_test.json"))[-1].read_text())
    assert table["student"]["n"] == table["teacher"]["n"] == 4  # the one test scene's 4 crops
    assert all(torch.isfinite(torch.tensor(table[who]["dcs"])) for who in ("student", "teacher"))

    # one AdamW step barely moves lora_B: make the merge matter before exporting
    checkpoint = torch.load(final, map_location="cpu", weights_only=False)
    generator = torch.Generator().manual_seed(3)
    for key, value in checkpoint["state_dict"].items():
        if ".lora_B." in key:
            checkpoint["state_dict"][key] = torch.randn(value.shape, generator=generator) * 0.05
    torch.save(checkpoint, final)
    capsys.readouterr()
    run_cli(["export", "--ckpt", str(final), "--out", str(tmp_path / "export")])
    assert "max |merged - unmerged|" in capsys.readouterr().out
    record = json.loads((tmp_path / "export" / EXPORT_RECORD).read_text())
    assert record["backbone"] == backbone and record["source_checkpoint"] == str(final.resolve())
    band = TOLERANCE * max(1.0, record["prediction_scale"])
    assert record["max_abs_diff"] < band and record["reload"]["max_abs_diff"] < band


def test_cli_export_names_a_missing_checkpoint(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["export", "--ckpt", str(tmp_path / "nope.ckpt"), "--out", str(tmp_path / "out")])
    assert exit_.value.code == 2
    assert "nope.ckpt: no such checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
