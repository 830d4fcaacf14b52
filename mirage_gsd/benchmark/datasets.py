"""The benchmark's data onto disk: the released 3D-Mirage scenes and the negative photos.

* :func:`fetch_3d_mirage` puts the 468 released scenes (``<name>.json`` beside ``<name>.jpg|png``)
  in a folder, from the Hugging Face hub or from a local copy of it (``source``). A folder that
  already holds a complete copy is used as is, with no network call; a partial one is completed.
  A ``.complete`` record written after each success lists the files, so a later run can tell.
* :func:`unpack_negatives` takes only the photos out of the official Penn-Fudan and CamVid
  archives (masks, annotations and labels stay inside), one folder per data set.
* :func:`describe` turns either summary into one line for the command that called them.

Library functions only: typed arguments in, a summary dict out, every failure a one-line
``ValueError`` that starts with the file or folder at fault. The CLI lives elsewhere.
"""

from __future__ import annotations

import contextlib
import fnmatch
import json
import os
import shutil
import zipfile
import zlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TypedDict

from mirage_gsd.io import IMAGE_SUFFIXES

__all__ = ["MIRAGE_PATTERNS", "MIRAGE_REPO_ID", "NEGATIVE_ARCHIVES", "RECORD_NAME", "MirageSummary",
           "NegativeArchive", "NegativesSummary", "describe", "fetch_3d_mirage", "unpack_negatives"]

MIRAGE_REPO_ID = "hdnndh/3D-Mirage"
# the paper notebook's patterns: numbered scenes only (no README.md, .gitattributes or extras)
MIRAGE_PATTERNS = ("[0-9]*.jpg", "[0-9]*.jpeg", "[0-9]*.png", "[0-9]*.json")
MIRAGE_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
RECORD_NAME = ".complete"
_PARTIAL_SUFFIX = ".partial"
_COPY_CHUNK = 1 << 20


class MirageSummary(TypedDict):
    """What :func:`fetch_3d_mirage` left in ``out``; ``copied`` + ``kept`` = every scene file."""

    out: str
    scenes: int
    images: int
    annotations: int
    copied: int
    kept: int


class NegativesSummary(TypedDict, total=False):
    """What :func:`unpack_negatives` left in ``out``; ``written`` + ``kept`` = every photo (``people``:
    the held-out photos with masks, with ``--masks``)."""

    out: str
    pennfudan: int
    camvid: int
    written: int
    kept: int


@dataclass(frozen=True)
class NegativeArchive:
    """An official archive of negatives: its file name and the folder inside that holds the photos."""

    title: str
    archive: str
    image_folder: str


NEGATIVE_ARCHIVES = {
    "pennfudan": NegativeArchive("Penn-Fudan", "PennFudanPed.zip", "PennFudanPed/PNGImages"),
    "camvid": NegativeArchive("CamVid", "701_StillsRaw_full.zip", "701_StillsRaw_full"),
}


# --- 3D-Mirage -----------------------------------------------------------------------------------


