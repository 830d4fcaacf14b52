"""ZoeDepth adapter: preprocessing against transformers' processor, padding removal, output size,
save/reload (adapter and plain transformers), LoRA targets and gradients through peft."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from backbones.zoedepth import ZoeDepth, processing_shape, reflect_padding

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def adapter() -> ZoeDepth:
    return ZoeDepth()


@pytest.fixture(scope="module")
def saved(adapter: ZoeDepth, tmp_path_factory) -> str:
    folder = tmp_path_factory.mktemp("zoedepth")
    adapter.save_pretrained(str(folder))
    return str(folder)


def _uint8_image(height: int, width: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(height, width, 3), dtype=np.uint8)


def _as_tensor(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255.0


def test_processing_shape_rule_by_hand():
    # 56 x 70 padded by (15, 17) -> 86 x 104; towards 64 x 96 the width scale 0.923 is closer to 1,
    # so the height becomes 86 * 0.923 = 79.4 -> nearest multiple of 16 = 80.
    assert reflect_padding(56, 70) == (15, 17)
    assert processing_shape(86, 104, (64, 96), True, 16) == (80, 96)
    # A 100 x 300 strip towards 384 x 512: width scale 1.71 wins, height 170.7 -> 160 (multiple of 32).
    assert processing_shape(100, 300, (384, 512), True, 32) == (160, 512)
    assert processing_shape(86, 104, (64, 96), False, 16) == (64, 96)


@pytest.mark.parametrize(
    "settings",
    [
        {"processing_size": None, "ensure_multiple_of": None},  # the tiny defaults: 64 x 96, multiple of 16
        {"processing_size": (384, 512), "ensure_multiple_of": 32},  # Intel/zoedepth-* preprocessing
    ],
)
@pytest.mark.parametrize("shape", [(56, 70), (64, 48), (33, 91)])
def test_preprocess_matches_transformers_processor(adapter, settings, shape):
    from transformers.models.zoedepth.image_processing_pil_zoedepth import ZoeDepthImageProcessorPil

    configured = copy.copy(adapter)  # shallow: shares the model, only preprocessing settings differ
    if settings["processing_size"] is not None:
        configured.processing_size = settings["processing_size"]
        configured.ensure_multiple_of = settings["ensure_multiple_of"]
    processor = ZoeDepthImageProcessorPil(
        size={"height": configured.processing_size[0], "width": configured.processing_size[1]},
        ensure_multiple_of=configured.ensure_multiple_of,
    )
    image = _uint8_image(*shape, seed=shape[0])
    expected = processor(images=image, return_tensors="pt").pixel_values
    pixel_values, padding = configured.preprocess(_as_tensor(image))
    assert padding == reflect_padding(*shape)
    assert pixel_values.shape == expected.shape
    torch.testing.assert_close(pixel_values, expected, atol=1e-5, rtol=0)


def test_postprocess_removes_padding_exactly(adapter):
    # A prediction that is an affine ramp in padded-image pixel coordinates must come back, after
    # resizing and cropping, as the ramp of the interior: column j holds j + pad_width.
    height, width, (pad_height, pad_width) = 56, 70, reflect_padding(56, 70)
    native_height, native_width = 80, 96
    padded_height, padded_width = height + 2 * pad_height, width + 2 * pad_width
    cols = (torch.arange(native_width) + 0.5) * padded_width / native_width - 0.5
    rows = (torch.arange(native_height) + 0.5) * padded_height / native_height - 0.5
    ramps = torch.stack([cols.expand(native_height, -1), rows[:, None].expand(-1, native_width)])[:, None]
    restored = adapter.postprocess(ramps, (height, width), (pad_height, pad_width))
    assert restored.shape == (2, 1, height, width)
    expected_cols = (torch.arange(width) + pad_width).float().expand(height, -1)
    expected_rows = (torch.arange(height) + pad_height).float()[:, None].expand(-1, width)
    torch.testing.assert_close(restored[0, 0], expected_cols, atol=1e-3, rtol=0)
    torch.testing.assert_close(restored[1, 0], expected_rows, atol=1e-3, rtol=0)


def test_tiny_prediction_is_metric_and_varies(adapter):
    images = torch.rand(2, 3, 56, 70, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        depth = adapter(images)
    assert adapter.output == "depth"
    assert depth.shape == (2, 1, 56, 70)
    assert torch.isfinite(depth).all()
    assert (depth > 0).all()
    # Spatial variation well above float noise, and two images give two different maps.
    assert (depth.flatten(1).std(dim=1) > 0.05 * depth.mean()).all()
    assert (depth[0] - depth[1]).abs().mean() > 0.05 * depth.mean()


def test_output_size_option(adapter):
    images = torch.rand(1, 3, 56, 70)
    fixed = copy.copy(adapter)
    fixed.output_size = (20, 30)
    native = copy.copy(adapter)
    native.output_size = "native"
    with torch.no_grad():
        assert adapter(images).shape == (1, 1, 56, 70)
        assert fixed(images).shape == (1, 1, 20, 30)
        native_depth = native(images)
        raw = adapter.model(pixel_values=adapter.preprocess(images)[0]).predicted_depth
    assert fixed.prediction_size == (20, 30)
    assert adapter.prediction_size is None
    # "native" keeps the network's grid, less the share of it that the 86 x 104 padded frame
    # spends on padding: the interior is 56/86 of the rows and 70/104 of the columns.
    assert abs(native_depth.shape[-2] - raw.shape[-2] * 56 / 86) <= 1
    assert abs(native_depth.shape[-1] - raw.shape[-1] * 70 / 104) <= 1
    with pytest.raises(ValueError, match="output_size"):
        ZoeDepth(output_size="full")


def test_save_and_reload_with_adapter(adapter, saved):
    reloaded = ZoeDepth(pretrained=saved)
    assert reloaded.processing_size == adapter.processing_size
    assert reloaded.ensure_multiple_of == adapter.ensure_multiple_of
    images = torch.rand(2, 3, 64, 48)
    with torch.no_grad():
        torch.testing.assert_close(reloaded(images), adapter(images), atol=1e-6, rtol=0)


def test_plain_transformers_loads_the_folder(adapter, saved):
    from transformers import ZoeDepthForDepthEstimation
    from transformers.models.zoedepth.image_processing_pil_zoedepth import ZoeDepthImageProcessorPil

    model = ZoeDepthForDepthEstimation.from_pretrained(saved).eval()
    processor = ZoeDepthImageProcessorPil.from_pretrained(saved)
    image = _uint8_image(56, 70, seed=3)
    pixel_values = processor(images=image, return_tensors="pt").pixel_values
    torch.testing.assert_close(pixel_values, adapter.preprocess(_as_tensor(image))[0], atol=1e-5, rtol=0)
    with torch.no_grad():
        plain = model(pixel_values=pixel_values).predicted_depth
        ours = adapter.model(pixel_values=pixel_values).predicted_depth
    torch.testing.assert_close(plain, ours, atol=1e-6, rtol=0)


def test_pretrained_and_config_together_is_an_error(saved):
    with pytest.raises(ValueError, match="zoedepth.py"):
        ZoeDepth(pretrained=saved, config={"fusion_hidden_size": 8})


def test_lora_targets_are_the_encoder_projections(adapter):
    layers = adapter.model.config.backbone_config.num_hidden_layers
    targets = adapter.lora_target_modules()
    # patch embedding + (attention output, fc1, fc2) per layer; nothing from the neck or heads.
    assert len(targets) == 1 + 3 * layers
    assert all(name.startswith("backbone.") for name in targets)
    assert sum(name.endswith("patch_embeddings.projection") for name in targets) == 1
    with_attention = adapter.lora_target_modules(include_attention=True)
    assert len(with_attention) == len(targets) + 3 * layers
    assert set(targets) < set(with_attention)
    encoder = {id(p) for p in adapter.encoder_parameters()}
    decoder = {id(p) for p in adapter.decoder_parameters()}
    assert encoder
    assert decoder
    assert not encoder & decoder
    assert encoder | decoder == {id(p) for p in adapter.model.parameters()}


def test_lora_gradients_reach_only_adapters_and_merge(adapter):
    from peft import LoraConfig, inject_adapter_in_model

    student = copy.deepcopy(adapter)
    inject_adapter_in_model(LoraConfig(r=4, lora_alpha=8, target_modules=student.lora_target_modules()), student.model)
    images = torch.rand(2, 3, 56, 70, generator=torch.Generator().manual_seed(1))
    student(images).mean().backward()
    with_grad = [name for name, p in student.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0]
    assert with_grad
    assert all("lora_" in name for name in with_grad)

    with torch.no_grad():
        for name, parameter in student.named_parameters():
            if "lora_B" in name:
                parameter.normal_(std=0.05)
        unmerged = student(images)
        for module in student.model.modules():
            if hasattr(module, "merge") and hasattr(module, "lora_A"):
                module.merge()
        merged = student(images)
    assert (unmerged - adapter(images)).abs().max() > 1e-4  # the adapters changed something
    torch.testing.assert_close(merged, unmerged, atol=1e-4, rtol=1e-4)


def test_dinov2_encoder_variant():
    variant = ZoeDepth(config={"backbone_config": {"model_type": "dinov2"}})
    assert variant.ensure_multiple_of == 14  # patch 14 does not divide 32
    with torch.no_grad():
        depth = variant(torch.rand(2, 3, 64, 48))
    assert depth.shape == (2, 1, 64, 48)
    assert torch.isfinite(depth).all()
    assert depth.std() > 1e-3
    targets = variant.lora_target_modules()
    assert len(targets) == 1 + 3 * 4
    assert all(name.startswith("backbone.") for name in targets)
    with pytest.raises(ValueError, match="tiny defaults"):
        ZoeDepth(config={"backbone_config": {"model_type": "swinv2"}})
