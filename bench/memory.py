"""Activation memory of the paper recipe (DAv2-L, 480x640 views, bf16 autocast) and what fits a GPU.

Sums the tensors autograd saves for backward (``torch.autograd.graph.saved_tensors_hooks``; each
storage counted once, parameters not counted) over one view's forward (student with gradients,
teacher without, the GSD loss) of a DAv2-L-shaped model with random weights, on the CPU.

The ViT-L encoder is built at reduced depth (``--depths``, default 4 and 8 layers; the DPT neck,
head and loss do not depend on depth) and extrapolated linearly per layer to its 24 layers, and
each figure is taken at batch 1 and 2, so the difference is the cost per image and the rest is
per forward (e.g. the bf16 weight copies autocast keeps for backward). With ``gradient_checkpointing``
the encoder's layers keep only their inputs (counted by a hook on each layer, since checkpointing
hides the rest from the outer hook) and one layer's activations come back at a time in backward.

Estimated peak = fp32 weights + AdamW state of the trainable parameters + the views held at once x
(batch / accumulation x per image + per forward) [+ one recomputed layer]. Not counted: backward's
transient buffers and allocator fragmentation, hence the 85% margin the table applies.
Run: .venv/bin/python bench/memory.py [--size 480 640] [--batch 8] [--depths 4 8] [--threads 1]
"""

from __future__ import annotations

import argparse
import contextlib

import torch

from backbones.dpt_dinov2 import ARCHITECTURES, PRETRAINED_INPUT_SIZE
from mirage_gsd.gsd.lora import LoRASettings
from mirage_gsd.gsd.module import GSDModule
from mirage_gsd.threads import add_threads_argument, set_threads

GIB = 2**30
FULL_DEPTH = 24  # ViT-L
CARDS_GB = (40, 80)
MARGIN = 0.85  # share of a card the estimate may use (allocator and backward transients are not counted)


def vitl_config(depth: int) -> dict:
    """DAv2-L's architecture with ``depth`` encoder layers, tapped evenly (the real one taps 5, 12, 18, 24)."""
    config = {key: (dict(value) if isinstance(value, dict) else value) for key, value in ARCHITECTURES["vitl"].items()}
    config["backbone_config"]["num_hidden_layers"] = depth
    config["backbone_config"]["out_indices"] = [max(1, round(depth * k / 4)) for k in range(1, 5)]
    return config