def fetch_3d_mirage(
    out: Path,
    repo_id: str = MIRAGE_REPO_ID,
    revision: str | None = None,
    *,
    source: Path | None = None,
    progress: Callable[[list], Iterable] | None = None,
) -> MirageSummary:
    """Put the 3D-Mirage scene files (:data:`MIRAGE_PATTERNS`) of ``repo_id`` in ``out``.

    With ``source`` (a folder laid out like the hub snapshot: a mirror, an air-gapped copy) the
    matching files are copied from it, skipping those already in ``out`` with the same size.
    Without it, a complete copy in ``out`` is used as is (no network); anything else is
    downloaded with ``huggingface_hub.snapshot_download`` into ``out``, which keeps the files
    already there, so an interrupted run resumes. ``progress`` wraps the list of files copied
    from ``source`` (e.g. ``rich.progress.track``); the hub shows its own bars.

    No file in ``out`` is deleted (a copy of another size than ``source``'s is replaced). On
    success a ``.complete`` record (file names, repo_id, revision) is written; a complete copy
    that has one is used without writing to it (it may be read-only). Raises ``ValueError`` in one line when the hub cannot be reached,
    ``source`` is not a usable copy, or the files do not come in json/image pairs.
    """
    out = Path(out)
    before = set(_scene_files(out))
    reused = source is None and _is_complete(out, repo_id, revision)
    if source is not None:
        copied, kept = _copy_from_source(Path(source), out, repo_id, progress)
    elif reused:
        copied, kept = 0, len(before)
    else:
        _download(out, repo_id, revision)
        after = set(_scene_files(out))
        kept = len(before & after)
        copied = len(after) - kept
    names = _scene_files(out)
    if not names:
        raise ValueError(f"{out}: no 3D-Mirage file ({', '.join(MIRAGE_PATTERNS)}) after fetching {repo_id}")
    unpaired = _unpaired(names)
    if unpaired:
        raise ValueError(f"{out}: {_pairing_problem(unpaired)}")
    if not (reused and (out / RECORD_NAME).is_file()):
        _write_record(out, names, repo_id, revision, source)
    annotations = sum(name.lower().endswith(".json") for name in names)
    return MirageSummary(out=str(out), scenes=len(_paired_stems(names)), images=len(names) - annotations,
                         annotations=annotations, copied=copied, kept=kept)


def _scene_files(root: Path) -> list[str]:
    """Relative POSIX paths under ``root`` that the hub patterns select, hidden entries left out.

    Patterns match the whole relative path, as the hub matches repository paths; hidden folders
    hold the hub's own ``.cache`` and this module's record and partial copies.
    """
    if not root.is_dir():
        return []
    found = []
    for folder, subfolders, files in os.walk(root):
        subfolders[:] = [name for name in subfolders if not name.startswith(".")]
        for name in files:
            relative = (Path(folder) / name).relative_to(root).as_posix()
            if not name.startswith(".") and any(fnmatch.fnmatch(relative, p) for p in MIRAGE_PATTERNS):
                found.append(relative)
    return sorted(found)


def _paired_stems(names: list[str]) -> set[str]:
    """Scene keys (relative path without suffix) that have both a ``.json`` and an image."""
    annotated, pictured = set(), set()
    for name in names:
        stem, suffix = os.path.splitext(name)
        (annotated if suffix.lower() == ".json" else pictured).add(stem)
    return annotated & pictured


def _unpaired(names: list[str]) -> list[str]:
    paired = _paired_stems(names)
    return [name for name in names if os.path.splitext(name)[0] not in paired]


def _pairing_problem(unpaired: list[str]) -> str:
    shown = ", ".join(unpaired[:3]) + (", ..." if len(unpaired) > 3 else "")
    return (f"{len(unpaired)} file(s) without their partner ({shown}); every <name>.json needs an image "
            f"<name>{'|'.join(MIRAGE_IMAGE_SUFFIXES)} beside it and every image its <name>.json")


