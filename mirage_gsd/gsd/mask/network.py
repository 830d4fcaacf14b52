"""The mirage-mask network and its gate settings: what a mask checkpoint and a ``mirage_mask/``
export hold (:func:`load_mask_network` reads both).

:class:`MaskUNet` is a small U-Net on RGB (about 93k parameters at the default widths) that sees
every image at its own ``input_size`` (the world's 96x128 views) and returns the per-pixel
probability that a pixel is painted illusion at the image's size. :class:`GateSettings` are the
threshold (the floor under which ``m`` is 0 in the gate, and the cut for binary masks), the
dilation and the blur that turn ``m`` into the gate ``m'`` (:func:`mirage_gsd.geometry.soften_mask`);
they are chosen on validation scenes by :class:`mirage_gsd.gsd.mask.module.MaskModule` and kept as
buffers, so they travel with the weights.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from backbones.budget import MAX_MASK_ACTIVATION_ELEMENTS, BudgetExceeded
from mirage_gsd import geometry as G

MASK_CONFIG = "config.json"
#: the record a mask checkpoint keeps of its fit: ``{"steps": N, "fast_dev_run": bool}``
MASK_FIT_RECORD = "mirage_mask_fit"
#: the U-Net's channels per level and its input size when a config or checkpoint names none
DEFAULT_WIDTHS, DEFAULT_INPUT_SIZE = (16, 32, 48), (96, 128)
MASK_WEIGHTS = "model.safetensors"


@dataclass(frozen=True)
class GateSettings:
    """How ``m`` becomes the gate (:func:`mirage_gsd.geometry.soften_mask`): ``m'`` = blur(dilate(m
    where m >= threshold)); with ``hard``, blur(dilate(1 where m >= threshold)).

    ``dilation`` and ``sigma`` are pixels of the mask's grid; ``dilation_share`` and ``sigma_share``
    add a share of the detected region's size (the square root of its pixel count), so a painting
    seen close up (a crop: a large region) gets a proportionally wider margin and the seam between
    teacher and student stays outside it; ``inside`` keeps the gate at ``m`` (1 with ``hard``) on
    the detected region itself, so the blur never lets the teacher back in there.
    """

    threshold: float = 0.5
    dilation: int = 3
    sigma: float = 1.0
    hard: bool = False
    dilation_share: float = 0.0
    sigma_share: float = 0.0
    inside: bool = False

    def values(self) -> list[float]:
        """The settings as the network's ``gate_settings`` buffer holds them."""
        return [self.threshold, self.dilation, self.sigma, float(self.hard), self.dilation_share, self.sigma_share,
                float(self.inside)]

    @classmethod
    def from_values(cls, values: list[float]) -> GateSettings:
        """The settings from a buffer of 3 (soft gates, written before hard ones existed), 4 (before
        region-relative ones) or 7 values."""
        values = [*values, *GATE_DEFAULTS[len(values):]]
        threshold, dilation, sigma, hard, dilation_share, sigma_share, inside = values
        return cls(float(threshold), int(round(dilation)), float(sigma), bool(hard), float(dilation_share),
                   float(sigma_share), bool(inside))

    def soften(self, mask: torch.Tensor) -> torch.Tensor:
        """The gate ``m'`` of probabilities ``mask`` (B, 1, H, W), at their size."""
        return G.soften_mask(mask, self.dilation, self.sigma, floor=self.threshold, hard=self.hard,
                             dilation_share=self.dilation_share, sigma_share=self.sigma_share, inside=self.inside)


#: the buffer's values of the default settings (what an older, shorter buffer is completed with)
GATE_DEFAULTS = GateSettings().values()


#: the one grid of gates every choice draws from: the mask's fit (soft gates, by soft IoU on the
#: validation scenes) and ``mask-gate`` (all of them, by what the gated student does on both views)
GRID_THRESHOLDS = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
GRID_DILATIONS = (1, 3, 5, 7, 9)
GRID_SIGMAS = (1.0, 2.0)
#: (dilation_share, sigma_share) of the region-relative gates: hard and kept whole inside the
#: detected region, the margin a share of the region's size (0.3 of a 40-px painting: 12 px)
GRID_SHARES = ((0.15, 0.05), (0.3, 0.05), (0.3, 0.1), (0.5, 0.1))


