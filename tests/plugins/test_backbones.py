"""The backbone contract, run on every registered adapter, and Depth-Anything specifics.

The ``check_*`` functions are the contract; they are plain functions so a test of a third-party
plugin (tests/test_registry.py) can run exactly the same checks. Each takes a factory that builds
a fresh tiny backbone, since LoRA changes the backbone in place.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable

import numpy as np
import pytest
import torch
from peft import LoraConfig
from peft.tuners.tuners_utils import BaseTunerLayer, check_target_module_exists
from torch import nn
from transformers import DPTImageProcessorPil
from transformers.image_utils import IMAGENET_DEFAULT_MEAN, IMAGENET_DEFAULT_STD, PILImageResampling

from backbones.base import DepthBackbone
from backbones.dpt_dinov2 import DPTDinoV2, processed_size
from mirage_gsd.gsd.lora import adapters_disabled, apply_lora, is_lora_parameter, make_teacher, merge_lora
from mirage_gsd.registry import create_backbone, list_backbones

BackboneFactory = Callable[[], DepthBackbone]
IMAGE_SIZES = ((56, 70), (42, 84))
BUILT_INS = {"dpt_dinov2", "zoedepth", "unet_diffusion"}


def random_images(height: int, width: int, batch: int = 2, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(batch, 3, height, width, generator=generator)


def _predict(backbone: DepthBackbone, images: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return backbone(images)


def _randomize_lora_up_weights(backbone: DepthBackbone, std: float = 0.1) -> None:
    # peft starts lora_B at zero, where merged == unmerged and student == teacher hold trivially
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, parameter in backbone.named_parameters():
            if ".lora_B." in name:
                parameter.copy_(torch.randn(parameter.shape, generator=generator) * std)


def check_forward(make: BackboneFactory) -> None:
    """(B, 1, h, w), finite, varying over pixels and over images, for two input sizes."""
    backbone = make().eval()
    for height, width in IMAGE_SIZES:
        prediction = _predict(backbone, random_images(height, width))
        expected_size = backbone.prediction_size or (height, width)
        assert tuple(prediction.shape) == (2, 1, *expected_size), (
            f"{type(backbone).__name__}: input {(height, width)} gave {tuple(prediction.shape)}"
        )
        assert torch.isfinite(prediction).all()
        flat = prediction.flatten(1).double()
        scale = flat.abs().mean(dim=1) + 1e-12
        spread = flat.std(dim=1)
        assert (spread > 1e-6).all() and (spread / scale > 1e-4).all(), (
            f"{type(backbone).__name__}: prediction is (nearly) constant, std {spread.tolist()} at mean |x| {scale.tolist()}"
        )
        assert (flat[0] - flat[1]).abs().max() > 1e-4 * scale.max(), "two different images gave the same prediction"


def check_output_flag(make: BackboneFactory) -> None:
    assert make().output in ("disparity", "depth")


def _target_patterns(targets: list[str] | str) -> list[list[str] | str]:
    # a regex string is one pattern; in a list every name must match on its own
    return [targets] if isinstance(targets, str) else [[target] for target in targets]


def check_lora_targets(make: BackboneFactory) -> None:
    """Every LoRA target (with and without attention) names at least one module of ``backbone.model``."""
    backbone = make()
    module_names = [name for name, _ in backbone.model.named_modules() if name]
    for include_attention in (False, True):
        targets = backbone.lora_target_modules(include_attention=include_attention)
        assert targets, f"{type(backbone).__name__} names no LoRA targets"
        for pattern in _target_patterns(targets):
            config = LoraConfig(target_modules=pattern)
            assert any(check_target_module_exists(config, name) for name in module_names), (
                f"{type(backbone).__name__}: LoRA target {pattern!r} matches no module"
            )


def check_lora_gradients(make: BackboneFactory) -> None:
    """After ``apply_lora`` only LoRA weights train, and a backward reaches them and nothing else."""
    backbone = apply_lora(make().eval())
    lora_names = {name for name, _ in backbone.named_parameters() if is_lora_parameter(name)}
    trainable = {name for name, parameter in backbone.named_parameters() if parameter.requires_grad}
    assert lora_names, "apply_lora added no LoRA parameters"
    assert trainable == lora_names, f"trainable but not LoRA: {sorted(trainable - lora_names)[:3]}"

    _randomize_lora_up_weights(backbone)
    prediction = backbone(random_images(*IMAGE_SIZES[0]))
    weights = torch.linspace(-1.0, 2.0, prediction.numel()).view_as(prediction)  # no symmetric cancellation
    (prediction * weights).mean().backward()
    for name, parameter in backbone.named_parameters():
        if name in lora_names:
            assert parameter.grad is not None, f"no gradient reached {name}"
        else:
            assert parameter.grad is None, f"gradient reached frozen {name}"
    total = sum(float(backbone.get_parameter(name).grad.abs().sum()) for name in lora_names)
    assert total > 0.0


def check_teacher_and_merge(make: BackboneFactory) -> None:
    """Adapters off gives the pre-LoRA model; merged equals unmerged; merging leaves plain modules."""
    torch.manual_seed(0)
    backbone = make().eval()
    images = random_images(*IMAGE_SIZES[0])
    original = _predict(backbone, images)
    apply_lora(backbone)
    _randomize_lora_up_weights(backbone)
    student = _predict(backbone, images)
    with adapters_disabled(backbone):
        teacher = _predict(backbone, images)
    scale = float(original.abs().mean()) + 1e-12
    assert float((student - original).abs().max()) > 1e-4 * scale, "LoRA weights do not change the prediction"
    torch.testing.assert_close(teacher, original, rtol=1e-5, atol=1e-6 * max(scale, 1.0))
    torch.testing.assert_close(_predict(backbone, images), student)  # adapters back on after the block

    merge_lora(backbone)
    merged = _predict(backbone, images)
    torch.testing.assert_close(merged, student, rtol=1e-4, atol=1e-4 * max(scale, 1.0))
    assert not any(isinstance(module, BaseTunerLayer) for module in backbone.modules())
    assert not any(is_lora_parameter(name) for name, _ in backbone.named_parameters())


def check_parameter_groups(make: BackboneFactory) -> None:
    backbone = make()
    owned = {id(parameter) for parameter in backbone.parameters()}
    encoder = {id(parameter) for parameter in backbone.encoder_parameters()}
    decoder = {id(parameter) for parameter in backbone.decoder_parameters()}
    assert encoder and decoder, "encoder and decoder parameter groups must both be non-empty"
    assert not encoder & decoder, f"{len(encoder & decoder)} parameters are in both groups"
    assert encoder | decoder <= owned, "a group holds parameters the backbone does not own"


def check_infer(make: BackboneFactory) -> None:
    """``infer`` owns the post-processing: depth at the photo's size, a finite native map, the same
    numbers for the teacher (adapters off) as for the base, no gradient kept."""
    torch.manual_seed(0)
    backbone = make().eval()
    images = random_images(37, 53)  # an odd size: no processor rule maps it onto itself
    depth, native = backbone.infer(images)
    assert depth.shape == (2, 1, 37, 53) and native.ndim == 4 and native.shape[:2] == (2, 1)
    assert torch.isfinite(depth).all() and torch.isfinite(native).all() and not depth.requires_grad
    if native.shape[-2:] == depth.shape[-2:]:
        torch.testing.assert_close(depth, native)
    apply_lora(backbone)
    teacher = make_teacher(backbone, "lora")
    torch.testing.assert_close(teacher.infer(images)[0], depth)  # zero-initialized LoRA: the base


CONTRACT_CHECKS = (
    check_forward,
    check_infer,
    check_output_flag,
    check_lora_targets,
    check_lora_gradients,
    check_teacher_and_merge,
    check_parameter_groups,
)


def factory(name: str) -> BackboneFactory:
    """``create_backbone(name)`` with no arguments (the contract: defaults are tiny), seeded."""

    def make() -> DepthBackbone:
        torch.manual_seed(0)
        return create_backbone(name)

    return make


def test_built_in_backbones_are_registered():
    assert BUILT_INS <= set(list_backbones())


@pytest.mark.parametrize("name", list_backbones())
class TestBackboneContract:
    def test_forward(self, name):
        check_forward(factory(name))

    def test_output_flag(self, name):
        check_output_flag(factory(name))

    def test_infer(self, name):
        check_infer(factory(name))

    def test_lora_targets(self, name):
        check_lora_targets(factory(name))

    def test_lora_gradients(self, name):
        check_lora_gradients(factory(name))

    def test_teacher_and_merge(self, name):
        check_teacher_and_merge(factory(name))

    def test_parameter_groups(self, name):
        check_parameter_groups(factory(name))


# --- dpt_dinov2 specifics ------------------------------------------------------------------------

def _tiny_dpt(**kwargs) -> DPTDinoV2:
    torch.manual_seed(0)
    return DPTDinoV2(**kwargs).eval()


def test_dpt_reloads_offline_from_a_local_folder(tmp_path):
    built = _tiny_dpt()
    built.save_pretrained(str(tmp_path))
    reloaded = DPTDinoV2(pretrained=str(tmp_path), local_files_only=True, input_size=built.input_size).eval()
    images = random_images(56, 70)
    torch.testing.assert_close(_predict(reloaded, images), _predict(built, images), rtol=0, atol=0)
    assert reloaded.output == "disparity"
    # the saved preprocessor config brings the processing size back; a folder without one gets 518
    assert DPTDinoV2(pretrained=str(tmp_path), local_files_only=True).input_size == built.input_size == 56
    (tmp_path / "preprocessor_config.json").unlink()
    assert DPTDinoV2(pretrained=str(tmp_path), local_files_only=True).input_size == 518


def test_dpt_export_has_an_image_processor_transformers_can_load(tmp_path):
    from transformers import AutoImageProcessor

    _tiny_dpt(input_size=70).save_pretrained(str(tmp_path))
    processor = AutoImageProcessor.from_pretrained(str(tmp_path))
    assert processor.size == {"height": 70, "width": 70} and processor.ensure_multiple_of == 14


def test_tiny_dpt_is_the_same_model_every_time_and_leaves_the_global_rng_alone():
    torch.manual_seed(123)
    expected_next = torch.rand(1)
    torch.manual_seed(123)
    first = DPTDinoV2()
    assert torch.equal(torch.rand(1), expected_next)
    second = DPTDinoV2()
    for (name, a), (_, b) in zip(first.state_dict().items(), second.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    assert not torch.equal(DPTDinoV2(seed=1).model.head.conv1.weight, first.model.head.conv1.weight)


@pytest.mark.parametrize(
    "size, rule, expected",
    [
        # worked by hand: 480x640 -> scales 1.079 (height) and 0.809 (width); 1.079 is closer to
        # 1, so height 518 and width 690.7 -> nearest multiple of 14 = 686
        ((480, 640), "processor", (518, 686)),
        # 320x600: width scale 0.863 is closer to 1 -> height 276.3 -> 280, width 518
        ((320, 600), "processor", (280, 518)),
        # lower bound: the larger scale 1.619 -> height 518, width 971.3 -> 966
        ((320, 600), "lower_bound", (518, 966)),
        ((518, 518), "processor", (518, 518)),
    ],
)
def test_dpt_processed_size_by_hand(size, rule, expected):
    assert processed_size(*size, input_size=518, rule=rule) == expected


@pytest.mark.parametrize("size", [(480, 640), (320, 600), (100, 75), (1080, 1920)])
def test_dpt_preprocessing_matches_transformers_processor(size):
    # the settings of every released Depth-Anything preprocessor_config.json
    processor = DPTImageProcessorPil(
        size={"height": 518, "width": 518},
        keep_aspect_ratio=True,
        ensure_multiple_of=14,
        resample=PILImageResampling.BICUBIC,
        image_mean=IMAGENET_DEFAULT_MEAN,
        image_std=IMAGENET_DEFAULT_STD,
    )
    height, width = size
    rows, cols = np.meshgrid(np.linspace(0, 1, height), np.linspace(0, 1, width), indexing="ij")
    image = np.stack([rows, cols, 0.5 + 0.4 * np.sin(6 * rows + 4 * cols)], axis=-1)
    image_u8 = (image * 255).round().astype(np.uint8)
    reference = processor(images=image_u8, return_tensors="pt")["pixel_values"]

    adapter = DPTDinoV2(input_size=518)
    ours = adapter.preprocess(torch.from_numpy(image_u8).permute(2, 0, 1)[None].float() / 255)
    assert ours.shape == reference.shape
    # PIL's bicubic kernel (a=-0.5) vs torch's (a=-0.75) and uint8 rounding: small, local differences
    difference = (ours - reference).abs()
    assert float(difference.mean()) < 0.01 and float(difference.max()) < 0.05


def test_dpt_output_follows_processed_size_when_not_resized():
    adapter = _tiny_dpt(resize_output=False)
    # 33x47 to 56: width scale 1.19 is closer to 1 -> height 39.3 -> 42, width 56
    assert tuple(_predict(adapter, random_images(33, 47)).shape) == (2, 1, 42, 56)
    assert tuple(_tiny_dpt()(random_images(33, 47)).shape) == (2, 1, 33, 47)


def test_dpt_batch_equals_single_images():
    adapter = _tiny_dpt()
    images = random_images(42, 84, batch=3)
    batched = _predict(adapter, images)
    singles = torch.cat([_predict(adapter, images[i : i + 1]) for i in range(3)])
    torch.testing.assert_close(batched, singles, rtol=1e-5, atol=1e-6)


def test_dpt_metric_variant_predicts_depth(tmp_path):
    metric = _tiny_dpt(config={"depth_estimation_type": "metric", "max_depth": 20})
    assert metric.output == "depth"
    prediction = _predict(metric, random_images(56, 70))
    assert float(prediction.min()) > 0.0 and float(prediction.max()) < 20.0  # sigmoid * max_depth
    metric.save_pretrained(str(tmp_path))
    assert DPTDinoV2(pretrained=str(tmp_path), local_files_only=True).output == "depth"
    assert _tiny_dpt().output == "disparity"


def test_dpt_random_init_is_not_dead():
    # transformers' own init gives ~1e-8 and mostly exact zeros behind the head's ReLU
    prediction = _predict(_tiny_dpt(), random_images(56, 70))
    assert float((prediction == 0).float().mean()) < 0.01
    assert float(prediction.mean()) > 0.1


def _encoder_linear_names(adapter: DPTDinoV2, kind: str) -> set[str]:
    names = set()
    for index, layer in enumerate(adapter.model.backbone.encoder.layer):
        block = layer.mlp if kind == "mlp" else layer.attention
        names |= {
            f"backbone.encoder.layer.{index}.{'mlp' if kind == 'mlp' else 'attention'}.{child}"
            for child, module in block.named_modules()
            if isinstance(module, nn.Linear)
        }
    return names


def _matched(adapter: DPTDinoV2, targets: str) -> set[str]:
    return {name for name, _ in adapter.model.named_modules() if name and re.fullmatch(targets, name)}


def test_dpt_lora_targets_are_exactly_the_encoder_layers():
    adapter = _tiny_dpt()
    patch = {"backbone.embeddings.patch_embeddings.projection"}
    mlp, attention = _encoder_linear_names(adapter, "mlp"), _encoder_linear_names(adapter, "attention")
    layers = adapter.model.config.backbone_config.num_hidden_layers
    assert len(mlp) == 2 * layers and len(attention) == 4 * layers
    assert _matched(adapter, adapter.lora_target_modules()) == patch | mlp
    assert _matched(adapter, adapter.lora_target_modules(include_attention=True)) == patch | mlp | attention
    encoder = {id(parameter) for parameter in adapter.encoder_parameters()}
    for name in patch | mlp | attention:
        assert all(id(parameter) in encoder for parameter in adapter.model.get_submodule(name).parameters())


def test_dpt_tiny_config_overrides_keep_widths_consistent():
    adapter = _tiny_dpt(config={"backbone_config": {"hidden_size": 48, "num_hidden_layers": 8}})
    backbone_config = adapter.model.config.backbone_config
    assert backbone_config.hidden_size == 48 and backbone_config.out_indices == [2, 4, 6, 8]
    assert adapter.model.config.reassemble_hidden_size == 48
    assert math.isfinite(float(_predict(adapter, random_images(56, 70)).mean()))
