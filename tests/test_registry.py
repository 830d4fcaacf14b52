"""The registry finds third-party backbones through entry points alone, and warns on duplicates."""

from __future__ import annotations

import importlib
import sys
import textwrap
import warnings
from pathlib import Path

import pytest

from backbones.dpt_dinov2 import DPTDinoV2
from mirage_gsd import registry
from mirage_gsd.registry import (
    ENTRY_POINT_GROUP,
    create_backbone,
    get_backbone_class,
    list_backbones,
    register_backbone,
)

from _backbone_contract import CONTRACT_CHECKS

PLUGIN_PACKAGE = "thirdparty_depth"

PLUGIN_SOURCE = textwrap.dedent(
    '''
    """A depth backbone shipped by someone else: a 4-layer conv net."""
    from torch import nn

    from backbones.base import DepthBackbone


    class TinyConvNet(nn.Module):
        def __init__(self, width):
            super().__init__()
            self.encoder = nn.Sequential(
                nn.Conv2d(3, width, 3, padding=1), nn.GELU(), nn.Conv2d(width, width, 3, padding=1), nn.GELU()
            )
            self.decoder = nn.Sequential(nn.Conv2d(width, width, 3, padding=1), nn.GELU(), nn.Conv2d(width, 1, 1))

        def forward(self, images):
            return nn.functional.softplus(self.decoder(self.encoder(images)))


    class TinyConvDepth(DepthBackbone):
        output = "depth"
        lora_targets = ["encoder.0", "encoder.2"]

        def __init__(self, width: int = 8):
            super().__init__()
            self.model = TinyConvNet(width)

        def forward(self, images):
            self.check_images(images)
            return self.model(images)

        def encoder_parameters(self):
            return self.model.encoder.parameters()

        def decoder_parameters(self):
            return self.model.decoder.parameters()
    '''
)


