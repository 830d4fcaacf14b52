"""The probe's figures and the ``plot`` command's: the second-order-space plot, baseline-vs-model
panels, and the boundary-mask figures of a scene folder (for annotation checks)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from mirage_gsd.benchmark.probe.errors import ProbeError


def draw_probe_plots(result: dict, records: Sequence[dict], folders: dict[str, Path], out: Path, panels: int = 3,
                     console=None) -> list[Path]:
    """The second-order-space plot of every model, and baseline-vs-model panels of the first instances."""
    from mirage_gsd.benchmark.scoring import PredictionError, load_prediction
    from mirage_gsd.benchmark.viz import plot_instance_panels, plot_second_order_space
    from mirage_gsd.io import load_image
    from mirage_gsd.scenes.annotations import AnnotationError, load_scene

    written = [out / "second_order_space.png"]
    plot_second_order_space({m["name"]: m["per_instance"] for m in result["models"]}, written[0])
    baseline = result["baseline"]
    others = [m["name"] for m in result["models"] if m["name"] != baseline]
    for record in list(records)[: max(panels, 0)] if others else []:
        try:
            image = load_image(record["image_path"])
            roi = load_scene(record["annotation_path"]).roi_mask()
        except (AnnotationError, ValueError) as err:
            if console is not None:
                console.print(f"[yellow]no panel[/yellow] for {record['id']}: {err}", markup=False)
            continue
        for other in others:
            try:
                views = [load_prediction(folders[name] / view / f"{key}.npy")
                         for name in (baseline, other) for view, key in (("full", record["scene"]), ("crop", record["id"]))]
            except PredictionError as err:
                if console is not None:
                    console.print(f"[yellow]no panel[/yellow] for {record['id']}: {err}", markup=False)
                continue
            path = out / "panels" / other / f"{record['id']}.png"
            plot_instance_panels(image, roi, *views, out_png=path, crop_box=record["crop_box"], names=(baseline, other),
                                 title=f"{record['id']}: {baseline} (baseline) vs {other}")
            written.append(path)
    return written



def scores_for_plot(path: Path | str) -> dict[str, list]:
    """Per-instance values by model from a probe ``scores.json`` or a ``score --out`` JSON."""
    from mirage_gsd.io import FileRefused, read_json

    path = Path(path)
    if not path.exists():
        raise ProbeError(path, "scores file not found")
    try:
        document = read_json(path)
    except FileRefused as err:
        raise ProbeError(path, err.reason) from None
    if isinstance(document, dict) and isinstance(document.get("models"), list):
        return {m["name"]: m["per_instance"] for m in document["models"]}
    if isinstance(document, dict) and isinstance(document.get("per_instance"), list):
        return {path.stem: document["per_instance"]}
    raise ProbeError(path, "no per-instance values: expected a probe scores.json or a `score --out` JSON")


def draw_mask_figures(root: Path | str, out: Path | str, limit: int | None = None, size: tuple[int, int] | None = None,
                      predictions: Path | str | None = None, console=None) -> list[Path]:
    """Boundary-mask figures (ROI, ring, guard, edge, seam) of the scenes in ``root``, for annotation checks."""
    from mirage_gsd.benchmark.scoring import PredictionError, load_prediction
    from mirage_gsd.benchmark.viz import plot_boundary_masks
    from mirage_gsd.io import ImageDecodeError, load_image
    from mirage_gsd.pixels import resize_image
    from mirage_gsd.scenes.annotations import load_scenes

    def report(err) -> None:
        if console is not None:
            console.print(f"[yellow]skipped[/yellow] {err}", markup=False)

    scenes = load_scenes(root, on_error=report)
    if not scenes:
        raise ProbeError(root, "no 3D-Mirage scene (LabelMe JSON with an 'illu' polygon) found")
    written = []
    for scene in scenes[: limit if limit is not None else len(scenes)]:
        try:
            image = load_image(scene.image_path)
        except ImageDecodeError as err:  # one bad image costs its figure, not the others
            report(err)
            continue
        if size is not None:
            image = resize_image(image, size)
        roi = scene.roi_mask(None, tuple(image.shape[:2]))
        prediction = None
        if predictions is not None and (Path(predictions) / "full" / f"{scene.key}.npy").exists():
            try:
                prediction = load_prediction(Path(predictions) / "full" / f"{scene.key}.npy")
            except PredictionError as err:  # the figure splits the ring by luminance instead
                report(err)
        path = Path(out) / f"{scene.key}_masks.png"
        plot_boundary_masks(image, roi, path, prediction=prediction,
                            title=f"{scene.key}: {image.shape[1]}x{image.shape[0]} px, {len(scene.surfaces)} surface(s)")
        written.append(path)
    return written