def gate_grid(thresholds=GRID_THRESHOLDS, dilations=GRID_DILATIONS, sigmas=GRID_SIGMAS, hard=(False, True),
              shares=GRID_SHARES) -> list[GateSettings]:
    """Every candidate gate: soft and hard gates of ``thresholds`` x ``dilations`` x ``sigmas``, then the
    region-relative hard gates (``shares``, each at every threshold, on the smallest fixed dilation and sigma)."""
    fixed = [GateSettings(float(t), int(d), float(s), bool(h))
             for h, t, d, s in itertools.product(hard, thresholds, dilations, sigmas)]
    relative = [GateSettings(float(t), int(min(dilations)), float(min(sigmas)), True, float(ds), float(ss), True)
                for (ds, ss), t in itertools.product(shares, thresholds)] if True in hard else []
    return fixed + relative


def _block(channels_in: int, channels_out: int) -> nn.Sequential:
    groups = 4 if channels_out % 4 == 0 else 1
    return nn.Sequential(
        nn.Conv2d(channels_in, channels_out, 3, padding=1), nn.GroupNorm(groups, channels_out), nn.SiLU(),
        nn.Conv2d(channels_out, channels_out, 3, padding=1), nn.GroupNorm(groups, channels_out), nn.SiLU(),
    )


