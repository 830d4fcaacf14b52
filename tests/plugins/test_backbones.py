"""The backbone contract (``tests/_backbone_contract.py``), run on every registered adapter, and
Depth-Anything specifics."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch
from torch import nn
from transformers import DPTImageProcessorPil
from transformers.image_utils import IMAGENET_DEFAULT_MEAN, IMAGENET_DEFAULT_STD, PILImageResampling

from backbones.base import DepthBackbone
from backbones.dpt_dinov2 import DPTDinoV2, processed_size
from mirage_gsd.registry import create_backbone, list_backbones

from _backbone_contract import (
    BUILT_INS,
    BackboneFactory,
    check_file_options,
    check_forward,
    check_infer,
    check_lora_gradients,
    check_lora_targets,
    check_output_flag,
    check_parameter_groups,
    check_teacher_and_merge,
    predict_no_grad,
    random_images,
)


def factory(name: str) -> BackboneFactory:
    """``create_backbone(name)`` with no arguments (the contract: defaults are tiny), seeded."""

    def make() -> DepthBackbone:
        torch.manual_seed(0)
        return create_backbone(name)

    return make


def test_built_in_backbones_are_registered():
    assert set(list_backbones()) >= BUILT_INS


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

    def test_file_options(self, name):
        check_file_options(factory(name))


# --- dpt_dinov2 specifics ------------------------------------------------------------------------

def _tiny_dpt(**kwargs) -> DPTDinoV2:
    torch.manual_seed(0)
    return DPTDinoV2(**kwargs).eval()


def test_dpt_reloads_offline_from_a_local_folder(tmp_path):
    built = _tiny_dpt()
    built.save_pretrained(str(tmp_path))
    reloaded = DPTDinoV2(pretrained=str(tmp_path), local_files_only=True, input_size=built.input_size).eval()
    images = random_images(56, 70)
    torch.testing.assert_close(predict_no_grad(reloaded, images), predict_no_grad(built, images), rtol=0, atol=0)
    assert reloaded.output == "disparity"
    # the saved preprocessor config brings the processing size back; a folder without one gets 518
    assert DPTDinoV2(pretrained=str(tmp_path), local_files_only=True).input_size == built.input_size == 56
    (tmp_path / "preprocessor_config.json").unlink()
    assert DPTDinoV2(pretrained=str(tmp_path), local_files_only=True).input_size == 518


def test_dpt_export_has_an_image_processor_transformers_can_load(tmp_path):
    from transformers import AutoImageProcessor

    _tiny_dpt(input_size=70).save_pretrained(str(tmp_path))
    processor = AutoImageProcessor.from_pretrained(str(tmp_path))
    assert processor.size == {"height": 70, "width": 70}
    assert processor.ensure_multiple_of == 14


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
    ("size", "rule", "expected"),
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
    assert float(difference.mean()) < 0.01
    assert float(difference.max()) < 0.05


def test_dpt_output_follows_processed_size_when_not_resized():
    adapter = _tiny_dpt(resize_output=False)
    # 33x47 to 56: width scale 1.19 is closer to 1 -> height 39.3 -> 42, width 56
    assert tuple(predict_no_grad(adapter, random_images(33, 47)).shape) == (2, 1, 42, 56)
    assert tuple(_tiny_dpt()(random_images(33, 47)).shape) == (2, 1, 33, 47)


def test_dpt_batch_equals_single_images():
    adapter = _tiny_dpt()
    images = random_images(42, 84, batch=3)
    batched = predict_no_grad(adapter, images)
    singles = torch.cat([predict_no_grad(adapter, images[i : i + 1]) for i in range(3)])
    torch.testing.assert_close(batched, singles, rtol=1e-5, atol=1e-6)


def test_dpt_metric_variant_predicts_depth(tmp_path):
    metric = _tiny_dpt(config={"depth_estimation_type": "metric", "max_depth": 20})
    assert metric.output == "depth"
    prediction = predict_no_grad(metric, random_images(56, 70))
    assert float(prediction.min()) > 0.0
    assert float(prediction.max()) < 20.0
    metric.save_pretrained(str(tmp_path))
    assert DPTDinoV2(pretrained=str(tmp_path), local_files_only=True).output == "depth"
    assert _tiny_dpt().output == "disparity"


def test_dpt_random_init_is_not_dead():
    # transformers' own init gives ~1e-8 and mostly exact zeros behind the head's ReLU
    prediction = predict_no_grad(_tiny_dpt(), random_images(56, 70))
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
    assert len(mlp) == 2 * layers
    assert len(attention) == 4 * layers
    assert _matched(adapter, adapter.lora_target_modules()) == patch | mlp
    assert _matched(adapter, adapter.lora_target_modules(include_attention=True)) == patch | mlp | attention
    encoder = {id(parameter) for parameter in adapter.encoder_parameters()}
    for name in patch | mlp | attention:
        assert all(id(parameter) in encoder for parameter in adapter.model.get_submodule(name).parameters())


def test_dpt_tiny_config_overrides_keep_widths_consistent():
    adapter = _tiny_dpt(config={"backbone_config": {"hidden_size": 48, "num_hidden_layers": 8}})
    backbone_config = adapter.model.config.backbone_config
    assert backbone_config.hidden_size == 48
    assert backbone_config.out_indices == [2, 4, 6, 8]
    assert adapter.model.config.reassemble_hidden_size == 48
    assert math.isfinite(float(predict_no_grad(adapter, random_images(56, 70)).mean()))
