"""LoRA wiring, finetuning modes and teachers (mirage_gsd/gsd/lora.py) on the tiny Depth-Anything."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file
from torch import nn

from backbones.dpt_dinov2 import ARCHITECTURES, DPTDinoV2
from mirage_gsd.gsd.lora import (
    LoRASettings,
    adapters_disabled,
    apply_lora,
    configure_finetuning,
    count_trainable,
    is_lora_parameter,
    load_lora_state_dict,
    lora_state_dict,
    make_teacher,
    merge_lora,
    trainable_summary,
)


def tiny(seed: int = 0) -> DPTDinoV2:
    torch.manual_seed(seed)
    return DPTDinoV2().eval()


def images(batch: int = 2) -> torch.Tensor:
    return torch.rand(batch, 3, 56, 70, generator=torch.Generator().manual_seed(0))


def predict(module: nn.Module, pixels: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return module(pixels)


def randomize_lora_up(backbone: DPTDinoV2, seed: int = 1) -> None:
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, parameter in backbone.named_parameters():
            if ".lora_B." in name:
                parameter.copy_(torch.randn(parameter.shape, generator=generator) * 0.1)


def expected_lora_count(hidden: int, layers: int, r: int = 16, mlp_ratio: int = 4, patch: int = 14) -> int:
    # LoRA on W (out x in) adds r * (in + out); the patch conv's A is a conv over 3 x patch x patch
    patch_embedding = r * (3 * patch * patch + hidden)
    mlp = 2 * r * (hidden + mlp_ratio * hidden)  # fc1 and fc2
    return patch_embedding + layers * mlp


def test_settings_default_to_the_paper():
    config = LoRASettings().lora_config(tiny())
    assert (config.r, config.lora_alpha, config.lora_dropout, config.bias) == (16, 32, 0.05, "none")


def test_count_trainable_and_summary():
    module = nn.Module()
    module.trained = nn.Parameter(torch.zeros(1234))
    module.frozen = nn.Parameter(torch.zeros(55555), requires_grad=False)
    assert count_trainable(module) == (1234, 56789)
    assert trainable_summary(module) == "LoRA: 1,234 trainable of 56,789 (2.17%)"


def test_tiny_lora_count_matches_the_formula():
    backbone = apply_lora(tiny())
    trainable, total = count_trainable(backbone)
    assert trainable == expected_lora_count(hidden=32, layers=4)
    assert total == trainable + count_trainable(tiny())[1]


def test_large_lora_count_on_the_meta_device():
    # Depth-Anything-V2-Large: ViT-L/14, 24 layers of width 1024; the paper reports ~4M LoRA weights
    with torch.device("meta"):
        backbone = apply_lora(DPTDinoV2(config=ARCHITECTURES["vitl"]))
    trainable, total = count_trainable(backbone)
    assert trainable == expected_lora_count(hidden=1024, layers=24) == 3_957_952
    assert 335_000_000 < total - trainable < 336_000_000  # DAv2-L has 335.3M parameters


def test_lora_state_dict_round_trip():
    source = apply_lora(tiny())
    randomize_lora_up(source)
    state = lora_state_dict(source)
    assert state
    assert all(is_lora_parameter(key) for key in state)
    assert sum(value.numel() for value in state.values()) == count_trainable(source)[0]

    target = apply_lora(tiny())  # same base weights, zero lora_B
    assert not torch.allclose(predict(target, images()), predict(source, images()))
    load_lora_state_dict(target, state)
    torch.testing.assert_close(predict(target, images()), predict(source, images()), rtol=0, atol=0)

    with pytest.raises(KeyError, match="unknown"):
        load_lora_state_dict(target, {**state, "base_model.model.head.conv3.lora_A.weight": torch.zeros(1)})


def test_merged_model_saves_a_plain_checkpoint(tmp_path):
    backbone = apply_lora(tiny())
    randomize_lora_up(backbone)
    student = predict(backbone, images())
    merge_lora(backbone)
    backbone.model.save_pretrained(str(tmp_path))
    keys = load_file(str(tmp_path / "model.safetensors"))
    assert not [key for key in keys if "lora" in key or "base_layer" in key]
    reloaded = DPTDinoV2(pretrained=str(tmp_path), local_files_only=True, input_size=backbone.input_size).eval()
    torch.testing.assert_close(predict(reloaded, images()), student, rtol=1e-4, atol=1e-5)


def test_lora_teacher_shares_weights_and_restores_the_mode():
    reference = predict(tiny(), images())
    student = apply_lora(tiny()).train()
    randomize_lora_up(student)
    teacher = make_teacher(student, "lora")
    assert list(teacher.parameters()) == []
    teacher_prediction = teacher(images())
    assert not teacher_prediction.requires_grad
    torch.testing.assert_close(teacher_prediction, reference)
    assert student.training
    assert all(module.training for module in student.modules())
    with adapters_disabled(student), adapters_disabled(student):  # nesting leaves adapters off, then on
        pass
    assert not torch.allclose(predict(student.eval(), images()), reference)


@pytest.mark.parametrize("mode", ["encoder", "decoder"])
def test_full_finetuning_modes_train_one_group_against_a_frozen_copy(mode):
    student = configure_finetuning(tiny(), mode)
    group = student.encoder_parameters() if mode == "encoder" else student.decoder_parameters()
    assert {id(p) for p in student.parameters() if p.requires_grad} == {id(p) for p in group}

    teacher = make_teacher(student, mode)
    teacher.train()
    assert not teacher.training
    assert not any(p.requires_grad for p in teacher.parameters())
    before = predict(teacher, images())
    optimizer = torch.optim.SGD([p for p in student.parameters() if p.requires_grad], lr=0.5)
    student(images()).mean().backward()
    optimizer.step()
    assert not torch.allclose(predict(student, images()), before)  # the student moved
    torch.testing.assert_close(teacher(images()), before, rtol=0, atol=0)  # the teacher did not


def test_errors_name_the_problem():
    with pytest.raises(RuntimeError, match="apply_lora first"), adapters_disabled(tiny()):
        pass
    with pytest.raises(RuntimeError, match="apply_lora first"):
        make_teacher(tiny(), "lora")
    backbone = apply_lora(tiny())
    with pytest.raises(RuntimeError, match="already has LoRA"):
        apply_lora(backbone)
    with pytest.raises(ValueError, match="unknown finetuning mode"):
        configure_finetuning(tiny(), "head")


def test_include_attention_widens_the_targets():
    narrow = count_trainable(apply_lora(tiny()))[0]
    wide = count_trainable(apply_lora(tiny(), LoRASettings(include_attention=True)))[0]
    hidden, layers, r = 32, 4, 16
    assert wide - narrow == layers * 4 * r * (hidden + hidden)  # q, k, v, o: 32 -> 32 each


# --- sizing an adapter, and reading a saved one as data --------------------------------------------


def test_the_adapter_estimate_is_the_count_peft_builds():
    from mirage_gsd.gsd.lora import adapter_parameters

    backbone = tiny()
    settings = LoRASettings(r=4, alpha=8, modules_to_save=["head.conv3"])
    estimate = adapter_parameters(backbone.model, settings.lora_config(backbone))
    apply_lora(backbone, settings)
    assert estimate == count_trainable(backbone)[0] > 0  # peft's own count: LoRA plus the saved copy


def test_an_adapter_over_the_budget_is_refused_before_peft_builds_it():
    """Three 16384-wide linears at r 4096: 3 x 4096 x 32768 = 3 x 2^27 parameters, over 2^28; two fit exactly."""
    from peft import LoraConfig

    from backbones.budget import MAX_ADAPTER_PARAMETERS, BudgetExceeded
    from mirage_gsd.gsd.lora import check_adapter_budget

    with torch.device("meta"):  # shapes only: the layers themselves would be 3 GiB
        layers = nn.Sequential(*(nn.Linear(16384, 16384) for _ in range(3)))
    assert MAX_ADAPTER_PARAMETERS == 2 * 4096 * 32768
    check_adapter_budget(layers, LoraConfig(r=4096, target_modules=["0", "1"]), "two")
    with pytest.raises(BudgetExceeded, match="three: r = 4096 on its targets is 402,653,184 adapter parameters"):
        check_adapter_budget(layers, LoraConfig(r=4096, target_modules=["0", "1", "2"]), "three")
    with pytest.raises(BudgetExceeded, match=r"rank: r = 4097 is outside \[1, 4096\]"):
        check_adapter_budget(layers, LoraConfig(r=4097, target_modules=["0"]), "rank")


@pytest.fixture
def saved_adapter(tmp_path):
    from mirage_gsd.gsd.lora import save_adapter

    backbone = apply_lora(tiny(), LoRASettings(r=4, alpha=8))
    save_adapter(backbone, str(tmp_path / "adapter"))
    return tmp_path / "adapter"


def test_a_saved_adapter_reads_back_as_the_projects_own_settings(saved_adapter):
    from mirage_gsd.gsd.lora import attach_saved_adapter, read_adapter_config

    config = read_adapter_config(str(saved_adapter))
    assert (config.r, config.lora_alpha, config.lora_dropout, config.bias) == (4, 8, 0.05, "none")
    backbone = attach_saved_adapter(tiny(), str(saved_adapter))
    assert sum(is_lora_parameter(name) for name, _ in backbone.named_parameters()) > 0


@pytest.mark.parametrize(("settings", "expected"), [
    ({"megatron_config": {"tensor_model_parallel_size": 1}}, "megatron_config: refused"),  # imports megatron_core
    ({"init_lora_weights": "pissa"}, "init_lora_weights: refused 'pissa'"),  # an SVD of every weight
    ({"rank_pattern": {"fc1": 2**27}}, "rank_pattern: refused"),  # ranks past r's bound
    ({"peft_type": "LOHA"}, "peft_type/task_type: expected a plain LORA adapter"),
    ({"r": "4"}, "r: expected an integer"),
    ({"brand_new_option": 1}, "brand_new_option: refused 1: .*not a LoRA setting"),
])
def test_a_saved_adapters_config_is_data(saved_adapter, settings, expected):
    import json

    from mirage_gsd.gsd.lora import attach_saved_adapter

    config_file = saved_adapter / "adapter_config.json"
    config_file.write_text(json.dumps({**json.loads(config_file.read_text()), **settings}))
    with pytest.raises(ValueError, match=expected) as refused:
        attach_saved_adapter(tiny(), str(saved_adapter))
    assert str(refused.value).startswith(f"{config_file}: ")
    assert "\n" not in str(refused.value)


def test_a_saved_adapter_of_another_rank_than_its_config_is_one_line(saved_adapter):
    import json

    from mirage_gsd.gsd.lora import attach_saved_adapter

    config_file = saved_adapter / "adapter_config.json"
    config_file.write_text(json.dumps({**json.loads(config_file.read_text()), "r": 8}))
    with pytest.raises(ValueError, match=r"adapter_model.safetensors: tensor '.*lora_A.*' has shape \[4, .*not of rank 8"):
        attach_saved_adapter(tiny(), str(saved_adapter))
