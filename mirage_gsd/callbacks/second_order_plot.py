"""The test table's figure: after ``test``, every instance of the teacher and the student as a
point of the second-order space (full vs crop top-10% sum and upper mean), written beside
``mirage_test.json`` as ``mirage_test_second_order.png``. The points are the module's
(``GSDModule.last_points``, from the synced metric states); the drawing is the benchmark's."""

from __future__ import annotations

from pathlib import Path

from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities import rank_zero_only

__all__ = ["SecondOrderPlot"]


class SecondOrderPlot(Callback):
    """Draw ``mirage_test_second_order.png`` when a test loop ends (the LightningCLI attaches it)."""

    def on_test_end(self, trainer, pl_module) -> None:
        points = getattr(pl_module, "last_points", {}).get("test")
        if not points:
            return
        # the folder on every rank: trainer.log_dir broadcasts, so it must not be read in rank-zero-only code
        folder = Path(getattr(pl_module, "results_dir", None) or trainer.log_dir or trainer.default_root_dir)
        self._draw(points, folder / "mirage_test_second_order.png")

    @rank_zero_only
    def _draw(self, points: dict, out_png: Path) -> None:
        from mirage_gsd.benchmark.viz import plot_second_order_space  # matplotlib only once a test table is written

        plot_second_order_space({who: points[who] for who in ("teacher", "student")}, out_png)
