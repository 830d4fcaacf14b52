"""Mixed precision: one fit step and one test batch per built-in backbone under 32, bf16 and fp16
autocast, on the CPU path and on the forced device path (``geometry.checks.host_reads_are_free``)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from lightning.pytorch import Trainer
from lightning.pytorch.plugins.precision import MixedPrecision

from mirage_gsd import geometry as G
from mirage_gsd.gsd.data.datamodule import MirageDataModule
from mirage_gsd.gsd.lora import LoRASettings
from mirage_gsd.gsd.losses import GSDLoss
from mirage_gsd.gsd.module import GSDModule

from _paths import split_benchmark

BACKBONES = ("dpt_dinov2", "zoedepth", "unet_diffusion")
# what each precision must make the student's layers compute in
LAYER_DTYPE = {"32": torch.float32, "bf16-mixed": torch.bfloat16, "16-mixed": torch.float16}
# the U-Net's autocast path at 16 px, a quarter of its tiny default's 64 px a side (CPU half precision is slow)
SMALL_INPUT = {"unet_diffusion": {"processing_resolution": 16}}


@pytest.fixture(scope="module")
def benchmark(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("precision")
    split_benchmark(root)
    return root


def _precision_args(precision: str, init_scale: float = 2.0**16) -> dict:
    # Trainer(precision="16-mixed") on a CPU silently runs bf16; the plugin keeps fp16 autocast
    # (and its grad scaler), which is what a GPU user's 16-mixed runs
    if precision == "16-mixed":
        scaler = torch.amp.GradScaler("cpu", init_scale=init_scale)
        return {"plugins": [MixedPrecision("16-mixed", "cpu", scaler=scaler)]}
    return {"precision": precision}


def _record_layer_dtypes(module: torch.nn.Module) -> list[torch.dtype]:
    """Output dtypes of the student's first conv/linear layer, appended on every call."""
    seen: list[torch.dtype] = []
    layer = next(m for m in module.student.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear)))
    layer.register_forward_hook(lambda _m, _i, out: seen.append(out.dtype))
    return seen


@pytest.mark.parametrize("path", ["cpu", "device"])
@pytest.mark.parametrize("precision", list(LAYER_DTYPE))
@pytest.mark.parametrize("backbone", BACKBONES)
def test_fit_step_and_test_batch(benchmark, tmp_path, monkeypatch, backbone, precision, path):
    if path == "device":
        monkeypatch.setattr(G.checks, "host_reads_are_free", lambda x: False)
    torch.manual_seed(0)
    module = GSDModule(backbone=backbone, lora=LoRASettings(r=2, alpha=4), results_dir=str(tmp_path),
                       backbone_args=SMALL_INPUT.get(backbone))
    layer_dtypes = _record_layer_dtypes(module)
    data = MirageDataModule(root=str(benchmark / "images"), manifest=str(benchmark / "instances.jsonl"),
                            batch_size=2, full_size=(42, 56), crop_size=(42, 56))
    trainer = Trainer(accelerator="cpu", max_steps=1, limit_val_batches=0, limit_test_batches=1, logger=False,
                      enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                      default_root_dir=str(tmp_path), **_precision_args(precision))
    trainer.fit(module, data)
    assert trainer.global_step == 1
    assert layer_dtypes, "autocast did not run as asked"
    assert set(layer_dtypes) == {LAYER_DTYPE[precision]}, "autocast did not run as asked"
    loss = trainer.callback_metrics["train/loss"]
    assert loss.dtype == torch.float32
    assert math.isfinite(float(loss))

    layer_dtypes.clear()
    trainer.test(module, data, verbose=False)
    assert set(layer_dtypes) == {LAYER_DTYPE[precision]}
    table = module.last_results["test"]
    for who in ("student", "teacher"):
        assert table[who]["n"] == 2  # one test batch of 2 instances
        for key in ("dcs", "ccs", "bg_r2"):
            assert math.isfinite(table[who][key]), (who, key)


