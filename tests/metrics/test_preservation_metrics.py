"""The preservation benchmarks' functional half: ordinal agreement of point pairs."""

import pytest
import torch

from mirage_gsd.metrics.functional.preservation import ordinal_correct


def test_ordinal_correct_follows_the_output_convention():
    pred = torch.tensor([[0.0, 1.0], [2.0, 3.0]]).view(1, 1, 2, 2)
    closer, further = torch.tensor([[[1, 1], [0, 0]]]), torch.tensor([[[0, 0], [0, 0]]])
    # disparity: larger is closer; a tie is never correct
    assert ordinal_correct(pred, closer, further, "disparity").tolist() == [[True, False]]
    assert ordinal_correct(pred, closer, further, "depth").tolist() == [[False, False]]
    with pytest.raises(ValueError, match="output must be one of"):
        ordinal_correct(pred, closer, further, "inverse")


def test_ordinal_correct_checks_bounds():
    pred = torch.zeros(1, 1, 2, 2)
    with pytest.raises(ValueError, match="outside"):
        ordinal_correct(pred, torch.tensor([[[0, 2]]]), torch.tensor([[[0, 0]]]))
