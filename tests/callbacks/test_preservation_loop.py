"""Preservation benchmarks in the Lightning test loop: one ``test`` reports 3D-Mirage and preservation."""

import json
import shutil

import cv2
import numpy as np
import pytest
import torch
from lightning.pytorch import Trainer

from mirage_gsd.benchmark.preservation import DA2K, IllusionDisparity, build_benchmark
from mirage_gsd.callbacks.preservation import PreservationCallback
from mirage_gsd.callbacks.second_order_plot import SecondOrderPlot
from mirage_gsd.gsd.data.datamodule import MirageDataModule
from mirage_gsd.gsd.lora import LoRASettings, is_lora_parameter
from mirage_gsd.gsd.module import GSDModule
from mirage_gsd.scenes.instances import make_instances, write_manifest

from _paths import FIXTURE_ROOT

FIXTURE = FIXTURE_ROOT


def _image(path, height, width, seed):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.random.default_rng(seed).integers(0, 255, (height, width, 3), dtype=np.uint8))


def _da2k(root):
    _image(root / "images" / "a.png", 28, 42, 0)
    _image(root / "images" / "b.png", 42, 28, 1)
    annotations = {
        "images/a.png": [{"point1": [20, 5], "point2": [3, 30], "closer_point": "point1"},
                         {"point1": [1, 1], "point2": [27, 41], "closer_point": "point2"}],
        "images/b.png": [{"point1": [40, 10], "point2": [2, 20], "closer_point": "point1"}],
    }
    (root / "annotations.json").write_text(json.dumps(annotations))
    return root


def _illusion(root):
    for index in range(2):
        _image(root / "images" / f"s{index}.png", 28, 42, 10 + index)
        (root / "disparity").mkdir(parents=True, exist_ok=True)
        np.save(root / "disparity" / f"s{index}.npy", np.tile(np.linspace(5, 40, 42, dtype=np.float32), (28, 1)))
        mask = np.zeros((28, 42), np.uint8)
        mask[8:20, 10:30] = 255
        (root / "masks").mkdir(exist_ok=True)
        cv2.imwrite(str(root / "masks" / f"s{index}.png"), mask)
    return root


def test_one_test_run_reports_mirage_and_preservation(tmp_path, capsys):
    images = tmp_path / "images"
    shutil.copytree(FIXTURE / "images", images)
    manifest = tmp_path / "instances.jsonl"
    write_manifest(make_instances(images, val_share=0.2, manifest_dir=tmp_path), manifest)
    da2k_root, illusion_root = _da2k(tmp_path / "DA-2K"), _illusion(tmp_path / "3dvi")
    (da2k_root / "images" / "c.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")  # one bad file costs its item only
    annotations = json.loads((da2k_root / "annotations.json").read_text())
    annotations["images/c.png"] = [{"point1": [4, 5], "point2": [1, 2], "closer_point": "point1"}]
    (da2k_root / "annotations.json").write_text(json.dumps(annotations))
    callback = PreservationCallback([
        {"name": "da2k", "root": str(da2k_root)},
        {"name": "illusion_disparity", "root": str(illusion_root), "label": "3dvi", "limit": 1},
    ])

    torch.manual_seed(0)
    module = GSDModule(backbone="dpt_dinov2", lora=LoRASettings(r=2, alpha=4), results_dir=str(tmp_path / "results"))
    with torch.no_grad():
        for name, parameter in module.named_parameters():
            if is_lora_parameter(name) and "lora_B" in name:
                parameter.normal_(0.0, 0.5)  # LoRA B starts at zero: make the student differ from the teacher
    data = MirageDataModule(manifest=str(manifest), full_size=(42, 56), crop_size=(42, 56), batch_size=4)
    trainer = Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
                      enable_model_summary=False, callbacks=[callback, SecondOrderPlot()])
    trainer.test(module, datamodule=data)

    table = json.loads((tmp_path / "results" / "mirage_test.json").read_text())
    assert table["student"]["n"] == 4
    assert np.isfinite(table["student"]["dcs"])
    assert (tmp_path / "results" / "mirage_test_second_order.png").stat().st_size > 10_000
    preservation = table["preservation"]
    assert set(preservation) == {"da2k", "3dvi"}
    assert preservation["da2k"]["n"] == 2
    assert preservation["3dvi"]["n"] == 1
    assert preservation["da2k"]["skipped"] == 1
    assert preservation["3dvi"]["skipped"] == 0

    # the same numbers straight from each benchmark's own evaluate()
    module.eval()
    da2k, illusion = DA2K(da2k_root), IllusionDisparity(illusion_root)
    for who, net in (("teacher", module.teacher), ("student", module.student)):
        assert preservation["da2k"][who]["accuracy"] == pytest.approx(da2k.evaluate(net)["accuracy"])
        direct = illusion.evaluate(net, limit=1)
        for key, value in direct.items():
            assert preservation["3dvi"][who][key] == pytest.approx(value, rel=1e-5, abs=1e-7), (who, key)
    teacher_epe, student_epe = preservation["3dvi"]["teacher"]["epe"], preservation["3dvi"]["student"]["epe"]
    assert teacher_epe != pytest.approx(student_epe)
    assert preservation["3dvi"]["delta_pct"]["epe"] == pytest.approx(100 * (student_epe - teacher_epe) / abs(teacher_epe))
    assert callback.results == preservation

    said = capsys.readouterr()
    assert "Preservation" in said.out
    assert "3dvi" in said.out
    assert "3D-Mirage test" in said.out
    assert "da2k (2, 1 unreadable)" in said.out
    # named once by the test loop, then once by each evaluate() above (teacher, student)
    assert len([line for line in said.err.splitlines() if "skipped" in line and "c.png" in line]) == 3


def test_build_benchmark_specs(tmp_path):
    bench = build_benchmark({"name": "da2k", "root": str(_da2k(tmp_path / "d")), "label": "x", "limit": 3})
    assert isinstance(bench, DA2K)
    assert len(bench) == 2
    with pytest.raises(ValueError, match="unknown preservation benchmark 'nyu'.*da2k"):
        build_benchmark({"name": "nyu", "root": "x"})
    with pytest.raises(ValueError, match="needs 'root'"):
        build_benchmark({"name": "kitti"})
    with pytest.raises(ValueError, match="does not take"):
        build_benchmark({"name": "da2k", "root": str(tmp_path / "d"), "depth_scale": 2})
    with pytest.raises(ValueError, match="labels must differ"):
        PreservationCallback([{"name": "da2k", "root": str(tmp_path / "d")}] * 2)

