"""bench/mask_architectures.py: the mask head on the teacher's features trains its head and only its head
(the teacher stays frozen and in eval mode through Lightning's train()), and answers the U-Net's calls
so the mask task's gate choice and scoring run on it unchanged."""

import importlib.util
from pathlib import Path

import pytest
import torch

from mirage_gsd.gsd.mask.module import balanced_bce

BENCH = Path(__file__).resolve().parents[1] / "bench" / "mask_architectures.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("mask_architectures_bench", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _batch(seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    images = torch.rand(4, 3, 48, 64, generator=generator)
    roi = torch.zeros(4, 1, 96, 128)
    roi[:2, :, 30:70, 40:90] = 1  # two paintings, two all-zero images
    return images, roi


@pytest.mark.parametrize("head", ["1x1", "3x3"])
def test_training_moves_the_head_and_leaves_the_teacher_frozen(bench, head):
    torch.manual_seed(0)
    module = bench.head_module_class()(head=head, input_size=(96, 128),
                                       optimizer=lambda params: torch.optim.AdamW(params, lr=1e-2, weight_decay=1e-2))
    network = module.network
    teacher_before = {k: v.clone() for k, v in network.teacher.state_dict().items()}
    head_before = [p.detach().clone() for p in network.head.parameters()]
    optimizer = module.configure_optimizers()
    trained = {id(p) for group in optimizer.param_groups for p in group["params"]}
    assert trained == {id(p) for p in network.head.parameters()}  # the optimizer never sees the teacher
    module.train()
    assert not network.teacher.training
    assert network.head.training
    images, roi = _batch()
    for _ in range(3):
        optimizer.zero_grad()
        balanced_bce(module.network(images), roi).backward()
        optimizer.step()
    for key, value in network.teacher.state_dict().items():
        assert torch.equal(value, teacher_before[key]), key
    assert all(p.grad is None for p in network.teacher.parameters())
    assert any(not torch.equal(p, before) for p, before in zip(network.head.parameters(), head_before, strict=True))


def test_the_head_answers_the_unet_calls_the_mask_task_makes(bench):
    from mirage_gsd.gsd.mask.network import GateSettings
    from mirage_gsd.registry import create_backbone

    torch.manual_seed(0)
    network = bench.build_head_network(create_backbone("dpt_dinov2"), "1x1", (24, 32)).eval()
    images, _ = _batch()
    assert network(images).shape == (4, 1, 24, 32)
    probability = network.probability(images, (96, 128))
    assert probability.shape == (4, 1, 96, 128)
    assert probability.min() >= 0
    assert probability.max() <= 1
    network.set_gate(GateSettings(0.4, 5, 2.0))
    assert network.gate == GateSettings(0.4, 5, 2.0)
    mask, gate = network.gate_map(images)
    assert mask.shape == gate.shape == (4, 1, 48, 64)
    # the head alone on captured features gives what the whole network gives
    torch.testing.assert_close(network.head_logits(network.features(images)), network(images))
