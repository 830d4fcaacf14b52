"""Base models resolve before loading: local folders first, the package's assets from anywhere,
a cached hub snapshot offline, and one quick line (no retry loop) for a base that is not there."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from mirage_gsd import registry
from mirage_gsd.registry import (
    PACKAGE_PARENT,
    PRETRAINED_FLAG,
    BaseModelNotFound,
    create_backbone,
    portable_pretrained,
    resolve_pretrained,
)

ASSET_TEACHER = PACKAGE_PARENT / "mirage_gsd" / "assets" / "world_teacher"


def test_a_shipped_asset_is_recorded_relative_and_found_from_any_directory(tmp_path, monkeypatch):
    assert portable_pretrained(str(ASSET_TEACHER)) == "mirage_gsd/assets/world_teacher"
    monkeypatch.chdir(tmp_path)  # no mirage_gsd/ below the working directory
    assert Path(resolve_pretrained("mirage_gsd/assets/world_teacher")) == ASSET_TEACHER


def test_other_names_are_recorded_as_given(tmp_path):
    assert portable_pretrained("data/world_teacher") == "data/world_teacher"
    assert portable_pretrained(str(tmp_path / "teacher")) == str(tmp_path / "teacher")
    assert portable_pretrained("depth-anything/Depth-Anything-V2-Small-hf") == "depth-anything/Depth-Anything-V2-Small-hf"


def test_a_local_folder_wins_over_the_hub(tmp_path, monkeypatch):
    (tmp_path / "org" / "model").mkdir(parents=True)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(registry, "_probe_hub", lambda repo_id: pytest.fail("the hub was asked for a local folder"))
    assert resolve_pretrained("org/model") == str(tmp_path / "org" / "model")
    assert resolve_pretrained("org", search=[tmp_path / "org"]) == str(tmp_path / "org")


@pytest.mark.parametrize("name", ["./weights/teacher", "runs/a/b/teacher", "/nowhere/teacher", "~/no-such-teacher"])
def test_a_missing_path_fails_at_once_without_the_hub(name, monkeypatch):
    monkeypatch.setattr(registry, "_probe_hub", lambda repo_id: pytest.fail("a path is not a hub id"))
    with pytest.raises(BaseModelNotFound) as error:
        resolve_pretrained(name)
    message = str(error.value)
    assert name in message
    assert PRETRAINED_FLAG in message
    assert "\n" not in message


def test_a_missing_hub_id_fails_in_one_quick_line(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty-cache"))
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_CACHE", str(tmp_path / "empty-cache"))
    registry.get_backbone_class("dpt_dinov2")  # importing transformers is not what is timed
    start = time.perf_counter()
    # whether this machine reaches the hub or not: unreachable or "no such repository", never a retry loop
    with pytest.raises(BaseModelNotFound) as error:
        create_backbone("dpt_dinov2", pretrained="mirage-gsd-tests/no-such-model-7f3a")
    assert time.perf_counter() - start < 5.0
    message = str(error.value)
    assert "mirage-gsd-tests/no-such-model-7f3a" in message
    assert PRETRAINED_FLAG in message
    assert "\n" not in message


def test_offline_mode_uses_the_cached_snapshot_and_never_the_network(tmp_path, monkeypatch):
    cache = tmp_path / "hub"
    snapshot = cache / "models--org--tiny-depth" / "snapshots" / "0123456789abcdef"
    create_backbone("dpt_dinov2").save_pretrained(str(snapshot))
    (cache / "models--org--tiny-depth" / "refs").mkdir()
    (cache / "models--org--tiny-depth" / "refs" / "main").write_text("0123456789abcdef")
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_CACHE", str(cache))
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_OFFLINE", True)
    monkeypatch.setattr(registry, "_probe_hub", lambda repo_id: pytest.fail("offline mode asked the hub"))
    monkeypatch.chdir(tmp_path)
    assert Path(resolve_pretrained("org/tiny-depth")) == snapshot
    model = create_backbone("dpt_dinov2", pretrained="org/tiny-depth")
    assert model.input_size == 56  # the snapshot's preprocessor_config.json was read: it loaded from the cache
    with pytest.raises(BaseModelNotFound, match="HF_HUB_OFFLINE"):
        resolve_pretrained("org/not-cached")


def test_a_checkpoint_of_the_shipped_teacher_exports_from_any_directory(tmp_path, monkeypatch):
    from lightning.pytorch import Trainer

    from mirage_gsd.gsd.module import GSDModule
    from mirage_gsd.inference.export import export_checkpoint

    # what the demo passes: the asset's absolute path in this checkout
    module = GSDModule(backbone="dpt_dinov2", backbone_args={"pretrained": str(ASSET_TEACHER), "input_size": 98})
    assert module.hparams["backbone_args"] == {"pretrained": "mirage_gsd/assets/world_teacher", "input_size": 98}
    trainer = Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
                      enable_model_summary=False)
    trainer.strategy.connect(module)
    trainer.save_checkpoint(tmp_path / "teacher_run.ckpt")
    monkeypatch.chdir(tmp_path)  # no checkout here: the package's own folder provides the asset
    record = export_checkpoint("teacher_run.ckpt", "export", probe_size=(42, 56))
    assert record["base_model"] == "mirage_gsd/assets/world_teacher"
    assert record["source_checkpoint"] == "teacher_run.ckpt"
    assert record["reload"]["backbone_args"]["pretrained"] == "export"
