"""Real people kept on held-out photographs, in the test loop: :class:`RealPeopleKept` writes what
:func:`mirage_gsd.gsd.mask.people.people_kept` measures (the students' relief kept inside the
pedestrians, the mirage mask's false positives there) to ``mirage_people_test.json`` beside the test
table and prints it."""

from __future__ import annotations

import json
from pathlib import Path

from lightning.pytorch import Callback
from lightning.pytorch.utilities import rank_zero_only

from mirage_gsd.gsd.mask.people import people_kept
from mirage_gsd.scenes.views import ViewRenderer


class RealPeopleKept(Callback):
    """At the end of ``test``, :func:`~mirage_gsd.gsd.mask.people.people_kept` on ``people`` (a
    ``data negatives --masks DIR`` folder: photos never trained on, with their pedestrian masks).

    Attach in a config: ``trainer.callbacks: [{class_path: mirage_gsd.callbacks.people.RealPeopleKept,
    init_args: {people: /data/people}}]``; the views are the data module's full view size.
    """

    def __init__(self, people: str, batch_size: int = 8):
        self.people, self.batch_size = Path(people), batch_size
        self.report: dict | None = None

    def on_test_end(self, trainer, pl_module) -> None:
        views = getattr(getattr(trainer, "datamodule", None), "eval_views", None) or ViewRenderer()
        self.report = people_kept(pl_module, self.people, views, self.batch_size)
        self._write(trainer, pl_module, self.report)

    @rank_zero_only
    def _write(self, trainer, pl_module, report: dict) -> None:
        folder = Path(getattr(pl_module, "results_dir", None) or trainer.log_dir or trainer.default_root_dir)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "mirage_people_test.json").write_text(json.dumps(report, indent=1))
        gated = (f", gated {report['kept_gated']:.0%}; mirage mask on them: mean {report['mask_mean']:.3f}, "
                 f"{report['mask_share']:.1%} above 0.5") if "kept_gated" in report else ""
        print(f"real people kept ({report['people']} held-out photos, student / teacher energy inside them): "
              f"plain {report['kept_plain']:.0%}{gated}")


__all__ = ["RealPeopleKept"]
