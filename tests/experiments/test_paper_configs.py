"""The paper's configs: the Table 1 probe list (configs/probe_paper.yaml), the ZoeDepth and Marigold
transfer recipes (configs/zoedepth_gsd.yaml, configs/marigold_gsd.yaml) with their LoRA sizes on
the real architectures, and the probe's paper_dcs / paper_ccs columns. Nothing here downloads:
hub ids are only checked for form, and any socket connection fails the test."""

from __future__ import annotations

import contextlib
import copy
import csv
import inspect
import io
import json
import shutil
import socket
from pathlib import Path

import pytest
import torch
import yaml
from torch import nn

from mirage_gsd import registry
from mirage_gsd.benchmark import probe
from mirage_gsd.cli import main
from mirage_gsd.gsd.lora import LoRASettings, apply_lora, count_trainable, is_lora_parameter

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
PROBE_PAPER = CONFIGS / "probe_paper.yaml"
TRANSFER_CONFIGS = {"zoedepth": CONFIGS / "zoedepth_gsd.yaml", "unet_diffusion": CONFIGS / "marigold_gsd.yaml"}
PAPER_RECIPE = CONFIGS / "dav2_large_gsd.yaml"


def _refuse_network(patch: pytest.MonkeyPatch) -> None:
    def refuse(*args, **kwargs):
        raise AssertionError(f"network access attempted: {args[1:] or kwargs}")

    patch.setattr(socket.socket, "connect", refuse)
    patch.setattr(socket, "create_connection", refuse)
    patch.setattr(registry, "resolve_pretrained", refuse)


@pytest.fixture
def no_network(monkeypatch):
    """Any socket connection or base-model resolution fails the test."""
    _refuse_network(monkeypatch)


# --- configs/probe_paper.yaml ----------------------------------------------------------------


def _raw_entries() -> list[dict]:
    return yaml.safe_load(PROBE_PAPER.read_text())


def _copy_probe_paper(root: Path) -> Path:
    """probe_paper.yaml at ``root/configs/`` so its relative ``../predictions/...`` land under ``root``."""
    (root / "configs").mkdir(parents=True)
    return Path(shutil.copy(PROBE_PAPER, root / "configs" / PROBE_PAPER.name))


def test_probe_paper_reads_on_a_fresh_machine_and_quotes_table_1(tmp_path, no_network):
    from mirage_gsd.console import SCALE
    from mirage_gsd.paper import paper_row

    models = _copy_probe_paper(tmp_path)
    # no predictions folder yet: the list still reads (probe lists those rows as not run)
    entries = probe.read_models(models)
    assert [e.name for e in entries] == [entry["name"] for entry in _raw_entries()]
    predictions = {e.name: e for e in entries if e.kind == "predictions"}
    assert set(predictions) == {"depth-pro", "midas-dpt", "depthfm"}
    assert all(not e.path.exists() and "save" in e.how_to_make for e in predictions.values())
    hub_ids = {e.args["pretrained"] for e in entries if e.kind == "plugin"}
    metric = {f"depth-anything/Depth-Anything-V2-Metric-{where}-{size}-hf"
              for where in ("Indoor", "Outdoor") for size in ("Small", "Base", "Large")}
    assert hub_ids == {
        "LiheYoung/depth-anything-small-hf", "LiheYoung/depth-anything-base-hf", "LiheYoung/depth-anything-large-hf",
        "depth-anything/Depth-Anything-V2-Small-hf", "depth-anything/Depth-Anything-V2-Base-hf",
        "depth-anything/Depth-Anything-V2-Large-hf", *metric, "Intel/zoedepth-nyu-kitti",
        "prs-eth/marigold-depth-lcm-v1-0",
    }
    assert all(registry.looks_like_hub_id(hub_id) for hub_id in hub_ids)
    # every entry names its paper row and quotes that row's DCS and CCS (x1e-4), as the shipped data has them
    table1 = [line.split(",")[0] for line in (probe_paper_data() / "table1.csv").read_text().splitlines()[2:]]
    rows = {entry["name"]: entry["paper_row"] for entry in _raw_entries()}
    assert set(rows) == {e.name for e in entries}
    for entry in _raw_entries():
        row = paper_row(entry["paper_row"], "test")
        assert entry["paper_dcs"] == pytest.approx(row["dcs"], rel=1e-3), entry["name"]
        assert entry["paper_ccs"] == pytest.approx(row["ccs"] * SCALE, rel=1e-3), entry["name"]
    # Table 1 rows without an entry: the GSD student (it needs a trained checkpoint) and Marigold's own setting
    assert set(table1) - set(rows.values()) == {"GSD (DAv2-L student)", "Marigold"}
    # the one-step LCM adapter reproduces the transfer table's teacher, not Table 1's Marigold setting
    assert rows["marigold-lcm"] == "marigold_lcm_teacher"
    assert "Marigold" not in rows.values()


