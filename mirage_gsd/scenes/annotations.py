"""3D-Mirage annotations: LabelMe JSON -> illusion surfaces with their real-object exclusions.

Rules (docs/design.md, "Data formats"): every shape labelled ``illu`` is an illusion polygon in
full-image pixels; other labels are ignored. A polygon covered by another polygon's 2-pixel buffer
is a real object standing inside that illusion and is cut out of the ROI. A file without an
``illu`` polygon is not a scene. Anything malformed raises :class:`AnnotationError` whose message
names the file and the problem in one line, so callers can skip the scene and count it.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon, box
from shapely.validation import explain_validity

from mirage_gsd.io import IMAGE_SUFFIXES, FileRefused, ImageDecodeError, image_header, read_labelme

ILLUSION_LABEL = "illu"
EXCLUSION_BUFFER_PX = 2.0
#: surfaces a ROI is folded from one union at a time (the order real scenes were measured with);
#: more are merged in one cascaded union
UNION_FOLD_MAX = 64


class AnnotationError(ValueError):
    """A scene that cannot be used; ``str(err)`` is ``"<file>: <problem>"``."""

    def __init__(self, path: Path | str, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


class NotAScene(AnnotationError):
    """The file is valid LabelMe but holds no ``illu`` polygon."""


@dataclass(frozen=True)
class Surface:
    """One illusion polygon and the real objects cut out of it, in full-image pixels."""

    polygon: np.ndarray  # (N, 2) float64 x, y
    exclusions: tuple[np.ndarray, ...] = ()

    def geometry(self) -> Polygon:
        outer = Polygon(self.polygon)
        for hole in self.exclusions:
            outer = outer.difference(Polygon(hole))
        return outer


@dataclass(frozen=True)
class Scene:
    key: str
    image_path: Path
    annotation_path: Path
    width: int
    height: int
    surfaces: tuple[Surface, ...]
    warnings: tuple[str, ...] = field(default=())

    @property
    def polygons(self) -> list[np.ndarray]:
        return [s.polygon for s in self.surfaces]

    @property
    def exclusions(self) -> list[np.ndarray]:
        return [hole for s in self.surfaces for hole in s.exclusions]

    def roi_geometry(self) -> Polygon | MultiPolygon:
        """The ROI as one shapely geometry (union of surfaces minus exclusions), clipped to the image."""
        parts = [s.geometry() for s in self.surfaces]
        if len(parts) > UNION_FOLD_MAX:  # one cascaded union: folding thousands in one by one is quadratic
            roi = shapely.union_all(parts)
        else:
            roi = parts[0]
            for part in parts[1:]:
                roi = roi.union(part)
        return roi.intersection(box(0, 0, self.width, self.height))

    def _to_frame(self, crop_box: Iterable[float] | None, size: tuple[int, int] | None):
        """``(h, w)`` and a function mapping image points into the crop frame (int32-truncated)."""
        x1, y1, x2, y2 = (0, 0, self.width, self.height) if crop_box is None else crop_box
        h, w = (int(y2 - y1), int(x2 - x1)) if size is None else size
        scale = np.array([w / (x2 - x1), h / (y2 - y1)])
        offset = np.array([x1, y1], dtype=np.float64)

        def to_frame(points: np.ndarray) -> np.ndarray:
            return ((points - offset) * scale).astype(np.int32)

        return (h, w), to_frame

    def roi_mask(self, crop_box: Iterable[float] | None = None, size: tuple[int, int] | None = None) -> np.ndarray:
        """ROI mask (h, w) uint8 in the frame of ``crop_box`` resampled to ``size`` = (h, w).

        Reference-compatible: polygons scaled into the crop frame, truncated to int32, filled with
        OpenCV, then the exclusions cleared. ``crop_box=None`` is the full image.
        """
        (h, w), to_frame = self._to_frame(crop_box, size)
        mask = np.zeros((h, w), np.uint8)
        cv2.fillPoly(mask, [to_frame(p) for p in self.polygons], 1)
        if self.exclusions:
            cv2.fillPoly(mask, [to_frame(p) for p in self.exclusions], 0)
        return mask

    def surface_masks(self, crop_box: Iterable[float] | None = None, size: tuple[int, int] | None = None) -> np.ndarray:
        """One mask per surface (J, h, w) uint8, by the rule of :meth:`roi_mask` (own exclusions cleared)."""
        (h, w), to_frame = self._to_frame(crop_box, size)
        masks = np.zeros((len(self.surfaces), h, w), np.uint8)
        for mask, surface in zip(masks, self.surfaces, strict=True):
            cv2.fillPoly(mask, [to_frame(surface.polygon)], 1)
            if surface.exclusions:
                cv2.fillPoly(mask, [to_frame(p) for p in surface.exclusions], 0)
        return masks


def image_for(annotation_path: Path, image_field: str | None) -> Path:
    """The image beside a LabelMe JSON: its ``imagePath`` if that exists, else ``<stem>.<ext>``."""
    folder = annotation_path.parent
    if image_field:
        candidate = folder / Path(image_field.replace("\\", "/")).name
        if candidate.exists():
            return candidate
    for suffix in IMAGE_SUFFIXES:
        for name in (annotation_path.stem + suffix, annotation_path.stem + suffix.upper()):
            if (folder / name).exists():
                return folder / name
    raise AnnotationError(annotation_path, f"no image found beside it (imagePath={image_field!r})")


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the image header, without decoding the pixels; an image that is none,
    or over the pixel budget (:func:`mirage_gsd.io.image_header`), makes the scene unusable."""
    try:
        header = image_header(path)
    except ImageDecodeError as err:
        raise AnnotationError(path, f"unreadable image ({err.reason})") from None
    return header.width, header.height


