"""Validation pictures (mirage_gsd/callbacks/val_images.py): fixed instances, every n-th validation, never the
sanity check; PNGs without TensorBoard, image summaries with it; off with --val_images.count=0.
What rank 0 draws under DDP is tested with the other two-rank runs, in ``tests/gsd/test_ddp.py``."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from mirage_gsd.benchmark.score_panels import BACKGROUND, panel_layout, panel_shape, panel_tiles
from mirage_gsd.callbacks.val_images import ValidationImages, distinct_scenes_first

from _paths import run_cli
from _tiny_runs import make_run_folder, manifest_records

SIZE = (42, 56)  # the tiny run's crop and full predictions
# lr 0.05: after two steps the LoRA student visibly differs from its teacher (1e-4 moves it by < 1 colour level)
FAST_LORA = ["--model.optimizer=torch.optim.AdamW", "--model.optimizer.lr=0.05"]


@pytest.fixture(scope="module")
def config(tmp_path_factory) -> Path:
    return make_run_folder(tmp_path_factory.mktemp("val_images"))


def fit(config: Path, root: Path, *args: str) -> Path:
    run_cli(["fit", "--config", str(config), f"--trainer.default_root_dir={root}", "--trainer.limit_train_batches=2",
             *args])
    return root


def val_ids(config: Path) -> list[str]:
    return [record["id"] for record in manifest_records(config) if record["split"] == "val"]


def tiles(panel: np.ndarray) -> np.ndarray:
    return panel_tiles(panel, *SIZE)


def test_a_fit_writes_the_fixed_instances_every_nth_validation(config, tmp_path):
    root = fit(config, tmp_path / "run", "--trainer.max_epochs=3", "--val_images.count=2",
               "--val_images.every_n_validations=2", *FAST_LORA)
    folders = sorted(p.name for p in (root / "val_images").iterdir())
    # validations after steps 2, 4 and 6: the 1st and the 3rd drawn; the sanity check (step 0) never
    assert folders == ["step_000002", "step_000006"]
    first_two = val_ids(config)[:2]
    for folder in folders:
        assert sorted(p.stem for p in (root / "val_images" / folder).glob("*.png")) == sorted(first_two)
    for instance in first_two:
        panel = cv2.imread(str(root / "val_images" / "step_000006" / f"{instance}.png"))
        assert panel is not None
        assert panel.shape == panel_shape(*SIZE)
        drawn = tiles(panel).astype(np.int16)
        (top, left), (below, _) = panel_layout(*SIZE).tiles[0][0], panel_layout(*SIZE).tiles[1][0]
        height = panel_layout(*SIZE).tile[0]
        assert (panel[top + height:below, left:] == BACKGROUND).all()  # the gap between the two rows
        for row in drawn:
            for tile in row:
                assert tile.std() > 1  # a picture, not a flat fill
            # LoRA moved the student: its output and its L differ from the teacher's
            assert np.abs(row[1] - row[2]).mean() > 1
            assert np.abs(row[3] - row[4]).mean() > 1
    earlier = cv2.imread(str(root / "val_images" / "step_000002" / f"{first_two[0]}.png"))
    later = cv2.imread(str(root / "val_images" / "step_000006" / f"{first_two[0]}.png"))
    assert np.array_equal(tiles(earlier)[:, 0], tiles(later)[:, 0])  # the same instance: the same image tiles


def validate(config: Path, root: Path, callback: ValidationImages, logger=False) -> None:
    """One validation of the tiny run's module with ``callback``, in-process (the CLI's flags are the fits' test)."""
    import yaml
    from lightning.pytorch import Trainer

    from mirage_gsd.gsd.data.datamodule import MirageDataModule
    from mirage_gsd.gsd.module import GSDModule

    data = yaml.safe_load(config.read_text())["data"]
    module = GSDModule(backbone="dpt_dinov2", lora={"r": 4, "alpha": 8})
    trainer = Trainer(accelerator="cpu", logger=logger, default_root_dir=root, enable_progress_bar=False,
                      enable_model_summary=False, callbacks=[callback], inference_mode=False)
    trainer.validate(module, datamodule=MirageDataModule(**data), verbose=False)


def test_count_zero_writes_nothing(config, tmp_path):
    root = tmp_path / "off"
    validate(config, root, ValidationImages(count=0))
    assert root.is_dir()  # the validation ran there
    assert not list(root.rglob("val_images"))
    assert not list(root.rglob("*.png"))
    validate(config, tmp_path / "on", ValidationImages(count=1))  # the same run with a count draws
    assert len(list((tmp_path / "on").rglob("*.png"))) == 1