def probe_paper_data() -> Path:
    from mirage_gsd.paper import PAPER_DIR

    return PAPER_DIR


def test_probe_paper_plugins_are_registered_and_take_their_args():
    names = registry.list_backbones()
    plugins = [entry for entry in _raw_entries() if entry["kind"] == "plugin"]
    assert {entry["backbone"] for entry in plugins} == {"dpt_dinov2", "zoedepth", "unet_diffusion"}
    for entry in plugins:
        assert entry["backbone"] in names, entry["name"]
        signature = inspect.signature(registry.get_backbone_class(entry["backbone"]).__init__)
        accepted = set(signature.parameters) - {"self"}
        assert set(entry["args"]) <= accepted, f"{entry['name']}: {set(entry['args']) - accepted} not accepted"
        signature.bind(None, **entry["args"])  # binds as keyword arguments, nothing built


# --- configs/zoedepth_gsd.yaml, configs/marigold_gsd.yaml ---------------------------------------


def _print_config(path: Path) -> dict:
    """``python -m mirage_gsd fit --config PATH --print_config``, in-process; the printed config."""
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed), pytest.raises(SystemExit) as exit_:
        main(["fit", "--config", str(path), "--print_config"])
    assert exit_.value.code in (0, None)
    return yaml.safe_load(printed.getvalue())


@pytest.fixture(scope="module")
def printed() -> dict[Path, dict]:
    """``_print_config`` of each recipe, printed once for the tests below and offline as they are
    (the printing is LightningCLI's whole parse: a second or more each); tests get copies to edit."""
    with pytest.MonkeyPatch.context() as patch:
        _refuse_network(patch)
        return {path: _print_config(path) for path in (PAPER_RECIPE, *TRANSFER_CONFIGS.values())}


@pytest.mark.parametrize("backbone", sorted(TRANSFER_CONFIGS))
def test_transfer_config_resolves_offline_and_keeps_the_paper_recipe(printed, backbone, no_network):
    from mirage_gsd.gsd.checkpoint_format import check_backbone_args

    config = copy.deepcopy(printed[TRANSFER_CONFIGS[backbone]])
    assert config["model"]["class_path"] == "mirage_gsd.gsd.module.GSDModule"  # a config without class_path is GSD
    model = config["model"]["init_args"]
    assert model["backbone"] == backbone
    assert model["finetune"] == "lora"
    assert registry.looks_like_hub_id(model["backbone_args"]["pretrained"])
    check_backbone_args(backbone, model["backbone_args"])  # fit's own check of the adapter's options
    lora = model["lora"]
    assert (lora["r"], lora["alpha"], lora["dropout"], lora["bias"]) == (16, 32, 0.05, "none")
    assert lora["target_modules"] is None
    assert not lora["include_attention"]
    # everything but the backbone, its loss space, the paper rows it compares with and the run folder is the DAv2-L recipe
    recipe = copy.deepcopy(printed[PAPER_RECIPE])
    for section in (config, recipe):
        section["trainer"].pop("default_root_dir")
        for key in ("backbone", "backbone_args", "loss_space", "paper_rows"):
            section["model"]["init_args"].pop(key)
    assert config == recipe


def test_each_recipe_names_the_paper_rows_it_reproduces(printed, no_network):
    from mirage_gsd.paper import paper_row

    rows = {name: printed[path]["model"]["init_args"]["paper_rows"]
            for name, path in {"dpt_dinov2": PAPER_RECIPE, **TRANSFER_CONFIGS}.items()}
    assert rows == {"dpt_dinov2": {"teacher": "dav2l_teacher", "student": "dav2l_gsd"},
                    "zoedepth": {"teacher": "zoedepth_teacher", "student": "zoedepth_gsd"},
                    # the one-step LCM teacher of the transfer table (2009), not Table 1's Marigold setting (1427)
                    "unet_diffusion": {"teacher": "marigold_lcm_teacher", "student": "marigold_gsd"}}
    assert paper_row("marigold_lcm_teacher", "test")["dcs"] == 2009
    assert paper_row("Marigold", "test")["dcs"] == 1427
    assert paper_row("dav2l_gsd", "test")["bg_r2"] == pytest.approx(0.9395)