def _polygon_points(shape: dict, index: int, path: Path) -> np.ndarray:
    points = shape.get("points")
    try:
        array = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise AnnotationError(path, f"shape {index} ('illu') has non-numeric points") from None
    if array.ndim != 2 or array.shape[1] != 2:
        raise AnnotationError(path, f"shape {index} ('illu') points must be a list of [x, y] pairs")
    if len(array) < 3:
        raise AnnotationError(path, f"shape {index} ('illu') has {len(array)} points; a polygon needs >= 3")
    if not np.isfinite(array).all():
        raise AnnotationError(path, f"shape {index} ('illu') has NaN or infinite coordinates")
    return array


def _split_exclusions(polygons: list[np.ndarray], shapes: np.ndarray) -> tuple[tuple[Surface, ...], list[int]]:
    """Group polygons (their points and their shapely ``shapes``) into surfaces: one covered by
    another's 2-px buffer is that one's exclusion.

    Two polygons that cover each other are the same shape drawn twice (a common LabelMe slip):
    the later one is dropped and its index returned, so the pair does not cancel out.
    """
    buffered = shapely.buffer(shapes, EXCLUSION_BUFFER_PX)
    areas = shapely.area(shapes)
    # the pairs (j covers i) from a tree over the shapes: only boxes that overlap are tested, so a
    # file of thousands of small polygons costs near-linear time, not a test per pair
    hosts_of: dict[int, set[int]] = {i: set() for i in range(len(shapes))}
    for j, i in zip(*shapely.STRtree(shapes).query(buffered, predicate="covers"), strict=True):
        if i != j:
            hosts_of[int(i)].add(int(j))
    duplicates = {i for i, hosts in hosts_of.items() for j in hosts if j < i and i in hosts_of[j]}
    parent: dict[int, int] = {}
    for i, candidates in hosts_of.items():
        hosts = [j for j in candidates if j not in duplicates and i not in hosts_of[j]]
        if i not in duplicates and hosts:
            parent[i] = min(hosts, key=lambda j: (areas[j], j))  # the tightest host
    surfaces = []
    for i, points in enumerate(polygons):
        if i in parent or i in duplicates:
            continue
        holes = tuple(polygons[k] for k, host in parent.items() if host == i)
        surfaces.append(Surface(points, holes))
    return tuple(surfaces), sorted(duplicates)


def load_scene(annotation_path: Path | str, check_image: bool = True) -> Scene:
    """Parse one LabelMe JSON into a :class:`Scene` (raises :class:`AnnotationError`)."""
    path = Path(annotation_path)
    try:  # regular files only, within the byte, depth and point caps of mirage_gsd.io
        data = read_labelme(path)
    except FileRefused as err:
        raise AnnotationError(path, err.reason) from None

    image_path = image_for(path, data.get("imagePath"))
    if check_image:
        width, height = image_size(image_path)
    else:
        width, height = int(data.get("imageWidth", 0)), int(data.get("imageHeight", 0))
    warnings = []
    json_size = (data.get("imageWidth"), data.get("imageHeight"))
    if None not in json_size and tuple(json_size) != (width, height):
        warnings.append(f"{path}: imageWidth/imageHeight {json_size} differ from the image {width}x{height}; using the image")

    indices, polygons = [], []
    for index, shape in enumerate(data["shapes"]):
        if isinstance(shape, dict) and shape.get("label") == ILLUSION_LABEL:
            indices.append(index)
            polygons.append(_polygon_points(shape, index, path))
    if not polygons:
        raise NotAScene(path, "no 'illu' polygon: not a scene")
    # every check at once over the array of polygons: thousands of them cost one call each, not a loop
    shapes = np.array([Polygon(points) for points in polygons], dtype=object)
    valid, areas = shapely.is_valid(shapes), shapely.area(shapes)
    meets_image = shapely.intersects(shapes, box(0, 0, width, height))
    for index, polygon, simple, area, meets in zip(indices, shapes, valid, areas, meets_image, strict=True):
        if not simple:
            raise AnnotationError(path, f"shape {index} ('illu') is not a simple polygon: {explain_validity(polygon)}")
        if area <= 0:
            raise AnnotationError(path, f"shape {index} ('illu') has zero area")
        if not meets:
            raise AnnotationError(path, f"shape {index} ('illu') lies entirely outside the {width}x{height} image")
    surfaces, duplicates = _split_exclusions(polygons, shapes)
    warnings += [f"{path}: 'illu' polygon {i} repeats another one; ignored" for i in duplicates]
    return Scene(path.stem, image_path, path, width, height, surfaces, tuple(warnings))


def find_annotations(root: Path | str) -> list[Path]:
    """LabelMe JSON files directly in ``root`` (the release is one flat folder), sorted by key."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: not a folder of 3D-Mirage scenes")
    return sorted(root.glob("*.json"), key=lambda p: p.stem)


def load_scenes(root: Path | str, on_error=None) -> list[Scene]:
    """Every valid scene in ``root``; bad files are reported through ``on_error(err)`` and skipped.

    Files without an ``illu`` polygon are silently not scenes (the release mixes them in).
    """
    scenes = []
    for path in find_annotations(root):
        try:
            scenes.append(load_scene(path))
        except NotAScene:
            continue
        except AnnotationError as err:
            if on_error is None:
                raise
            on_error(err)
    return scenes
