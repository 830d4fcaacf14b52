"""The backbone contract: the ``check_*`` functions every registered adapter must pass.

Plain functions (not tests), so the contract test of the built-in adapters
(``tests/plugins/test_backbones.py``) and the test of a third-party plugin (``tests/test_registry.py``)
run exactly the same checks. Each takes a factory that builds a fresh tiny backbone, since LoRA
changes the backbone in place.
"""

from __future__ import annotations

import inspect
import tempfile
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from peft import LoraConfig
from peft.tuners.tuners_utils import BaseTunerLayer, check_target_module_exists

from backbones.base import DepthBackbone
from mirage_gsd.gsd.lora import adapters_disabled, apply_lora, is_lora_parameter, make_teacher, merge_lora
from mirage_gsd.registry import get_backbone_class

BackboneFactory = Callable[[], DepthBackbone]
IMAGE_SIZES = ((56, 70), (42, 84))
BUILT_INS = {"dpt_dinov2", "zoedepth", "unet_diffusion"}


def random_images(height: int, width: int, batch: int = 2, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(batch, 3, height, width, generator=generator)


def predict_no_grad(backbone: DepthBackbone, images: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return backbone(images)


def randomize_lora_up_weights(backbone: DepthBackbone, std: float = 0.1) -> None:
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
        prediction = predict_no_grad(backbone, random_images(height, width))
        expected_size = backbone.prediction_size or (height, width)
        assert tuple(prediction.shape) == (2, 1, *expected_size), (
            f"{type(backbone).__name__}: input {(height, width)} gave {tuple(prediction.shape)}"
        )
        assert torch.isfinite(prediction).all()
        flat = prediction.flatten(1).double()
        scale = flat.abs().mean(dim=1) + 1e-12
        spread = flat.std(dim=1)
        assert (spread > 1e-6).all(), f"{type(backbone).__name__}: prediction is (nearly) constant, std {spread.tolist()} at mean |x| {scale.tolist()}"
        assert (spread / scale > 1e-4).all(), f"{type(backbone).__name__}: prediction is (nearly) constant, std {spread.tolist()} at mean |x| {scale.tolist()}"
        assert (flat[0] - flat[1]).abs().max() > 1e-4 * scale.max(), "two different images gave the same prediction"


def check_output_flag(make: BackboneFactory) -> None:
    assert make().output in ("disparity", "depth")


def target_patterns(targets: list[str] | str) -> list[list[str] | str]:
    # a regex string is one pattern; in a list every name must match on its own
    return [targets] if isinstance(targets, str) else [[target] for target in targets]


def check_lora_targets(make: BackboneFactory) -> None:
    """Every LoRA target (with and without attention) names at least one module of ``backbone.model``."""
    backbone = make()
    module_names = [name for name, _ in backbone.model.named_modules() if name]
    for include_attention in (False, True):
        targets = backbone.lora_target_modules(include_attention=include_attention)
        assert targets, f"{type(backbone).__name__} names no LoRA targets"
        for pattern in target_patterns(targets):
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

    randomize_lora_up_weights(backbone)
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
    original = predict_no_grad(backbone, images)
    apply_lora(backbone)
    randomize_lora_up_weights(backbone)
    student = predict_no_grad(backbone, images)
    with adapters_disabled(backbone):
        teacher = predict_no_grad(backbone, images)
    scale = float(original.abs().mean()) + 1e-12
    assert float((student - original).abs().max()) > 1e-4 * scale, "LoRA weights do not change the prediction"
    torch.testing.assert_close(teacher, original, rtol=1e-5, atol=1e-6 * max(scale, 1.0))
    torch.testing.assert_close(predict_no_grad(backbone, images), student)  # adapters back on after the block

    merge_lora(backbone)
    merged = predict_no_grad(backbone, images)
    torch.testing.assert_close(merged, student, rtol=1e-4, atol=1e-4 * max(scale, 1.0))
    assert not any(isinstance(module, BaseTunerLayer) for module in backbone.modules())
    assert not any(is_lora_parameter(name) for name, _ in backbone.named_parameters())


def check_parameter_groups(make: BackboneFactory) -> None:
    backbone = make()
    owned = {id(parameter) for parameter in backbone.parameters()}
    encoder = {id(parameter) for parameter in backbone.encoder_parameters()}
    decoder = {id(parameter) for parameter in backbone.decoder_parameters()}
    assert encoder, "encoder and decoder parameter groups must both be non-empty"
    assert decoder, "encoder and decoder parameter groups must both be non-empty"
    assert not encoder & decoder, f"{len(encoder & decoder)} parameters are in both groups"
    assert encoder | decoder <= owned, "a group holds parameters the backbone does not own"


def check_infer(make: BackboneFactory) -> None:
    """``infer`` owns the post-processing: depth at the photo's size, a finite native map, the same
    numbers for the teacher (adapters off) as for the base, no gradient kept."""
    torch.manual_seed(0)
    backbone = make().eval()
    images = random_images(37, 53)  # an odd size: no processor rule maps it onto itself
    depth, native = backbone.infer(images)
    assert depth.shape == (2, 1, 37, 53)
    assert native.ndim == 4
    assert native.shape[:2] == (2, 1)
    assert torch.isfinite(depth).all()
    assert torch.isfinite(native).all()
    assert not depth.requires_grad
    if native.shape[-2:] == depth.shape[-2:]:
        torch.testing.assert_close(depth, native)
    apply_lora(backbone)
    teacher = make_teacher(backbone, "lora")
    torch.testing.assert_close(teacher.infer(images)[0], depth)  # zero-initialized LoRA: the base


def check_file_options(make: BackboneFactory) -> None:
    """What a file may set for this adapter is declared (or the undeclared rule) and enforced: every
    option is an ``__init__`` argument; what an export records of this very instance reads back (an
    adapter with a ``pretrained`` argument); the
    loaders' own arguments are refused, top-level and inside ``config``; each number option's upper
    bound holds; a string is no number."""
    from mirage_gsd.inference.export import reload_arguments
    from mirage_gsd.registry import FileOptionError, check_file_options, declared_file_options, list_backbones

    backbone = make()
    name = next(name for name in list_backbones() if isinstance(backbone, get_backbone_class(name)))
    declared = declared_file_options(name)
    arguments = [key for key in inspect.signature(type(backbone).__init__).parameters if key != "self"]
    assert set(declared) <= set(arguments), f"{name}: declares options __init__ does not take"
    if "pretrained" in arguments:  # what an export records to reload from its folder
        with tempfile.TemporaryDirectory() as folder:
            recorded = reload_arguments(backbone, Path(folder))
            assert check_file_options(name, recorded, "record") == recorded
    for key in ("weights_only", "trust_remote_code", "dtype", "device_map"):
        with pytest.raises(FileOptionError, match=f"takes no option '{key}'"):
            check_file_options(name, {key: False}, "file")
    if "config" in declared:
        for pretrained in (None, "some/folder"):
            with pytest.raises(FileOptionError, match="config: refused 'weights_only': a loader argument"):
                check_file_options(name, {"pretrained": pretrained, "config": {"weights_only": False}}, "file")
    numbers = {key: option for key, option in declared.items() if option.kind in ("int", "float")}
    numbers.update({key: item for key, option in declared.items() if option.kind == "any_of"
                    for item in option.items if item.kind in ("int", "float")})
    assert numbers, f"{name}: no number option to check the bounds of"
    for key, option in numbers.items():
        assert check_file_options(name, {key: int(option.high)}, "file") == {key: int(option.high)}
        with pytest.raises(FileOptionError, match=rf"file\.{key}: expected .*got {int(option.high) + 1}"):
            check_file_options(name, {key: int(option.high) + 1}, "file")
        with pytest.raises(FileOptionError, match=rf"file\.{key}: expected"):
            check_file_options(name, {key: "1"}, "file")


CONTRACT_CHECKS = (
    check_forward,
    check_infer,
    check_output_flag,
    check_lora_targets,
    check_lora_gradients,
    check_teacher_and_merge,
    check_parameter_groups,
    check_file_options,
)
