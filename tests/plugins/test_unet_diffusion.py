"""Marigold-style adapter: equality with diffusers' MarigoldDepthPipeline, save/reload, determinism,
the empty-text buffer, x0 by prediction type, LoRA targets and the Marigold LoRA count."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
import torch
from torch import nn

from backbones.base import lora_parameter_count
from backbones.unet_diffusion import (
    EMPTY_TEXT_FILE,
    UNetDiffusion,
    marigold_lora_parameter_count,
)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def adapter() -> UNetDiffusion:
    return UNetDiffusion()


@pytest.fixture(scope="module")
def saved(adapter: UNetDiffusion, tmp_path_factory) -> str:
    folder = tmp_path_factory.mktemp("marigold")
    adapter.save_pretrained(str(folder))
    return str(folder)


def _images(batch: int, height: int, width: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(batch, 3, height, width, generator=torch.Generator().manual_seed(seed))


def _pipeline(folder: str):
    from diffusers import MarigoldDepthPipeline

    pipe = MarigoldDepthPipeline.from_pretrained(folder)  # no extra arguments: the export is a complete pipeline
    pipe.set_progress_bar_config(disable=True)
    return pipe


def _one_step(pipe, images: torch.Tensor, **kwargs) -> torch.Tensor:
    return pipe(images, num_inference_steps=1, ensemble_size=1, processing_resolution=64, output_type="pt",
                **kwargs).prediction


def test_matches_diffusers_marigold_pipeline_from_zeros(adapter, saved):
    pipe = _pipeline(saved)
    images = _images(1, 56, 70)
    # 56 x 70 -> 51 x 64 at resolution 64 -> padded 52 x 64 -> latent 26 x 32 (VAE factor 2).
    reference = _one_step(pipe, images, latents=torch.zeros(1, 4, 26, 32))
    with torch.no_grad():
        prediction = adapter(images)
    assert reference.shape == prediction.shape == (1, 1, 56, 70)
    torch.testing.assert_close(prediction, reference, atol=1e-5, rtol=0)
    # the text embedding the pipeline computed from the exported text encoder is the adapter's own
    torch.testing.assert_close(pipe.empty_text_embedding, adapter.empty_text_embedding, atol=1e-5, rtol=0)


def test_noise_start_matches_the_pipeline_generator_and_explains_its_default(adapter, saved):
    pipe = _pipeline(saved)
    noisy = copy.copy(adapter)
    noisy.depth_latent_init, noisy.noise_seed = "noise", 11
    images = _images(1, 56, 70, seed=2)
    with torch.no_grad():
        prediction, from_zeros = noisy(images), adapter(images)
    seeded = _one_step(pipe, images, generator=torch.Generator().manual_seed(11))
    torch.testing.assert_close(prediction, seeded, atol=1e-5, rtol=0)
    # the pipeline's default start is fresh noise: it differs from the zeros start and from call to call
    first, second = _one_step(pipe, images), _one_step(pipe, images)
    assert (first - from_zeros).abs().max() > 1e-3
    assert (first - second).abs().max() > 1e-3


@pytest.mark.parametrize("scheduler", [
    {"set_alpha_to_one": False, "steps_offset": 1},  # prs-eth/marigold-depth-v1-1's DDIM settings
    {"_class_name": "LCMScheduler"},
])
def test_one_step_matches_the_pipeline_for_marigold_schedulers(tmp_path, scheduler):
    import diffusers

    settings = dict(scheduler)
    model = UNetDiffusion(seed=3)
    if settings.pop("_class_name", None) == "LCMScheduler":
        model.scheduler.save_pretrained(tmp_path / "ddim")
        lcm = diffusers.LCMScheduler.from_pretrained(tmp_path / "ddim")
        model.save_pretrained(str(tmp_path / "export"))
        lcm.save_pretrained(tmp_path / "export" / "scheduler")
    else:
        model = UNetDiffusion(seed=3, config={"scheduler": settings})
        model.save_pretrained(str(tmp_path / "export"))
    # a noise start: DDIM's final alpha below 1 then mixes 3% of that noise into the result
    reloaded = UNetDiffusion(pretrained=str(tmp_path / "export"), depth_latent_init="noise", noise_seed=5)
    assert type(reloaded.scheduler).__name__ == ("LCMScheduler" if "_class_name" in scheduler else "DDIMScheduler")
    images = _images(1, 56, 70, seed=7)
    start = torch.randn(1, 4, 26, 32, generator=torch.Generator().manual_seed(5))
    reference = _one_step(_pipeline(str(tmp_path / "export")), images, latents=start)
    with torch.no_grad():
        torch.testing.assert_close(reloaded(images), reference, atol=1e-5, rtol=0)


def test_save_and_reload_with_adapter(adapter, saved):
    reloaded = UNetDiffusion(pretrained=saved)
    assert reloaded.processing_resolution == adapter.processing_resolution  # from model_index.json
    torch.testing.assert_close(reloaded.empty_text_embedding, adapter.empty_text_embedding, atol=0, rtol=0)
    images = _images(2, 64, 48)
    with torch.no_grad():
        torch.testing.assert_close(reloaded(images), adapter(images), atol=1e-6, rtol=0)


def test_plain_diffusers_loads_the_components(adapter, saved):
    from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel

    unet = UNet2DConditionModel.from_pretrained(saved, subfolder="unet")
    vae = AutoencoderKL.from_pretrained(saved, subfolder="vae")
    scheduler = DDIMScheduler.from_pretrained(saved, subfolder="scheduler")
    assert scheduler.config.timestep_spacing == "trailing"
    for loaded, ours in ((unet, adapter.unet), (vae, adapter.vae)):
        theirs, mine = loaded.state_dict(), ours.state_dict()
        assert theirs.keys() == mine.keys()
        assert all(torch.equal(theirs[key], mine[key]) for key in mine)
    assert json.loads(Path(saved, "model_index.json").read_text())["default_processing_resolution"] == 64


def test_deterministic_and_batch_invariant(adapter):
    images = _images(2, 56, 70, seed=4)
    noisy = copy.copy(adapter)
    noisy.depth_latent_init = "noise"
    with torch.no_grad():
        for model in (adapter, noisy):
            first, second = model(images), model(images)
            assert torch.equal(first, second)
            torch.testing.assert_close(model(images[1:]), first[1:], atol=1e-5, rtol=0)
        assert (adapter(images) - noisy(images)).abs().max() > 1e-4  # the noise start is used


def test_prediction_is_affine_depth_and_varies(adapter):
    with torch.no_grad():
        depth = adapter(_images(2, 64, 48, seed=5))
    assert adapter.output == "depth"
    assert depth.shape == (2, 1, 64, 48)
    assert torch.isfinite(depth).all()
    assert depth.min() >= 0
    assert depth.max() <= 1
    assert (depth.flatten(1).std(dim=1) > 1e-2).all()


def test_empty_text_buffer(adapter):
    assert adapter.empty_text_embedding.shape == (1, 2, 16)
    assert "empty_text_embedding" in dict(adapter.named_buffers())
    assert "empty_text_embedding" in adapter.state_dict()
    with torch.no_grad():
        assert adapter(_images(3, 32, 40)).shape == (3, 1, 32, 40)  # broadcast over the batch


def test_empty_text_from_text_encoder_and_missing(adapter, saved, tmp_path):
    import shutil

    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

    folder = tmp_path / "with_text_encoder"
    shutil.copytree(saved, folder)
    (folder / EMPTY_TEXT_FILE).unlink()
    # the exported empty-prompt encoder alone gives back the embedding
    from_encoder = UNetDiffusion(pretrained=str(folder))
    torch.testing.assert_close(from_encoder.empty_text_embedding, adapter.empty_text_embedding, atol=1e-5, rtol=0)
    for part in ("text_encoder", "tokenizer"):
        shutil.rmtree(folder / part)
    with pytest.raises(FileNotFoundError, match="empty_text_embedding"):
        UNetDiffusion(pretrained=str(folder))

    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1, "a</w>": 2, "a": 3}
    (tmp_path / "vocab.json").write_text(json.dumps(vocab))
    (tmp_path / "merges.txt").write_text("#version: 0.2\n")
    tokenizer = CLIPTokenizer(str(tmp_path / "vocab.json"), str(tmp_path / "merges.txt"), model_max_length=77)
    tokenizer.save_pretrained(str(folder / "tokenizer"))
    text_config = CLIPTextConfig(
        vocab_size=4, hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
        max_position_embeddings=77, bos_token_id=0, eos_token_id=1, pad_token_id=1,
    )
    torch.manual_seed(0)
    text_encoder = CLIPTextModel(text_config).eval()
    text_encoder.save_pretrained(str(folder / "text_encoder"))
    with torch.no_grad():
        expected = text_encoder(torch.tensor([[0, 1]]))[0]  # "" -> [BOS, EOS]
    loaded = UNetDiffusion(pretrained=str(folder))
    assert loaded.empty_text_embedding.shape == (1, 2, 16)
    torch.testing.assert_close(loaded.empty_text_embedding, expected, atol=1e-6, rtol=0)
    # a real text encoder travels into the next export as it is
    loaded.save_pretrained(str(tmp_path / "again"))
    copied = CLIPTextModel.from_pretrained(str(tmp_path / "again" / "text_encoder"))
    assert copied.config.num_hidden_layers == 1
    source, copy_ = folder / "tokenizer", tmp_path / "again" / "tokenizer"
    assert sorted(f.name for f in copy_.iterdir()) == sorted(f.name for f in source.iterdir())
    assert all((copy_ / f.name).read_bytes() == f.read_bytes() for f in source.iterdir())


@pytest.mark.parametrize("width", [16, 7])
def test_empty_prompt_encoder_reproduces_any_embedding(tmp_path, width):
    from transformers import AutoTokenizer, CLIPTextModel

    from backbones.unet_diffusion import empty_prompt_encoder

    embedding = torch.randn(1, 2, width, generator=torch.Generator().manual_seed(width)) * 3
    empty_prompt_encoder(embedding, tmp_path)
    tokenizer = AutoTokenizer.from_pretrained(tmp_path / "tokenizer")
    encoder = CLIPTextModel.from_pretrained(tmp_path / "text_encoder").eval()
    tokens = tokenizer("", padding="do_not_pad", max_length=tokenizer.model_max_length, truncation=True,
                       return_tensors="pt").input_ids
    with torch.no_grad():
        torch.testing.assert_close(encoder(tokens)[0], embedding, atol=1e-5, rtol=1e-5)


def test_output_size_option(adapter):
    images = _images(1, 56, 70)
    fixed, native = copy.copy(adapter), copy.copy(adapter)
    fixed.output_size, native.output_size = (20, 30), "native"
    with torch.no_grad():
        assert fixed(images).shape == (1, 1, 20, 30)
        assert native(images).shape == (1, 1, 51, 64)  # longer side 64: 56 * 64 / 70 = 51.2
    assert fixed.prediction_size == (20, 30)
    assert adapter.prediction_size is None
    with pytest.raises(ValueError, match="output_size"):
        UNetDiffusion(output_size="full")


@pytest.mark.parametrize("prediction_type", ["v_prediction", "epsilon", "sample"])
def test_predicted_x0_agrees_with_ddim_step(prediction_type):
    model = UNetDiffusion(
        config={"scheduler": {"prediction_type": prediction_type, "rescale_betas_zero_snr": False}}
    )
    scheduler = copy.deepcopy(model.scheduler)
    scheduler.set_timesteps(1)
    assert int(scheduler.timesteps[0]) == model.timestep == 999
    generator = torch.Generator().manual_seed(6)
    output, sample = torch.randn(2, 4, 8, 8, generator=generator), torch.randn(2, 4, 8, 8, generator=generator)
    expected = scheduler.step(output, 999, sample).pred_original_sample
    torch.testing.assert_close(model.predicted_original(output, sample), expected, atol=1e-4, rtol=1e-4)


def test_epsilon_at_zero_snr_is_an_error():
    with pytest.raises(ValueError, match="zero-SNR"):
        UNetDiffusion(config={"scheduler": {"prediction_type": "epsilon", "rescale_betas_zero_snr": True}})


def test_lora_targets_groups_and_gradients(adapter):
    from peft import LoraConfig, inject_adapter_in_model

    layers = {name: m for name, m in adapter.unet.named_modules() if isinstance(m, (nn.Linear, nn.Conv2d))}
    time_layers = {name for name in layers if "time_emb" in name}
    targets = adapter.lora_target_modules()
    assert set(targets) == set(layers) - time_layers
    assert time_layers
    assert set(adapter.lora_target_modules(include_time_embedding=True)) == set(layers)

    encoder = {id(p) for p in adapter.encoder_parameters()}
    decoder = {id(p) for p in adapter.decoder_parameters()}
    assert encoder
    assert decoder
    assert not encoder & decoder
    assert encoder | decoder == {id(p) for p in adapter.unet.parameters()}
    assert not {id(p) for p in adapter.vae.parameters()} & (encoder | decoder)
    assert not any(p.requires_grad for p in adapter.vae.parameters())

    student = copy.deepcopy(adapter)
    inject_adapter_in_model(LoraConfig(r=4, lora_alpha=8, target_modules=targets), student.model)
    lora_count = sum(p.numel() for name, p in student.named_parameters() if "lora_" in name)
    assert lora_count == lora_parameter_count(adapter.unet, targets, rank=4)
    student(_images(2, 32, 40)).mean().backward()
    with_grad = [name for name, p in student.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0]
    assert with_grad
    assert all("lora_" in name for name in with_grad)


def test_marigold_lora_count_matches_the_paper():
    # 3D-Mirage paper: LoRA r=16 on Marigold's UNet = 16.2M parameters, about 1.87% of the UNet.
    lora, total = marigold_lora_parameter_count(rank=16)
    assert abs(total / 1e6 - 865.9) < 0.1  # Stable Diffusion 2's UNet with an 8-channel conv_in
    assert abs(lora / 1e6 - 16.2) < 0.05
    assert abs(100 * lora / total - 1.87) < 0.01


def test_pretrained_and_config_together_is_an_error(saved):
    with pytest.raises(ValueError, match="unet_diffusion.py"):
        UNetDiffusion(pretrained=saved, config={"unet": {}})


@pytest.mark.parametrize(("settings", "expected"), [
    ({"_class_name": "PNDMScheduler"}, "_class_name: 'PNDMScheduler' is not a one-step scheduler"),
    ({"_class_name": "load_image"}, "_class_name: 'load_image' is not a one-step scheduler"),  # any diffusers name
    ({"num_train_timesteps": 10**10}, "num_train_timesteps: expected an integer in \\[1, 10000\\]"),
    ({"original_inference_steps": 10**10}, "original_inference_steps: expected an integer in \\[1, 10000\\]"),
])
def test_a_folders_scheduler_names_no_other_class_and_no_huge_table(saved, tmp_path, settings, expected):
    """scheduler_config.json is data: its class is one this adapter has a one-step closed form for (a
    name a file gives is never looked up in diffusers at large), its step tables are bounded."""
    import shutil

    folder = tmp_path / "marigold"
    shutil.copytree(saved, folder)
    config_file = folder / "scheduler" / "scheduler_config.json"
    config_file.write_text(json.dumps({**json.loads(config_file.read_text()), **settings}))
    with pytest.raises(ValueError, match=expected) as refused:
        UNetDiffusion(pretrained=str(folder))
    assert str(refused.value).startswith(f"{config_file}: ")