ZOEDEPTH_NYU_KITTI = {
    # Intel/zoedepth-nyu-kitti: BEiT-L/16 at 384 (MiDaS v3.1's encoder), DPT neck, NYU + KITTI bins heads
    "backbone_config": {
        "model_type": "beit", "image_size": 384, "patch_size": 16, "num_hidden_layers": 24, "hidden_size": 1024,
        "intermediate_size": 4096, "num_attention_heads": 16, "use_relative_position_bias": True,
        "reshape_hidden_states": False, "out_features": ["stage6", "stage12", "stage18", "stage24"],
    },
    "neck_hidden_sizes": [256, 512, 1024, 1024], "fusion_hidden_size": 256, "bottleneck_features": 256,
    "num_relative_features": 32, "bin_embedding_dim": 128, "num_attractors": [16, 8, 4, 1],
    "bin_configurations": [{"name": "nyu", "n_bins": 64, "min_depth": 0.001, "max_depth": 10.0},
                           {"name": "kitti", "n_bins": 64, "min_depth": 0.001, "max_depth": 80.0}],
    "num_patch_transformer_layers": 4, "patch_transformer_hidden_size": 128,
    "patch_transformer_intermediate_size": 1024, "patch_transformer_num_attention_heads": 4,
}

SD2_UNET = {
    # Marigold's U-Net: Stable Diffusion 2's (865.9M), the image and depth latents stacked on input
    "sample_size": 96, "in_channels": 8, "out_channels": 4,
    "down_block_types": ["CrossAttnDownBlock2D"] * 3 + ["DownBlock2D"],
    "up_block_types": ["UpBlock2D"] + ["CrossAttnUpBlock2D"] * 3,
    "block_out_channels": [320, 640, 1280, 1280], "layers_per_block": 2, "cross_attention_dim": 1024,
    "attention_head_dim": [5, 10, 20, 20], "use_linear_projection": True, "norm_num_groups": 32,
}


def _config_lora(path: Path) -> LoRASettings:
    return LoRASettings(**yaml.safe_load(path.read_text())["model"]["lora"])


def _linear(rank: int, fan_in: int, fan_out: int) -> int:
    return rank * (fan_in + fan_out)  # A: r x in, B: out x r


def _conv(rank: int, fan_in: int, fan_out: int, kernel: int) -> int:
    return rank * (fan_in * kernel * kernel + fan_out)  # A: a conv in -> r with the kernel, B: 1x1 r -> out


def beit_lora_count(rank: int, hidden: int, layers: int, intermediate: int, patch: int) -> int:
    """Patch embedding + per layer the attention output (hidden -> hidden) and the MLP (hidden ->
    intermediate -> hidden)."""
    per_layer = _linear(rank, hidden, hidden) + _linear(rank, hidden, intermediate) + _linear(rank, intermediate, hidden)
    return _conv(rank, 3, hidden, patch) + layers * per_layer


def sd2_unet_lora_count(rank: int, in_channels: int = 8, include_time_embedding: bool = False) -> int:
    """Every Linear and Conv2d of Stable Diffusion 2's U-Net, walked block by block from its shapes."""
    widths, cross, time_width = (320, 640, 1280, 1280), 1024, 4 * 320

    def resnet(fan_in: int, width: int) -> int:
        count = _conv(rank, fan_in, width, 3) + _conv(rank, width, width, 3)
        count += _conv(rank, fan_in, width, 1) if fan_in != width else 0  # the 1x1 shortcut
        return count + (_linear(rank, time_width, width) if include_time_embedding else 0)  # time_emb_proj

    def transformer(width: int) -> int:
        projections = 2 * _linear(rank, width, width)  # proj_in, proj_out (linear projection)
        self_attention = 4 * _linear(rank, width, width)  # q, k, v, out
        cross_attention = 2 * _linear(rank, width, width) + 2 * _linear(rank, cross, width)  # q, out; k, v
        feed_forward = _linear(rank, width, 2 * 4 * width) + _linear(rank, 4 * width, width)  # GEGLU, out
        return projections + self_attention + cross_attention + feed_forward

    count = _conv(rank, in_channels, widths[0], 3) + _conv(rank, widths[0], 4, 3)  # conv_in, conv_out
    if include_time_embedding:
        count += _linear(rank, widths[0], time_width) + _linear(rank, time_width, time_width)
    skips, channels = [widths[0]], widths[0]
    for index, width in enumerate(widths):  # down: 2 resnets (+ attention in the first three), downsample
        for _ in range(2):
            count += resnet(channels, width) + (transformer(width) if index < 3 else 0)
            channels = width
            skips.append(width)
        if index < 3:
            count += _conv(rank, width, width, 3)
            skips.append(width)
    count += 2 * resnet(widths[-1], widths[-1]) + transformer(widths[-1])  # mid block
    for index, width in enumerate(reversed(widths)):  # up: 3 resnets on concatenated skips, upsample
        for _ in range(3):
            count += resnet(channels + skips.pop(), width) + (transformer(width) if index > 0 else 0)
            channels = width
        if index < 3:
            count += _conv(rank, width, width, 3)
    assert not skips
    return count


