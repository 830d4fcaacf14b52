"""The test table's second-order-space figure, drawn by a callback from the module's last points."""

from types import SimpleNamespace

import matplotlib.image as mpimg

from mirage_gsd.callbacks.second_order_plot import SecondOrderPlot


def _points(offset: float) -> list[dict]:
    return [{"top10sum": [1.0 + offset + i, 2.0 + i], "mean10": [1e-4 * (i + 1), 2e-4 * (i + 1)]} for i in range(5)]


def test_the_plot_lands_in_the_modules_results_folder(tmp_path):
    module = SimpleNamespace(results_dir=str(tmp_path / "results"),
                             last_points={"test": {"teacher": _points(0.0), "student": _points(0.5)}})
    trainer = SimpleNamespace(log_dir=str(tmp_path / "logs"), default_root_dir=str(tmp_path))
    SecondOrderPlot().on_test_end(trainer, module)
    picture = mpimg.imread(tmp_path / "results" / "mirage_test_second_order.png")
    assert picture.shape[0] > 100
    assert picture.shape[1] > 100
    assert not (tmp_path / "logs").exists()


def test_without_a_results_folder_it_follows_the_trainers_log_folder(tmp_path):
    module = SimpleNamespace(results_dir=None, last_points={"test": {"teacher": _points(0.0), "student": _points(1.0)}})
    trainer = SimpleNamespace(log_dir=str(tmp_path / "logs"), default_root_dir=str(tmp_path))
    SecondOrderPlot().on_test_end(trainer, module)
    assert (tmp_path / "logs" / "mirage_test_second_order.png").stat().st_size > 10_000


def test_no_test_points_no_figure(tmp_path):
    # a module that only validated (or another LightningModule) leaves no test points: nothing is drawn
    module = SimpleNamespace(results_dir=str(tmp_path), last_points={"val": {"teacher": _points(0.0)}})
    SecondOrderPlot().on_test_end(SimpleNamespace(log_dir=None, default_root_dir=str(tmp_path)), module)
    assert list(tmp_path.iterdir()) == []