class MaskUNet(nn.Module):
    """Per-pixel mirage probability from RGB: images (B, 3, H, W) in [0, 1] -> logits (B, 1, h, w) at
    :meth:`processed_size`.

    Args:
        widths: channels of each level, finest first (three levels: two poolings; each level more
            doubles the receptive field).
        input_size: ``(h, w)`` the network sees images of that aspect at (the world's 96x128 views);
            an image of another aspect keeps its aspect at the same pixel count (:meth:`processed_size`).
        scales: the scales the network also looks at an image at (1 = the processed size); ``m`` is
            the largest of the answers, each brought back to the processed size. A close-up then
            meets the painting at the scale of a whole view too, with no full view needed.
    """

    def __init__(self, widths: tuple[int, ...] = DEFAULT_WIDTHS, input_size: tuple[int, int] = DEFAULT_INPUT_SIZE,
                 scales: tuple[float, ...] = (1.0,)):
        super().__init__()
        widths = tuple(int(w) for w in widths)
        if len(widths) < 2 or min(widths) < 1:
            raise ValueError(f"mask widths must list at least two positive channel counts, got {widths}")
        scales = tuple(float(s) for s in scales)
        if not scales or not all(0.0 < s <= 1.0 for s in scales):
            raise ValueError(f"mask scales must be numbers in (0, 1], got {scales}")
        self.widths, self.input_size, self.scales = widths, tuple(int(v) for v in input_size), scales
        self.down = nn.ModuleList()
        channels = 3
        for width in widths:
            self.down.append(_block(channels, width))
            channels = width
        self.up = nn.ModuleList(_block(widths[k + 1] + widths[k], widths[k]) for k in reversed(range(len(widths) - 1)))
        self.head = nn.Conv2d(widths[0], 1, 1)
        # a mask that starts near "nothing is paint": most pixels are not
        nn.init.constant_(self.head.bias, -2.0)
        # gate settings, chosen on validation scenes (MaskModule); buffers, so they travel with the weights
        self.register_buffer("gate_settings", torch.tensor(GATE_DEFAULTS, dtype=torch.float64))

    @property
    def gate(self) -> GateSettings:
        return GateSettings.from_values(self.gate_settings.tolist())

    def set_gate(self, settings: GateSettings) -> None:
        self.gate_settings.copy_(torch.tensor(settings.values(), dtype=torch.float64))

    def processed_size(self, height: int, width: int) -> tuple[int, int]:
        """The size an image of ``(height, width)`` is seen at: ``input_size`` for its aspect, else the
        image's own aspect at ``input_size``'s pixel count, sides a multiple of the poolings' stride."""
        target_h, target_w = self.input_size
        if height * target_w == width * target_h:
            return self.input_size
        stride = 2 ** (len(self.widths) - 1)
        scale = math.sqrt(target_h * target_w / (height * width))
        return (max(stride, int(round(height * scale / stride)) * stride), max(stride, int(round(width * scale / stride)) * stride))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Logits (B, 1, h, w) at :meth:`processed_size`, at scale 1 only (training sees one scale a step)."""
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"mask network: images must be (B, 3, H, W), got {tuple(images.shape)}")
        x = images.float()
        size = self.processed_size(*x.shape[-2:])
        if tuple(x.shape[-2:]) != size:
            x = F.interpolate(x, size, mode="bilinear", align_corners=False, antialias=True)
        return self._logits(x)

    def _logits(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for k, block in enumerate(self.down):
            x = block(x if k == 0 else F.max_pool2d(x, 2, ceil_mode=True))
            skips.append(x)
        for block, skip in zip(self.up, reversed(skips[:-1]), strict=True):
            x = F.interpolate(x, skip.shape[-2:], mode="bilinear", align_corners=False)
            x = block(torch.cat([x, skip], dim=1))
        return self.head(x)

    def grid_probability(self, images: torch.Tensor) -> torch.Tensor:
        """``m`` in [0, 1] (B, 1, h, w) at :meth:`processed_size`, float32: the largest answer over :attr:`scales`."""
        logits = self(images).float()
        if len(self.scales) > 1 or self.scales[0] != 1.0:
            size = tuple(logits.shape[-2:])
            x = F.interpolate(images.float(), size, mode="bilinear", align_corners=False, antialias=True) \
                if tuple(images.shape[-2:]) != size else images.float()
            answers = [logits] if 1.0 in self.scales else []
            for scale in (s for s in self.scales if s != 1.0):
                shrunk = (max(1, round(size[0] * scale)), max(1, round(size[1] * scale)))
                small = self._logits(F.interpolate(x, shrunk, mode="bilinear", align_corners=False, antialias=True))
                answers.append(F.interpolate(small.float(), size, mode="bilinear", align_corners=False))
            logits = torch.stack(answers).amax(0)
        return torch.sigmoid(logits)

    def probability(self, images: torch.Tensor, size: tuple[int, int] | None = None) -> torch.Tensor:
        """``m`` in [0, 1]: (B, 1, H, W) at ``size`` (default: the images' own), in float32."""
        return self.gate_map(images, size, soften=False)[0]

    def gate_map(self, images: torch.Tensor, size: tuple[int, int] | None = None,
                 soften: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(m, m')`` at ``size`` (default: the images' own): the probability and the gate made from it
        with :attr:`gate` on the mask's own grid (where its pixel sizes were chosen), each resized
        bilinearly from there; one network pass gives both. ``soften=False``: ``(m, None)``."""
        mask = self.grid_probability(images)
        soft = self.gate.soften(mask) if soften else None
        size = tuple(images.shape[-2:]) if size is None else tuple(size)
        if tuple(mask.shape[-2:]) != size:
            mask = F.interpolate(mask, size, mode="bilinear", align_corners=False)
            soft = None if soft is None else F.interpolate(soft, size, mode="bilinear", align_corners=False)
        return mask, soft

    def config(self) -> dict:
        return {"architecture": "unet", "widths": list(self.widths), "input_size": list(self.input_size),
                "scales": list(self.scales), "gate": asdict(self.gate)}


#: the largest mask a file may ask for: a width is memory, so a stranger's config is bounded first
MAX_MASK_WIDTH, MAX_MASK_LEVELS, MAX_MASK_SIDE = 1024, 6, 4096
MASK_CONFIG_KEYS = ("architecture", "widths", "input_size", "scales", "gate")
MAX_MASK_SCALES = 4


def _whole(value, low: int, high: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and low <= value <= high


def _real(value, low: float, high: float) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and low <= value <= high


def check_mask_activations(widths, input_size, where: str = "mirage mask") -> None:
    """Refuse, naming ``where``, a mask whose activations for one image, ``sum(widths) x h x w``
    elements, pass :data:`~backbones.budget.MAX_MASK_ACTIVATION_ELEMENTS` (each width and side may be
    within its own bound and their product still many gigabytes)."""
    elements = sum(widths) * input_size[0] * input_size[1]
    if elements > MAX_MASK_ACTIVATION_ELEMENTS:
        raise BudgetExceeded(f"{where}: widths {list(widths)} at {input_size[0]}x{input_size[1]} are {elements:,} "
                             f"activation elements per image, over the budget of {MAX_MASK_ACTIVATION_ELEMENTS:,} "
                             "(backbones.budget.MAX_MASK_ACTIVATION_ELEMENTS)")


def check_mask_config(config, where: str = "mirage mask") -> None:
    """Refuse, in one ``ValueError`` naming ``where`` and the key, a mask config that is not what
    :meth:`MaskUNet.config` writes: the config comes from a file (a checkpoint, a ``config.json``),
    and is checked as data before anything is built from it."""
    if not isinstance(config, dict):
        raise ValueError(f"{where}: the mask config is a {type(config).__name__}, not a mapping")
    unknown = sorted(set(config) - set(MASK_CONFIG_KEYS), key=str)
    if unknown:
        raise ValueError(f"{where}: unknown mask config key {unknown[0]!r} (it takes {', '.join(MASK_CONFIG_KEYS)})")
    if config.get("architecture", "unet") != "unet":
        raise ValueError(f"{where}: unknown architecture {config.get('architecture')!r} (this version builds 'unet')")
    widths = config.get("widths", list(DEFAULT_WIDTHS))
    if not (isinstance(widths, (list, tuple)) and 1 <= len(widths) <= MAX_MASK_LEVELS
            and all(_whole(width, 1, MAX_MASK_WIDTH) for width in widths)):
        raise ValueError(f"{where}: widths must be 1 to {MAX_MASK_LEVELS} integers in [1, {MAX_MASK_WIDTH}], got {widths!r}")
    size = config.get("input_size", list(DEFAULT_INPUT_SIZE))
    if not (isinstance(size, (list, tuple)) and len(size) == 2 and all(_whole(side, 8, MAX_MASK_SIDE) for side in size)):
        raise ValueError(f"{where}: input_size must be two integers in [8, {MAX_MASK_SIDE}], got {size!r}")
    check_mask_activations(widths, size, where)
    scales = config.get("scales", [1.0])
    if not (isinstance(scales, (list, tuple)) and 1 <= len(scales) <= MAX_MASK_SCALES
            and all(_real(scale, 0.125, 1.0) for scale in scales)):
        raise ValueError(f"{where}: scales must be 1 to {MAX_MASK_SCALES} numbers in [0.125, 1], got {scales!r}")
    gate = config.get("gate", {})
    checks = {"threshold": lambda v: _real(v, 0.0, 1.0), "dilation": lambda v: _whole(v, 1, 255),
              "sigma": lambda v: _real(v, 0.0, 64.0), "hard": lambda v: isinstance(v, bool),
              "dilation_share": lambda v: _real(v, 0.0, 4.0), "sigma_share": lambda v: _real(v, 0.0, 4.0),
              "inside": lambda v: isinstance(v, bool)}
    if not isinstance(gate, dict) or set(gate) - set(checks):
        raise ValueError(f"{where}: gate must be a mapping of {', '.join(checks)}, got {gate!r}")
    for key, value in gate.items():
        if not checks[key](value):
            raise ValueError(f"{where}: gate.{key} = {value!r} is out of range")


def mask_from_config(config: dict, where: str = "mirage mask") -> MaskUNet:
    check_mask_config(config, where)
    network = MaskUNet(tuple(config.get("widths", DEFAULT_WIDTHS)), tuple(config.get("input_size", DEFAULT_INPUT_SIZE)),
                       tuple(config.get("scales", (1.0,))))
    if "gate" in config:
        network.set_gate(GateSettings(**config["gate"]))
    return network


def complete_gate_buffer(state: dict, key: str) -> dict:
    """``state`` with its gate buffer ``key`` completed to today's length: a buffer written before
    gates could be hard (3 values) or region-relative (4) keeps its gate, the new settings at their
    defaults (off)."""
    gate = state.get(key)
    if isinstance(gate, torch.Tensor) and gate.ndim == 1 and len(gate) in (3, 4):
        return {**state, key: torch.tensor(GateSettings.from_values(gate.tolist()).values(), dtype=torch.float64)}
    return state


def _load_weights(network: MaskUNet, state: dict, where: str) -> MaskUNet:
    """The weights into ``network``, a missing, extra or wrong-shape tensor one ``ValueError`` naming ``where``."""
    expected = network.state_dict()
    state = complete_gate_buffer(state, "gate_settings")
    for key in sorted(set(expected) | set(state)):
        if key not in state:
            raise ValueError(f"{where}: the mask's weights lack {key!r}")
        if key not in expected:
            raise ValueError(f"{where}: the mask's weights hold an unknown tensor {key!r}")
        value = state[key]
        if not isinstance(value, torch.Tensor) or value.shape != expected[key].shape:
            shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise ValueError(f"{where}: mask tensor {key!r} has shape {shape}, the config's network {tuple(expected[key].shape)}")
    network.load_state_dict(state)
    return network.eval()


def save_mask(network: MaskUNet, folder: str | Path) -> Path:
    """``folder/config.json`` + ``folder/model.safetensors``: the mask alone, loadable without Lightning."""
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / MASK_CONFIG).write_text(json.dumps(network.config(), indent=1) + "\n")
    save_file({k: v.detach().cpu().contiguous() for k, v in network.state_dict().items()}, str(folder / MASK_WEIGHTS))
    return folder


def load_mask_network(source: str | Path, option: str = "mask") -> MaskUNet:
    """A mask network from a ``mirage_mask/`` folder (safetensors + config) or a mask checkpoint
    (``.ckpt`` written by ``fit`` of a mask config, opened with ``weights_only``); a file that is
    neither is a ``ValueError`` naming ``option`` and the path. A folder's config is read within the
    config budget and its safetensors header checked against the file before either is used."""
    from mirage_gsd.io import check_safetensors_file, read_checkpoint, read_json

    path = Path(source)
    if path.is_dir():
        if not (path / MASK_CONFIG).is_file() or not (path / MASK_WEIGHTS).is_file():
            raise ValueError(f"{option}: {path}: not a mirage mask folder (needs {MASK_CONFIG} and {MASK_WEIGHTS})")
        from safetensors.torch import load_file

        config_file = path / MASK_CONFIG
        try:
            config = read_json(config_file)
        except ValueError as err:
            raise ValueError(f"{option}: {err}") from None
        network = mask_from_config(config, f"{option}: {config_file}")
        try:
            check_safetensors_file(path / MASK_WEIGHTS)
        except ValueError as err:
            raise ValueError(f"{option}: {err}") from None
        try:
            weights = load_file(str(path / MASK_WEIGHTS))
        except Exception as err:  # noqa: BLE001 - safetensors raises its own error types for a bad header
            raise ValueError(f"{option}: {path / MASK_WEIGHTS}: not a safetensors file ({err})") from None
        return _load_weights(network, weights, f"{option}: {path / MASK_WEIGHTS}")
    checkpoint = read_checkpoint(path, option=option)
    record = checkpoint.get("mirage_mask")
    if not isinstance(record, dict):
        raise ValueError(f"{option}: {path} is not a mirage mask checkpoint (no 'mirage_mask' record; "
                         "a GSD checkpoint goes to --ckpt_path)")
    fit = checkpoint.get(MASK_FIT_RECORD)
    if isinstance(fit, dict) and fit.get("fast_dev_run") is True:
        raise ValueError(f"{option}: {path} is a fast_dev_run try-out ({fit.get('steps')} step(s)): it checks the "
                         "set-up and has learned nothing; fit the mask without --trainer.fast_dev_run")
    network = mask_from_config(record, f"{option}: {path}")
    tensors = checkpoint.get("state_dict")
    if not isinstance(tensors, dict):
        raise ValueError(f"{option}: {path}: no state_dict of tensors")
    prefix = "network."
    state = {k[len(prefix):]: v for k, v in tensors.items() if isinstance(k, str) and k.startswith(prefix)}
    return _load_weights(network, state, f"{option}: {path}")


__all__ = ["GRID_DILATIONS", "GRID_SHARES", "GRID_SIGMAS", "GRID_THRESHOLDS", "GateSettings", "MaskUNet",
           "check_mask_activations", "check_mask_config", "complete_gate_buffer", "gate_grid", "load_mask_network", "mask_from_config",
           "save_mask"]