def _loss_inputs(batch: int = 2, size=(40, 52), dtype=torch.float32, seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    h, w = size
    roi = torch.zeros(batch, 1, h, w)
    roi[:, :, 12:28, 16:36] = 1
    ys, xs = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij")
    teacher = (1 + 0.5 * xs + 0.3 * ys + 0.2 * roi[:, 0]).unsqueeze(1).expand(batch, 1, h, w).contiguous()
    student = teacher + 0.05 * torch.randn(batch, 1, h, w, generator=generator)
    view = {"student": student.to(dtype), "teacher": teacher.to(dtype), "roi": roi, "instances": roi.clone()}
    return view, torch.tensor([False, True][:batch])


@pytest.mark.parametrize("path", ["cpu", "device"])
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_loss_of_half_precision_maps_is_the_float32_loss_of_the_same_values(monkeypatch, dtype, path):
    """Autocast outputs are upcast, not computed in: the loss equals float32's on the rounded values."""
    if path == "device":
        monkeypatch.setattr(G.checks, "host_reads_are_free", lambda x: False)
    torch.manual_seed(0)
    loss = GSDLoss()
    view, negative = _loss_inputs(dtype=dtype)
    rounded = {k: (v.float() if k in ("student", "teacher") else v) for k, v in view.items()}
    with torch.autocast("cpu", dtype=dtype):
        torch.manual_seed(1)  # the random half-ring plane supports
        half = loss(view, view, negative)
    torch.manual_seed(1)
    full = loss(rounded, rounded, negative)
    assert half["loss"].dtype == torch.float32
    torch.testing.assert_close(half["loss"], full["loss"], rtol=1e-6, atol=1e-7)
    for key in ("crop/plane", "crop/seam", "crop/bg_depth", "full/gate"):
        torch.testing.assert_close(half[key], full[key], rtol=1e-6, atol=1e-7)


def test_plane_fit_solves_half_precision_systems_in_float32():
    """fit_planes_at on bf16/fp16 lists: LU has no half kernels; the result matches float32's."""
    generator = torch.Generator().manual_seed(0)
    x = torch.rand(2, 200, generator=generator) * 2 - 1
    y = torch.rand(2, 200, generator=generator) * 2 - 1
    z = 0.3 * x - 0.2 * y + 0.5
    weights = torch.ones(2, 1, 200)
    reference = G.fit_planes_at(z, x, y, weights)
    for dtype in (torch.bfloat16, torch.float16):
        coeffs = G.fit_planes_at(z.to(dtype), x.to(dtype), y.to(dtype), weights)
        assert coeffs.dtype == dtype
        torch.testing.assert_close(coeffs.float(), reference, atol=0.02, rtol=0.02)


def test_sample_coords_in_bfloat16_on_the_cpu_path():
    index = torch.tensor([[0, 5, 11]])
    x, y = G.sample_coords(index, 3, 4, torch.bfloat16)
    assert x.dtype == y.dtype == torch.bfloat16
    # pixel 5 of a 3x4 grid is row 1, column 1: x = -1 + 2/3, y = 0
    torch.testing.assert_close(x.float(), torch.tensor([[-1.0, -1 / 3, 1.0]]), atol=1e-2, rtol=0)
    torch.testing.assert_close(y.float(), torch.tensor([[-1.0, 0.0, 1.0]]), atol=1e-2, rtol=0)


# --- memory options: gradient checkpointing and view-by-view backward --------------------------


def _count_layer_calls(module: GSDModule) -> dict[str, int]:
    """Calls of every frozen conv/linear of the student, by name (checkpointing re-runs some in backward)."""
    calls: dict[str, int] = {}
    for name, layer in module.student.named_modules():
        if isinstance(layer, (torch.nn.Linear, torch.nn.Conv2d)) and "lora_" not in name:
            layer.register_forward_hook(lambda *_, name=name: calls.__setitem__(name, calls.get(name, 0) + 1))
    return calls


def _lora_gradients(module: GSDModule) -> dict[str, torch.Tensor]:
    return {n: p.grad.clone() for n, p in module.named_parameters() if p.requires_grad and p.grad is not None}


@pytest.mark.parametrize("backbone", BACKBONES)
def test_gradient_checkpointing_gives_the_same_gradients_and_recomputes_only_when_enabled(backbone):
    from test_module import tiny_batch

    batch = tiny_batch()
    grads, calls = {}, {}
    for checkpointing in (False, True):
        torch.manual_seed(0)
        module = GSDModule(backbone=backbone, backbone_args={"gradient_checkpointing": checkpointing},
                           lora=LoRASettings(r=2, alpha=4, dropout=0.0))
        module.train()
        layer_calls = _count_layer_calls(module)
        torch.manual_seed(1)
        module.training_step(batch, 0).backward()
        grads[checkpointing], calls[checkpointing] = _lora_gradients(module), max(layer_calls.values())
    # student and teacher pass each layer once per view; checkpointing re-runs the student's passes in backward
    assert calls[False] == 4, calls
    assert calls[True] == 6, calls
    assert grads[False].keys() == grads[True].keys()
    assert grads[False]
    for name, grad in grads[False].items():
        torch.testing.assert_close(grads[True][name], grad, rtol=1e-4, atol=1e-6, msg=name)




def _fit_one_step(benchmark, tmp_path, view_backward: str, precision: str, accumulate: int = 2):
    """Parameters after one optimizer step (over ``accumulate`` batches, clipped) and the backward count."""
    from lightning.pytorch.callbacks import Callback

    class BackwardCounter(Callback):
        count = 0

        def on_before_backward(self, trainer, pl_module, loss):
            BackwardCounter.count += 1

    torch.manual_seed(0)
    module = GSDModule(backbone="dpt_dinov2", lora=LoRASettings(r=2, alpha=4, dropout=0.0), view_backward=view_backward,
                       optimizer=lambda params: torch.optim.SGD(params, lr=1.0), results_dir=str(tmp_path))
    data = MirageDataModule(root=str(benchmark / "images"), manifest=str(benchmark / "instances.jsonl"),
                            batch_size=2, full_size=(42, 56), crop_size=(42, 56), hflip=0.0, jitter=0.0)
    before = {n: p.detach().clone() for n, p in module.named_parameters() if p.requires_grad}
    counter = BackwardCounter()
    trainer = Trainer(accelerator="cpu", max_steps=1, limit_val_batches=0, logger=False, enable_checkpointing=False,
                      enable_progress_bar=False, enable_model_summary=False, default_root_dir=str(tmp_path),
                      accumulate_grad_batches=accumulate, gradient_clip_val=1e-2, callbacks=[counter],
                      **_precision_args(precision, init_scale=16.0))  # 2^16 overflows fp16 and skips the step
    trainer.fit(module, data)
    steps = {n: before[n] - p.detach() for n, p in module.named_parameters() if p.requires_grad}
    return steps, BackwardCounter.count


@pytest.mark.parametrize("precision", ["32", "16-mixed"])
def test_sequential_view_backward_takes_the_joint_step(benchmark, tmp_path, precision):
    """Same clipped, accumulated SGD step as the joint loss, with two backward passes per batch instead of one."""
    joint, joint_backwards = _fit_one_step(benchmark, tmp_path / "joint", "joint", precision)
    sequential, sequential_backwards = _fit_one_step(benchmark, tmp_path / "sequential", "sequential", precision)
    assert joint_backwards == 2
    assert sequential_backwards == 4
    total = torch.sqrt(sum(step.square().sum() for step in joint.values()))
    assert float(total) == pytest.approx(1e-2, rel=1e-3)  # the clip binds: the test sees the clipping too
    tolerance = {"32": 1e-5, "16-mixed": 2e-3}[precision]
    for name, step in joint.items():
        torch.testing.assert_close(sequential[name], step, rtol=tolerance, atol=tolerance * 1e-2, msg=name)


def test_view_backward_is_checked():
    with pytest.raises(ValueError, match="view_backward"):
        GSDModule(view_backward="both")
