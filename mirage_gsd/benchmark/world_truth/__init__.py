"""Ground-truth checks on Mirage World's held-out scenes: what no real benchmark can measure.

For every held-out scene the world has the painted image, its real twin (same camera, the objects
real) and its flat control (the painting removed), all with ground-truth depth, rendered at twice
the models' views; a crop view of each is cut with the test instance's box. The modules, in the
order they build on each other:

- :mod:`~.sets`: the view sets (full and crop) with their ground truth and masks;
- :mod:`~.figures`: one answer's figures on a set (ROI energies on paintings, twins and flat
  controls, AbsRel on the ROI and on the twins' objects, relief recovery), intervals over scenes,
  each answer's change against the teacher (paint drop, two-sided twin energy change, selectivity,
  relief kept);
- :mod:`~.references`: DCS / CCS / BG R^2 of answers on the test loop's instances, beside the
  ground truth, its ROI planes and a tilted plane;
- :mod:`~.evaluate`: the whole report of a teacher, a student and a mirage mask's gate, by view;
- :mod:`~.study`: what the world study adds per variant (the part of DCS on the ROI's border band,
  the selectivity in the study table's keys);
- :mod:`~.table` and :mod:`~.panels`: the printed report (80 columns) and its picture.
"""

from mirage_gsd.benchmark.world_truth.evaluate import (
    answers_of,
    evaluate_answers,
    evaluate_world,
    predict_disparity,
    view_report,
)
from mirage_gsd.benchmark.world_truth.figures import (
    BOOTSTRAP_DRAWS,
    FIGURES,
    INTERIOR_PX,
    bootstrap,
    energy_change,
    entry_statistics,
    erode,
    figures,
    percentile_interval,
    row_report,
    scene_draws,
    selectivity_figures,
)
from mirage_gsd.benchmark.world_truth.references import (
    dcs_rows,
    instance_statistics,
    plane_filled,
    reference_answers,
    write_truth_predictions,
)
from mirage_gsd.benchmark.world_truth.sets import (
    VIEWS,
    held_out_scene_keys,
    instance_records,
    load_world_views,
    reference_predictions,
)
from mirage_gsd.benchmark.world_truth.study import (
    BAND_PX,
    BorderBandTally,
    border_band_rows,
    border_band_share,
    dcs_of_top_sums,
    study_selectivity,
)

__all__ = [
    "BAND_PX",
    "BOOTSTRAP_DRAWS",
    "FIGURES",
    "INTERIOR_PX",
    "VIEWS",
    "BorderBandTally",
    "answers_of",
    "bootstrap",
    "border_band_rows",
    "border_band_share",
    "dcs_of_top_sums",
    "dcs_rows",
    "energy_change",
    "entry_statistics",
    "erode",
    "evaluate_answers",
    "evaluate_world",
    "figures",
    "held_out_scene_keys",
    "instance_records",
    "instance_statistics",
    "load_world_views",
    "percentile_interval",
    "plane_filled",
    "predict_disparity",
    "reference_answers",
    "reference_predictions",
    "row_report",
    "scene_draws",
    "selectivity_figures",
    "study_selectivity",
    "view_report",
    "write_truth_predictions",
]