def install_plugin(root: Path, entry_points: dict[str, str]) -> None:
    """Write the plugin package and a dist-info declaring ``entry_points`` under ``root``."""
    package = root / PLUGIN_PACKAGE
    package.mkdir()
    (package / "__init__.py").write_text(PLUGIN_SOURCE)
    dist_info = root / f"{PLUGIN_PACKAGE}-0.1.dist-info"
    dist_info.mkdir()
    (dist_info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {PLUGIN_PACKAGE}\nVersion: 0.1\n")
    lines = "".join(f"{name} = {target}\n" for name, target in entry_points.items())
    (dist_info / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\n{lines}")
    importlib.invalidate_caches()


@pytest.fixture
def fresh_registry(monkeypatch):
    """An empty registry that rescans entry points; the real one comes back after the test."""
    monkeypatch.setattr(registry, "_REGISTRY", {})
    monkeypatch.setattr(registry, "_ENTRY_POINTS_SCANNED", False)
    yield
    sys.modules.pop(PLUGIN_PACKAGE, None)


def test_third_party_plugin_is_found_through_its_entry_point(tmp_path, monkeypatch, fresh_registry):
    install_plugin(tmp_path, {"thirdparty_tiny": f"{PLUGIN_PACKAGE}:TinyConvDepth"})
    assert "thirdparty_tiny" not in list_backbones()  # scanned before the path is visible
    monkeypatch.setattr(registry, "_ENTRY_POINTS_SCANNED", False)
    monkeypatch.syspath_prepend(str(tmp_path))

    assert {"thirdparty_tiny", "dpt_dinov2"} <= set(list_backbones())
    backbone = create_backbone("thirdparty_tiny", width=6)
    assert type(backbone).__module__ == PLUGIN_PACKAGE
    assert backbone.model.encoder[0].out_channels == 6


@pytest.mark.parametrize("check", CONTRACT_CHECKS, ids=lambda check: check.__name__)
def test_third_party_plugin_passes_the_contract(check, tmp_path, monkeypatch, fresh_registry):
    install_plugin(tmp_path, {"thirdparty_tiny": f"{PLUGIN_PACKAGE}:TinyConvDepth"})
    monkeypatch.syspath_prepend(str(tmp_path))
    check(lambda: create_backbone("thirdparty_tiny"))


def test_duplicate_entry_point_name_warns_and_keeps_the_first(tmp_path, monkeypatch, fresh_registry):
    install_plugin(tmp_path, {"dpt_dinov2": f"{PLUGIN_PACKAGE}:TinyConvDepth"})
    # after site-packages, so the installed mirage-gsd distribution is scanned first
    monkeypatch.setattr(sys, "path", [*sys.path, str(tmp_path)])
    with pytest.warns(UserWarning, match=r"'dpt_dinov2' from thirdparty_depth:TinyConvDepth ignored"):
        names = list_backbones()
    assert names.count("dpt_dinov2") == 1
    assert get_backbone_class("dpt_dinov2") is DPTDinoV2


def test_register_backbone_decorator_and_duplicates(fresh_registry):
    @register_backbone("runtime_tiny")
    class RuntimeTiny(DPTDinoV2):
        pass

    assert "runtime_tiny" in list_backbones()
    assert isinstance(create_backbone("runtime_tiny"), RuntimeTiny)

    with pytest.warns(UserWarning, match="already registered"):

        @register_backbone("runtime_tiny")
        class Impostor(DPTDinoV2):
            pass

    assert get_backbone_class("runtime_tiny") is RuntimeTiny
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        register_backbone("runtime_tiny")(RuntimeTiny)  # the same class again is not a duplicate


def test_unknown_name_lists_the_registered_ones(fresh_registry):
    with pytest.raises(KeyError, match="dpt_dinov2"):
        create_backbone("no_such_backbone")


# --- what a file may set ---------------------------------------------------------------------------


def test_an_undeclared_plugin_takes_only_plain_bounded_scalars_from_a_file(tmp_path, monkeypatch, fresh_registry):
    from mirage_gsd.registry import FileOptionError, check_file_options

    install_plugin(tmp_path, {"thirdparty_tiny": f"{PLUGIN_PACKAGE}:TinyConvDepth"})
    monkeypatch.syspath_prepend(str(tmp_path))
    assert check_file_options("thirdparty_tiny", {"width": 16}, "models.yaml: args") == {"width": 16}
    for value, shown in ((10**6, "1000000"), ("16", "'16'"), ([16], r"\[16\]"), ({"a": 1}, r"\{'a': 1\}")):
        with pytest.raises(FileOptionError, match=rf"^models.yaml: args.width: expected .* got {shown}$"):
            check_file_options("thirdparty_tiny", {"width": value}, "models.yaml: args")
    with pytest.raises(FileOptionError, match="takes no option 'widht' from a file \\(did you mean 'width'\\?\\)"):
        check_file_options("thirdparty_tiny", {"widht": 16}, "models.yaml: args")


def test_a_config_takes_the_keys_of_its_build(fresh_registry):
    """``config`` of a tiny build may set the declared sizes; over a pretrained model only what does
    not change its shapes; nowhere a loader's argument."""
    from mirage_gsd.registry import FileOptionError, check_file_options

    tiny = {"config": {"backbone_config": {"hidden_size": 48}, "depth_estimation_type": "metric"}}
    assert check_file_options("dpt_dinov2", tiny, "K.ckpt") == tiny
    with pytest.raises(FileOptionError, match=r"K.ckpt.config: refused 'backbone_config': not a key a file may set in a "
                                              r"pretrained model's config; a file may set depth_estimation_type, max_depth"):
        check_file_options("dpt_dinov2", {**tiny, "pretrained": "base"}, "K.ckpt")
    with pytest.raises(FileOptionError, match=r"config.backbone_config: refused 'hidden_sise': .*\(did you mean 'hidden_size'\?\)"):
        check_file_options("dpt_dinov2", {"config": {"backbone_config": {"hidden_sise": 48}}}, "K.ckpt")
    with pytest.raises(FileOptionError, match=r"config.backbone_config.out_indices\[1\]: expected an integer in \[0, 64\]"):
        check_file_options("dpt_dinov2", {"config": {"backbone_config": {"out_indices": [1, 99]}}}, "K.ckpt")
    with pytest.raises(FileOptionError, match=r"K.ckpt.output_size: expected one of 'input', 'native' or a list of 2 to 2"):
        check_file_options("zoedepth", {"output_size": "everything"}, "K.ckpt")