def lora_count(model: nn.Module) -> int:
    return sum(p.numel() for name, p in model.named_parameters() if is_lora_parameter(name))


@pytest.mark.slow
def test_zoedepth_recipe_lora_count_on_the_real_architecture():
    from backbones.zoedepth import ZoeDepth

    settings = _config_lora(TRANSFER_CONFIGS["zoedepth"])
    with torch.device("meta"):  # the real shapes, no memory: weights are never read
        backbone = ZoeDepth(config=ZOEDEPTH_NYU_KITTI)
        base = sum(p.numel() for p in backbone.model.parameters())
        apply_lora(backbone, settings)
    trainable, _ = count_trainable(backbone)
    expected = beit_lora_count(16, hidden=1024, layers=24, intermediate=4096, patch=16)
    assert trainable == lora_count(backbone) == expected == 4_747_264  # the figure in zoedepth_gsd.yaml
    assert base == 345_073_307  # ZoeDepth's paper: 345M for the BEiT-L-384 models
    adapted = {name.split(".lora_")[0] for name, _ in backbone.model.named_parameters() if is_lora_parameter(name)}
    assert len(adapted) == 1 + 24 * 3
    assert all(name.startswith("backbone.") for name in adapted)


@pytest.mark.slow
def test_marigold_recipe_lora_count_is_the_papers_16_2m():
    from diffusers import UNet2DConditionModel

    from backbones.unet_diffusion import UNetDiffusion

    settings = _config_lora(TRANSFER_CONFIGS["unet_diffusion"])

    def adapter_with_marigold_unet() -> UNetDiffusion:
        # the adapter's VAE and scheduler cannot be built on the meta device; its U-Net (what LoRA
        # targets and counts) can: put Marigold's there, at its real shapes and without memory
        adapter = UNetDiffusion()
        with torch.device("meta"):
            adapter.model = UNet2DConditionModel(**SD2_UNET)
        return adapter

    recipe = apply_lora(adapter_with_marigold_unet(), settings)
    base = sum(p.numel() for name, p in recipe.model.named_parameters() if not is_lora_parameter(name))
    assert base == 865_922_244  # SD2's 865,910,724 + 4 more input channels of conv_in (4 x 320 x 9)
    measured = lora_count(recipe.model)
    assert measured == sd2_unet_lora_count(16) == 16_223_424  # the figure in marigold_gsd.yaml
    assert round(measured / 1e6, 1) == 16.2
    assert round(100 * measured / base, 2) == 1.87

    # literally every Linear and Conv2d, timestep embedding included, is not the paper's count
    everything = adapter_with_marigold_unet()
    names = [name for name, module in everything.model.named_modules() if isinstance(module, (nn.Linear, nn.Conv2d))]
    apply_lora(everything, LoRASettings(r=settings.r, alpha=settings.alpha, target_modules=names))
    literal = lora_count(everything.model)
    assert literal == sd2_unet_lora_count(16, include_time_embedding=True) == 17_063_104
    assert round(literal / 1e6, 1) == 17.1


# --- paper_dcs / paper_ccs in the probe -----------------------------------------------------------


