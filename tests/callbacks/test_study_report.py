"""The world study's per-variant callback: the border band of the test loop's own predictions."""

from types import SimpleNamespace

import torch

from mirage_gsd.benchmark.world_truth.study import border_band_rows
from mirage_gsd.callbacks.study_report import StudyReport

H, W = 40, 48


def test_the_report_scores_the_test_loops_own_predictions_as_a_second_pass_would():
    from mirage_gsd.gsd.module import GSDModule

    torch.manual_seed(0)
    module = GSDModule(lora={"r": 2, "alpha": 4}).eval()
    with torch.no_grad():  # a student unlike its teacher, so no row can stand in for another
        for name, parameter in module.student.named_parameters():
            if "lora_B" in name:
                parameter.normal_(0.0, 0.5)
    roi = torch.zeros(2, 1, H, W)
    roi[..., 8:32, 10:38] = 1.0
    batch = {"id": ["a", "b"], "full": torch.rand(2, 3, H, W), "crop": torch.rand(2, 3, H, W), "crop_roi": roi,
             "full_depth": 1.0 + torch.rand(2, 1, H, W), "crop_box": torch.tensor([[4.0, 2.0, W - 6.0, H - 3.0]] * 2),
             "image_size": torch.tensor([[W, H]] * 2, dtype=torch.float)}
    trainer = SimpleNamespace(datamodule=SimpleNamespace(test_dataloader=lambda: [batch]))
    report = StudyReport("unused")
    report.on_test_start(trainer, module)
    with torch.no_grad():
        report.on_test_batch_end(trainer, module, module.test_step(batch, 0), batch, 0)
    from_the_loop = report.border_band(trainer, module)
    assert set(from_the_loop) == {"teacher", "student", "ground_truth"}
    assert from_the_loop["student"]["dcs"] != from_the_loop["teacher"]["dcs"]
    # the pass it replaces, to the bit
    assert from_the_loop == border_band_rows([batch], {"teacher": module.teacher, "student": module.student})
    silent = StudyReport("unused")
    silent.on_test_start(trainer, module)
    silent.on_test_batch_end(trainer, module, None, batch, 0)  # a test_step that returns nothing: the pass runs
    assert silent.border_band(trainer, module) == from_the_loop