def _is_complete(out: Path, repo_id: str, revision: str | None) -> bool:
    """Every scene file has its partner and, where a record exists, the files are the recorded ones."""
    names = _scene_files(out)
    if not names or _unpaired(names):
        return False
    record_path = out / RECORD_NAME
    if not record_path.is_file():
        return True
    try:
        record = json.loads(record_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False  # an unreadable record proves nothing: fetch again and rewrite it
    if not isinstance(record, dict) or record.get("repo_id") != repo_id:
        return False
    if revision is not None and record.get("revision") != revision:
        return False
    return record.get("names") == names


def _write_record(out: Path, names: list[str], repo_id: str, revision: str | None, source: Path | None) -> None:
    record = {"files": len(names), "repo_id": repo_id, "revision": revision,
              "source": None if source is None else str(source), "names": names}
    partial = out / (RECORD_NAME + _PARTIAL_SUFFIX)
    partial.write_text(json.dumps(record, indent=1) + "\n", encoding="utf-8")
    os.replace(partial, out / RECORD_NAME)


def _download(out: Path, repo_id: str, revision: str | None) -> None:
    # huggingface_hub comes with transformers; imported here so the rest of the module needs no hub
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import RepositoryNotFoundError, RevisionNotFoundError

    out.mkdir(parents=True, exist_ok=True)
    try:
        # local_dir keeps files already there (resume); nothing here deletes them on failure
        snapshot_download(repo_id=repo_id, repo_type="dataset", allow_patterns=list(MIRAGE_PATTERNS),
                          local_dir=out, revision=revision)
    except RevisionNotFoundError as err:
        raise ValueError(f"{out}: dataset {repo_id} has no revision {revision!r} on the Hugging Face hub "
                         f"({_one_line(err)})") from err
    except RepositoryNotFoundError as err:  # GatedRepoError too: a private or gated copy needs a token
        raise ValueError(f"{out}: the Hugging Face hub has no dataset {repo_id} that this machine may read "
                         f"({_one_line(err)}); check the name or log in with `hf auth login`") from err
    except Exception as err:  # offline, DNS, proxy, timeout: the hub raises a different class for each
        command = f"hf download {repo_id} --repo-type dataset --local-dir DIR"
        if revision is not None:
            command += f" --revision {revision}"
        raise ValueError(f"{out}: cannot reach the Hugging Face hub for dataset {repo_id} ({_one_line(err)}); "
                         f"download it on a machine with network ({command}) and pass --source DIR") from err


def _one_line(err: BaseException, limit: int = 160) -> str:
    text = " ".join(str(err).split())
    text = text if len(text) <= limit else text[: limit - 3] + "..."
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def _copy_from_source(source: Path, out: Path, repo_id: str,
                      progress: Callable[[list], Iterable] | None) -> tuple[int, int]:
    """Copy ``source``'s scene files into ``out``; returns ``(copied, kept)``."""
    if not source.is_dir():
        raise ValueError(f"{source}: not a folder; expected a local copy of the hub dataset {repo_id} "
                         f"(<name>.json beside <name>.jpg|png)")
    names = _scene_files(source)
    if not names:
        raise ValueError(f"{source}: no file matching {', '.join(MIRAGE_PATTERNS)}; expected a local copy "
                         f"of the hub dataset {repo_id}")
    unpaired = _unpaired(names)
    if unpaired:  # a broken mirror: copy nothing rather than half of it
        raise ValueError(f"{source}: {_pairing_problem(unpaired)}")
    pending = []
    for name in names:
        target = out / name
        if not (target.is_file() and target.stat().st_size == (source / name).stat().st_size):
            pending.append(name)
    for name in progress(pending) if progress else pending:
        _copy_file(source / name, out / name)
    return len(pending), len(names) - len(pending)


def _copy_file(origin: Path, target: Path) -> None:
    """Copy through a hidden partial file, so an interrupted copy never passes for a complete one."""
    target.parent.mkdir(parents=True, exist_ok=True)
    partial = target.with_name(f".{target.name}{_PARTIAL_SUFFIX}")
    shutil.copyfile(origin, partial)
    os.replace(partial, target)


# --- negatives -----------------------------------------------------------------------------------


#: every PEOPLE_EVERY-th Penn-Fudan photo (sorted by name) is held out with its mask by ``--masks``
PEOPLE_EVERY = 5
PEOPLE_MASKS = "PennFudanPed/PedMasks"


def _held_out_people(members: list[zipfile.ZipInfo]) -> set[str]:
    """The names of the Penn-Fudan photos held out as real people (a fixed fifth, by sorted name)."""
    names = sorted(info.filename for info in members)
    return set(names[PEOPLE_EVERY - 1::PEOPLE_EVERY])


def unpack_people(archive: zipfile.ZipFile, path: Path, members: list[zipfile.ZipInfo], people: Path) -> int:
    """The held-out people: their photos into ``people/images/`` and their ``PedMasks`` (instance ids, 0
    background) into ``people/masks/<stem>_mask.png``; a photo whose mask is missing is a ``ValueError``."""
    (people / "images").mkdir(parents=True, exist_ok=True)
    (people / "masks").mkdir(parents=True, exist_ok=True)
    masks = {info.filename.rsplit("/", 1)[-1]: info for info in archive.infolist()
             if not info.is_dir() and PEOPLE_MASKS in info.filename.replace("\\", "/")}
    count = 0
    for member in members:
        stem = member.filename.replace("\\", "/").rsplit("/", 1)[-1].rsplit(".", 1)[0]
        mask = masks.get(f"{stem}_mask.png")
        if mask is None:
            raise ValueError(f"{path}: no {PEOPLE_MASKS}/{stem}_mask.png for {member.filename}")
        _unpack_photo(archive, path, member, people / "images", set())
        _unpack_photo(archive, path, mask, people / "masks", set())
        count += 1
    return count


def unpack_negatives(out: Path, pennfudan: Path | None = None, camvid: Path | None = None,
                     people: Path | None = None) -> NegativesSummary:
    """Photos only from the official archives into ``out/pennfudan/`` and ``out/camvid/``.

    ``pennfudan`` is ``PennFudanPed.zip`` (photos in ``PennFudanPed/PNGImages/``; ``PedMasks/``
    and ``Annotation/`` stay inside), ``camvid`` is ``701_StillsRaw_full.zip`` (photos in
    ``701_StillsRaw_full/``; label folders stay inside). Members are streamed one at a time. A
    photo already there with the same bytes is kept; a different file of that name is never
    overwritten: the photo gets the archive's name as a prefix. Running it twice writes nothing.

    ``people`` (``data negatives --masks DIR``): a fixed fifth of the Penn-Fudan photos (every
    :data:`PEOPLE_EVERY`-th by name) goes with its ``PedMasks`` mask to ``people/`` instead of
    ``out/pennfudan/``: real people never trained on, for the mirage mask's false positives
    (:func:`unpack_people`). ``people`` must lie outside ``out`` (a recursive negatives search would find it).

    Raises ``ValueError`` naming the archive when it is missing, not a zip, corrupt or without
    its photo folder, and naming ``out`` when no archive is given.
    """
    out = Path(out)
    given = {key: Path(path) for key, path in (("pennfudan", pennfudan), ("camvid", camvid)) if path is not None}
    if not given:
        names = " and/or ".join(f"{key}={spec.archive}" for key, spec in NEGATIVE_ARCHIVES.items())
        raise ValueError(f"{out}: no negatives archive given; pass {names}")
    if people is not None:
        people = Path(people)
        if pennfudan is None:
            raise ValueError(f"--masks {people}: the held-out people come from Penn-Fudan; pass --pennfudan too")
        if people.resolve().is_relative_to(out.resolve()):
            raise ValueError(f"--masks {people}: lies inside --out {out}, where the negatives are searched; "
                             "pick a folder outside it")
    counts = dict.fromkeys(NEGATIVE_ARCHIVES, 0)
    written = kept = held = 0
    with contextlib.ExitStack() as stack:
        # every archive is checked before anything is written
        opened = {key: _open_archive(path, NEGATIVE_ARCHIVES[key], stack) for key, path in given.items()}
        for key, (archive, members) in opened.items():
            folder = out / key
            folder.mkdir(parents=True, exist_ok=True)
            claimed: set[str] = set()
            if key == "pennfudan" and people is not None:
                names = _held_out_people(members)
                held = unpack_people(archive, given[key], [m for m in members if m.filename in names], people)
                members = [m for m in members if m.filename not in names]
            for member in members:
                if _unpack_photo(archive, given[key], member, folder, claimed):
                    written += 1
                else:
                    kept += 1
            counts[key] = len(members)
    summary = NegativesSummary(out=str(out), pennfudan=counts["pennfudan"], camvid=counts["camvid"],
                               written=written, kept=kept)
    if people is not None:
        summary["people"] = held
        summary["people_out"] = str(people)
    return summary


def _open_archive(path: Path, spec: NegativeArchive,
                  stack: contextlib.ExitStack) -> tuple[zipfile.ZipFile, list[zipfile.ZipInfo]]:
    """The open archive and its photo members (sorted), or a one-line ``ValueError`` naming it."""
    expected = f"the {spec.title} archive {spec.archive} with {spec.image_folder}/*.png"
    if not path.is_file():
        raise ValueError(f"{path}: no such file; expected {expected}")
    try:
        archive = stack.enter_context(zipfile.ZipFile(path))
    except (zipfile.BadZipFile, OSError) as err:
        raise ValueError(f"{path}: not a zip archive ({_one_line(err)}); expected {expected}") from err
    members = sorted((info for info in archive.infolist() if _is_photo_member(info, spec.image_folder)),
                     key=lambda info: info.filename)
    if not members:
        raise ValueError(f"{path}: no image under {spec.image_folder}/ inside; expected {expected}")
    return archive, members


def _is_photo_member(info: zipfile.ZipInfo, image_folder: str) -> bool:
    """A file directly in ``image_folder`` (at the archive's root or one folder down), not hidden."""
    if info.is_dir():
        return False
    parts = info.filename.replace("\\", "/").split("/")
    if any(part.startswith(".") or part == "__MACOSX" for part in parts):  # macOS resource forks
        return False
    parent = "/".join(parts[:-1])
    in_folder = parent == image_folder or parent.endswith("/" + image_folder)
    return in_folder and os.path.splitext(parts[-1])[1].lower() in IMAGE_SUFFIXES


def _unpack_photo(archive: zipfile.ZipFile, path: Path, member: zipfile.ZipInfo, folder: Path,
                  claimed: set[str]) -> bool:
    """Stream ``member`` into ``folder`` under a free name; ``False`` when the same bytes were there."""
    # only the base name is used, so a member path cannot point outside ``folder``
    name = member.filename.replace("\\", "/").rsplit("/", 1)[-1]
    for candidate in _candidate_names(name, path):
        target = folder / candidate
        if candidate in claimed:
            continue
        if target.exists():
            if _same_bytes(target, member):
                claimed.add(candidate)
                return False
            continue
        claimed.add(candidate)
        partial = folder / f".{candidate}{_PARTIAL_SUFFIX}"
        try:
            with archive.open(member) as stream, open(partial, "wb") as sink:
                shutil.copyfileobj(stream, sink, _COPY_CHUNK)
        except (zipfile.BadZipFile, zlib.error, EOFError) as err:
            partial.unlink(missing_ok=True)
            raise ValueError(f"{path}: member {member.filename} is corrupt ({_one_line(err)}); "
                             f"download the archive again") from err
        os.replace(partial, target)
        return True
    raise AssertionError("unreachable: _candidate_names never ends")


def _candidate_names(name: str, archive: Path) -> Iterable[str]:
    """``name``, then ``<archive>_<name>``, then ``<archive>_2_<name>``, ... (never ends)."""
    yield name
    yield f"{archive.stem}_{name}"
    index = 2
    while True:
        yield f"{archive.stem}_{index}_{name}"
        index += 1


def _same_bytes(path: Path, member: zipfile.ZipInfo) -> bool:
    if not path.is_file() or path.stat().st_size != member.file_size:
        return False
    crc = 0
    with open(path, "rb") as stream:
        while chunk := stream.read(_COPY_CHUNK):
            crc = zlib.crc32(chunk, crc)
    return crc == member.CRC


# --- reporting -----------------------------------------------------------------------------------


def describe(summary: MirageSummary | NegativesSummary) -> str:
    """One line saying what :func:`fetch_3d_mirage` or :func:`unpack_negatives` wrote."""
    if "scenes" in summary:
        return (f"3D-Mirage: {summary['scenes']} scenes ({summary['images']} images, "
                f"{summary['annotations']} annotations) in {summary['out']}; "
                f"{summary['copied']} file(s) copied, {summary['kept']} kept")
    line = (f"negatives: {summary['pennfudan']} Penn-Fudan and {summary['camvid']} CamVid photos in "
            f"{summary['out']}; {summary['written']} written, {summary['kept']} kept")
    if "people" in summary:
        line += f"; {summary['people']} held-out people with their masks in {summary['people_out']}"
    return line