def test_under_bf16_autocast_a_csv_run_writes_pngs_beside_metrics_csv(config, tmp_path):
    root = fit(config, tmp_path / "csv", "--trainer.precision=bf16-mixed", "--trainer.logger=CSVLogger",
               f"--trainer.logger.save_dir={tmp_path / 'csv'}")
    (metrics,) = root.rglob("metrics.csv")
    written = sorted((metrics.parent / "val_images" / "step_000002").glob("*.png"))
    # the default count is 4; the tiny run validates on 3 instances
    assert [p.stem for p in written] == sorted(val_ids(config))
    for path in written:
        panel = cv2.imread(str(path))
        assert panel.shape == panel_shape(*SIZE)
        assert all(tile.std() > 1 for tile in tiles(panel).reshape(-1, *SIZE, 3))


def test_a_folder_that_refuses_the_pictures_is_a_warning_not_a_failed_run(config, tmp_path):
    root = tmp_path / "refused"
    root.mkdir()
    (root / "val_images").write_text("a file where the folder would go")
    with pytest.warns(UserWarning, match="val_images: pictures not written"):
        validate(config, root, ValidationImages(count=2))  # returns: the validation goes on
    assert (root / "val_images").read_text() == "a file where the folder would go"


class _Board:
    """What the callback asks of a TensorBoard writer: ``add_image`` calls, recorded."""

    def __init__(self):
        self.images = []

    def add_image(self, tag, image, global_step=None, dataformats="CHW"):
        self.images.append((tag, np.asarray(image), global_step, dataformats))


def test_the_tensorboard_branch_sends_each_panel_to_the_board(config, tmp_path, monkeypatch):
    """The TensorBoard path without tensorboard installed: a logger the callback takes for a
    TensorBoardLogger gets one image per fixed instance, tagged, at the global step, and no PNG."""
    from lightning.pytorch.loggers import Logger

    from mirage_gsd.callbacks import val_images

    class BoardLogger(Logger):
        board = _Board()
        name, version = "board", 0

        @property
        def experiment(self):
            return self.board

        def log_metrics(self, metrics, step=None):
            pass

        def log_hyperparams(self, params, *args, **kwargs):
            pass

    monkeypatch.setattr(val_images, "TensorBoardLogger", BoardLogger)
    validate(config, tmp_path, ValidationImages(count=2), logger=BoardLogger())
    tags = [tag for tag, *_ in BoardLogger.board.images]
    assert sorted(tags) == sorted(f"val_images/{i}" for i in val_ids(config)[:2])
    for _, image, step, layout in BoardLogger.board.images:
        assert step == 0
        assert layout == "HWC"
        assert image.shape == panel_shape(*SIZE)
        assert image.std() > 1
    assert not list(tmp_path.rglob("*.png"))


def test_a_tensorboard_run_logs_image_summaries(config, tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    root = fit(config, tmp_path / "tb", "--trainer.logger=TensorBoardLogger", f"--trainer.logger.save_dir={tmp_path / 'tb'}",
               "--val_images.count=2")
    (events,) = {p.parent for p in root.rglob("events.out.tfevents.*")}
    board = EventAccumulator(str(events), size_guidance={"images": 0})
    board.Reload()
    tags = board.Tags()["images"]
    assert sorted(tags) == sorted(f"val_images/{i}" for i in val_ids(config)[:2])
    for tag in tags:
        (image,) = board.Images(tag)
        assert image.step == 2
        assert (image.height, image.width) == panel_shape(*SIZE)[:2]
        decoded = cv2.imdecode(np.frombuffer(image.encoded_image_string, np.uint8), cv2.IMREAD_COLOR)
        assert decoded.shape == panel_shape(*SIZE)
        assert decoded.std() > 1
    assert not list(root.rglob("*.png"))  # TensorBoard has them: no PNG files as well


def test_bad_options_are_refused():
    with pytest.raises(ValueError, match="count"):
        ValidationImages(count=-1)
    with pytest.raises(ValueError, match="every_n_validations"):
        ValidationImages(every_n_validations=0)


def test_the_pictures_show_distinct_scenes_before_a_second_crop_of_one():
    records = [{"id": f"{scene}_c{crop}", "scene": scene} for scene in ("0001", "0004", "0009") for crop in range(4)]
    assert distinct_scenes_first(records, 4) == ["0001_c0", "0004_c0", "0009_c0", "0001_c1"]
    assert distinct_scenes_first(records[:4], 2) == ["0001_c0", "0001_c1"]  # one scene: its crops in order
    from types import SimpleNamespace

    loader = SimpleNamespace(dataset=SimpleNamespace(records=records))
    chosen = ValidationImages(count=3)._chosen_ids(SimpleNamespace(val_dataloaders=loader))
    assert chosen == ["0001_c0", "0004_c0", "0009_c0"]