def one_view_batch(batch: int, size: tuple[int, int], seed: int = 0) -> dict:
    """Images in [0, 1] with an ROI of about 40% (two instances), like a 3D-Mirage crop view."""
    generator = torch.Generator().manual_seed(seed)
    h, w = size
    roi = torch.zeros(batch, 1, h, w)
    roi[:, :, h // 5 : 4 * h // 5, w // 6 : w // 2] = 1
    second = torch.zeros_like(roi)
    second[:, :, h // 4 : 3 * h // 4, w // 2 + 8 : 5 * w // 6] = 1
    return {"crop": torch.rand(batch, 3, h, w, generator=generator), "crop_roi": torch.clamp(roi + second, 0, 1),
            "crop_instances": torch.cat([roi, second], 1), "is_negative": torch.zeros(batch, dtype=torch.bool)}


class SavedTensors:
    """Bytes autograd saves for backward inside the context: each storage once, parameters excluded."""

    def __init__(self, module: torch.nn.Module):
        self.skip = {p.untyped_storage().data_ptr() for p in module.parameters()}
        self.seen: dict[int, int] = {}

    def pack(self, tensor: torch.Tensor):
        storage = tensor.untyped_storage()
        pointer = storage.data_ptr()
        if pointer not in self.skip and pointer not in self.seen:
            self.seen[pointer] = storage.nbytes()
        return tensor

    @property
    def bytes(self) -> int:
        return sum(self.seen.values())


def measure(depth: int, batch: int, size: tuple[int, int], checkpointing: bool) -> dict[str, float]:
    """Saved bytes of one view's training forward, and (with checkpointing) the encoder layers' held inputs."""
    torch.manual_seed(0)
    module = GSDModule(backbone="dpt_dinov2", lora=LoRASettings(r=16, alpha=32, dropout=0.05),
                       backbone_args={"config": vitl_config(depth), "input_size": PRETRAINED_INPUT_SIZE,
                                      "gradient_checkpointing": checkpointing})
    module.train()
    layer_inputs = []
    handles = []
    if checkpointing:
        for layer in module.student.model.backbone.encoder.layer:
            def hold(_layer, args, kwargs):
                if torch.is_grad_enabled():  # the student's pass; the teacher's keeps nothing
                    hidden = args[0] if args else kwargs["hidden_states"]
                    layer_inputs.append(hidden.numel() * hidden.element_size())
            handles.append(layer.register_forward_pre_hook(hold, with_kwargs=True))
    data = one_view_batch(batch, size)
    saved = SavedTensors(module)
    with torch.autograd.graph.saved_tensors_hooks(saved.pack, lambda tensor: tensor), \
            torch.autocast("cpu", dtype=torch.bfloat16):
        out = module.loss(module._branch_inputs(data, "crop"), None, data["is_negative"])
    for handle in handles:
        handle.remove()
    trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
    del out
    return {"saved": saved.bytes, "held_inputs": sum(layer_inputs), "trainable": trainable}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, nargs=2, default=[480, 640], metavar=("H", "W"), help="view size (default 480 640)")
    parser.add_argument("--batch", type=int, default=8, help="the recipe's batch (default 8)")
    parser.add_argument("--depths", type=int, nargs=2, default=[4, 8], help="two reduced encoder depths to extrapolate from")
    add_threads_argument(parser)
    args = parser.parse_args()
    threads = set_threads(args.threads)
    size = tuple(args.size)
    low, high = args.depths
    print(f"threads: {threads}; DAv2-L (ViT-L/14 + DPT) with random weights, views {size[0]}x{size[1]} "
          f"(encoder input 518x686), bf16 autocast, LoRA r16; encoder measured at {low} and {high} layers, "
          f"extrapolated to {FULL_DEPTH}")
    figures = {}
    for checkpointing in (False, True):
        m = {(d, b): measure(d, b, size, checkpointing) for d in (low, high) for b in (1, 2)}

        def at_depth(key: str, b: int, m: dict = m) -> float:
            per_layer = (m[(high, b)][key] - m[(low, b)][key]) / (high - low)
            return m[(high, b)][key] + (FULL_DEPTH - high) * per_layer

        kept = {b: at_depth("saved", b) + at_depth("held_inputs", b) for b in (1, 2)}
        per_image = kept[2] - kept[1]
        per_forward = kept[1] - per_image
        # one layer's own activations for one image, from the run without checkpointing
        figures[checkpointing] = {"per_image": per_image, "per_forward": per_forward}
        if not checkpointing:
            layer_per_image = ((m[(high, 2)]["saved"] - m[(low, 2)]["saved"]) - (m[(high, 1)]["saved"] - m[(low, 1)]["saved"])) / (high - low)
            figures["layer_per_image"] = layer_per_image
            encoder_share = FULL_DEPTH * layer_per_image / per_image
        label = "gradient checkpointing" if checkpointing else "default"
        measured = ", ".join(f"{d}L b{b} {v['saved'] / GIB:.2f}" for (d, b), v in m.items())
        print(f"{label:<24} {per_image / GIB:6.2f} GiB per image per view, {per_forward / GIB:5.2f} GiB per forward "
              f"(saved at depth/batch: {measured} GiB)")
    print(f"one encoder layer: {figures['layer_per_image'] / GIB:.3f} GiB per image; the 24 layers are "
          f"{100 * encoder_share:.0f}% of the default per-image figure")

    full = GSDModule(backbone="dpt_dinov2", backbone_args={"config": vitl_config(FULL_DEPTH), "input_size": PRETRAINED_INPUT_SIZE},
                     lora=LoRASettings(r=16, alpha=32))
    weights = sum(p.numel() * p.element_size() for p in full.parameters())
    trainable = sum(p.numel() for p in full.parameters() if p.requires_grad)
    static = weights + trainable * 4 * 3  # fp32 weights; gradient + AdamW's two moments of the trainable ones
    del full
    print(f"static: {weights / GIB:.2f} GiB fp32 weights ({weights / 4 / 1e6:.0f}M parameters), "
          f"{trainable * 12 / GIB:.3f} GiB grads + AdamW state ({trainable / 1e6:.2f}M trainable)")
    print(f"\nestimated peak for batch {args.batch}, both views (GiB; 'fits' = under {int(MARGIN * 100)}% of the card)")
    print(f"{'option':<50} {'peak GiB':>9}  " + "  ".join(f"{c} GB" for c in CARDS_GB))
    for checkpointing in (False, True):
        for view_backward in ("joint", "sequential"):
            for accumulate in (1, 2, 4):
                if args.batch % accumulate:
                    continue
                f = figures[checkpointing]
                views = 2 if view_backward == "joint" else 1
                micro = args.batch // accumulate
                peak = static + views * (micro * f["per_image"] + f["per_forward"])
                if checkpointing:
                    peak += micro * figures["layer_per_image"]  # one layer recomputed at a time in backward
                name = (f"{'checkpointing' if checkpointing else 'no checkpointing'}, {view_backward} views, "
                        f"accumulate {accumulate}")
                fits = "  ".join(f"{'fits' if peak <= MARGIN * c * 1e9 else 'no':>5}" for c in CARDS_GB)
                print(f"{name:<50} {peak / GIB:9.1f}  {fits}")


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        main()