def test_probe_tables_show_paper_numbers_and_the_ratio(mirage_small, capsys):
    from rich.console import Console

    expected = json.loads((mirage_small / "expected.json").read_text())
    models = mirage_small / "models.yaml"
    paper_dcs, paper_ccs = 2 * expected["dcs"], 4 * expected["ccs"] * 1e4  # CCS as the paper prints it, x1e-4
    models.write_text(yaml.safe_dump([
        {"name": "fixture", "kind": "predictions", "path": "predictions", "paper_dcs": paper_dcs, "paper_ccs": paper_ccs},
        {"name": "no_paper", "kind": "predictions", "path": "predictions"},
    ]))
    out = mirage_small / "out"
    with pytest.raises(SystemExit) as exit_:
        main(["probe", "--manifest", str(mirage_small / "instances.jsonl"), "--models", str(models),
              "--out", str(out), "--panels", "0"])
    assert exit_.value.code == 0

    lines = [line for line in (out / "table.md").read_text().splitlines() if line.startswith("| ")]
    header = [cell.strip() for cell in lines[0].strip("|").split("|")]
    rows = {line.split(" | ")[0].lstrip("| "): [cell.strip() for cell in line.strip("|").split("|")] for line in lines[1:]}
    for column, fixture, no_paper in (("paper DCS", f"{paper_dcs:.2f}", "-"), ("DCS / paper", "0.50", "-"),
                                      ("paper CCS x1e-4", f"{paper_ccs:.2f}", "-"), ("CCS / paper", "0.25", "-")):
        assert rows["fixture"][header.index(column)] == fixture, column
        assert rows["no_paper"][header.index(column)] == no_paper, column

    with open(out / "table.csv", newline="") as handle:
        table = {row["model"]: row for row in csv.DictReader(handle)}
    assert float(table["fixture"]["paper_dcs"]) == pytest.approx(paper_dcs)
    assert float(table["fixture"]["paper_ccs"]) == pytest.approx(4 * expected["ccs"])  # raw, like the ccs column
    assert float(table["fixture"]["dcs_over_paper"]) == pytest.approx(0.5, rel=1e-4)
    assert float(table["fixture"]["ccs_over_paper"]) == pytest.approx(0.25, rel=1e-4)
    assert table["no_paper"]["paper_dcs"] == table["no_paper"]["dcs_over_paper"] == ""

    scores = json.loads((out / "scores.json").read_text())
    fixture = scores["models"][0]
    assert fixture["paper_ratio"]["dcs"] == pytest.approx(fixture["scores"]["dcs"] / paper_dcs)
    assert fixture["spec"] == {"name": "fixture", "kind": "predictions", "path": str(mirage_small / "predictions")}
    assert scores["models"][1]["paper"] == scores["models"][1]["paper_ratio"] == {}

    printed = capsys.readouterr().out
    assert "paper" in printed
    assert "0.50" in printed
    assert "0.25" in printed
    scores["models"][1]["name"] = "final_student_of_a_rather_long_run_name"
    screen = Console(width=80, record=True, file=io.StringIO())
    probe.print_probe_table(scores, screen)
    text = screen.export_text().splitlines()
    assert max(len(line) for line in text) <= 80
    assert "…" not in "".join(text)


@pytest.mark.parametrize(("key", "value"), [
    ("paper_dcs", "589"), ("paper_dcs", "many"), ("paper_dcs", True), ("paper_dcs", -1.0),
    ("paper_dcs", float("nan")), ("paper_ccs", [4.5]),
])
def test_a_paper_score_that_is_not_a_number_is_refused_in_one_line(mirage_small, capsys, key, value):
    models = mirage_small / "models.yaml"
    models.write_text(yaml.safe_dump([{"name": "fixture", "kind": "predictions", "path": "predictions", key: value}]))
    with pytest.raises(probe.ProbeError, match=f"entry 0 \\(fixture\\): {key} must be a finite number") as error:
        probe.read_models(models)
    assert str(error.value).startswith(f"{models}: ")
    assert "\n" not in str(error.value)

    with pytest.raises(SystemExit) as exit_:
        main(["probe", "--manifest", str(mirage_small / "instances.jsonl"), "--models", str(models),
              "--out", str(mirage_small / "out")])
    assert exit_.value.code == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1
    assert str(models) in errors[0]
    assert key in errors[0]


def test_the_docs_offline_list_downloads_every_hub_id_the_configs_name():
    def pretrained_values(node):
        if isinstance(node, dict):
            for key, value in node.items():
                if key == "pretrained" and isinstance(value, str):
                    yield value
                yield from pretrained_values(value)
        elif isinstance(node, list):
            for value in node:
                yield from pretrained_values(value)

    named = {value for path in CONFIGS.rglob("*.yaml") for value in pretrained_values(yaml.safe_load(path.read_text()))}
    # local folders (the world teachers under data/ and the shipped asset) are not hub ids
    hub_ids = {v for v in named if registry.looks_like_hub_id(v) and not v.startswith(("data/", "mirage_gsd/"))}
    assert len(hub_ids) == 14
    page = (CONFIGS.parent / "docs" / "paper_path.md").read_text()
    offline = page[page.index("## Offline (an air-gapped GPU machine)"):page.index("## The paper's numbers")]
    listed = set(offline.split("for id in ")[1].split("; do")[0].replace("\\", " ").split())
    assert listed == hub_ids
