"""The benchmark's data onto disk: the released 3D-Mirage scenes and the negative photos.

* :func:`fetch_3d_mirage` puts the 468 released scenes (``<name>.json`` beside ``<name>.jpg|png``)
  in a folder, from the Hugging Face hub or from a local copy of it (``source``). A folder that
  already holds a complete copy is used as is, with no network call; a partial one is completed.
  A ``.complete`` record written after each success lists the files, so a later run can tell.
* :func:`unpack_negatives` takes only the photos out of the official Penn-Fudan and CamVid
  archives (masks, annotations and labels stay inside), one folder per data set.
* :func:`describe` turns either summary into one line for the command that called them (and a
  second naming what was refused).

What comes from a stranger's archive or folder is checked member by member, and a bad member is
refused and named, never written: regular files only (a symbolic link is never followed, a
symlink member never created), a size cap per member and in total (:data:`MAX_MEMBER_BYTES`,
:data:`MAX_TOTAL_BYTES`) from the header and again while streaming (a member that streams more
than its header says is cut off), and every image's header read from its first bytes (an image
within the pixel budget, :func:`mirage_gsd.io.image_header`) before anything is written, then
decoded (:func:`mirage_gsd.io.decode_image`) before it is kept. Nothing is written outside ``out``.

Library functions only: typed arguments in, a summary dict out, every failure a one-line
``ValueError`` that starts with the file or folder at fault. The CLI lives elsewhere.
"""

from __future__ import annotations

import contextlib
import fnmatch
import json
import os
import stat
import zipfile
import zlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TypedDict

from mirage_gsd.benchmark.checked_copy import (
    _COPY_CHUNK,
    _PARTIAL_SUFFIX,
    MAX_MEMBER_BYTES,
    MAX_TOTAL_BYTES,
    _Caps,
    _folder_inside,
    _one_line,
    _reader,
    _refusal_line,
    _Refused,
    _size,
    _write_checked,
)
from mirage_gsd.io import IMAGE_SUFFIXES

__all__ = ["MAX_MEMBER_BYTES", "MAX_TOTAL_BYTES", "MIRAGE_PATTERNS", "MIRAGE_REPO_ID", "NEGATIVE_ARCHIVES",
           "RECORD_NAME", "MirageSummary", "NegativeArchive", "NegativesSummary", "describe", "fetch_3d_mirage",
           "unpack_negatives"]

MIRAGE_REPO_ID = "hdnndh/3D-Mirage"
# the paper notebook's patterns: numbered scenes only (no README.md, .gitattributes or extras)
MIRAGE_PATTERNS = ("[0-9]*.jpg", "[0-9]*.jpeg", "[0-9]*.png", "[0-9]*.json")
MIRAGE_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
RECORD_NAME = ".complete"


class MirageSummary(TypedDict):
    """What :func:`fetch_3d_mirage` left in ``out``; ``copied`` + ``kept`` = every scene file."""

    out: str
    scenes: int
    images: int
    annotations: int
    copied: int
    kept: int
    refused: list[str]


class NegativesSummary(TypedDict):
    """What :func:`unpack_negatives` left in ``out``; ``written`` + ``kept`` = every photo."""

    out: str
    pennfudan: int
    camvid: int
    written: int
    kept: int
    refused: list[str]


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
    max_member_bytes: int = MAX_MEMBER_BYTES,
    max_total_bytes: int = MAX_TOTAL_BYTES,
) -> MirageSummary:
    """Put the 3D-Mirage scene files (:data:`MIRAGE_PATTERNS`) of ``repo_id`` in ``out``.

    With ``source`` (a folder laid out like the hub snapshot: a mirror, an air-gapped copy) the
    matching files are copied from it, skipping those already in ``out`` with the same size.
    Without it, a complete copy in ``out`` is used as is (no network); anything else is
    downloaded with ``huggingface_hub.snapshot_download`` into ``out``, which keeps the files
    already there, so an interrupted run resumes. ``progress`` wraps the list of files copied
    from ``source`` (e.g. ``rich.progress.track``); the hub shows its own bars.

    A file of ``source`` that is a symbolic link (to a file or a folder) or no regular file, over
    ``max_member_bytes``, past ``max_total_bytes`` in all, or an image that does not decode as one
    (see the module's docstring) is refused with its scene's other file and named in
    ``summary["refused"]``; the other scenes are copied.

    No file in ``out`` is deleted (a copy of another size than ``source``'s is replaced). On
    success a ``.complete`` record (file names, repo_id, revision) is written; a complete copy
    that has one is used without writing to it (it may be read-only). Raises ``ValueError`` in one line when the hub cannot be reached,
    ``source`` is not a usable copy, or the files do not come in json/image pairs.
    """
    out = Path(out)
    before = set(_scene_files(out))
    reused = source is None and _is_complete(out, repo_id, revision)
    refused: list[str] = []
    if source is not None:
        caps = _Caps(max_member_bytes, max_total_bytes)
        copied, kept = _copy_from_source(Path(source), out, repo_id, progress, caps, refused)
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
                         annotations=annotations, copied=copied, kept=kept, refused=refused)


def _scene_files(root: Path, refused: list[tuple[str, str]] | None = None, member_cap: int | None = None) -> list[str]:
    """Relative POSIX paths under ``root`` that the hub patterns select, hidden entries left out.

    Patterns match the whole relative path, as the hub matches repository paths; hidden folders
    hold the hub's own ``.cache`` and this module's record and partial copies. With ``refused``
    (a stranger's folder), symbolic links, files that are not regular and files over
    ``member_cap`` are left out and appended as ``(relative path, why)``.
    """
    if not root.is_dir():
        return []
    found = []
    for folder, subfolders, files in os.walk(root):  # never descends into a linked folder
        subfolders[:] = [name for name in subfolders if not name.startswith(".")]
        if refused is not None:
            for name in [n for n in subfolders if (Path(folder) / n).is_symlink()]:
                refused.append(((Path(folder) / name).relative_to(root).as_posix(),
                                "a symbolic link to a folder, not followed"))
                subfolders.remove(name)
        for name in files:
            relative = (Path(folder) / name).relative_to(root).as_posix()
            if name.startswith(".") or not any(fnmatch.fnmatch(relative, p) for p in MIRAGE_PATTERNS):
                continue
            problem = None if refused is None else _source_problem(Path(folder) / name, member_cap)
            if problem is None:
                found.append(relative)
            else:
                refused.append((relative, problem))
    return sorted(found)


def _source_problem(path: Path, member_cap: int | None) -> str | None:
    """Why the file ``path`` of a source folder is not copied (from ``lstat``: links not followed), or None."""
    try:
        info = os.lstat(path)
    except OSError as err:
        return f"unreadable ({err.strerror or err})"
    if stat.S_ISLNK(info.st_mode):
        return "a symbolic link, not followed"
    if not stat.S_ISREG(info.st_mode):
        return "not a regular file"
    if member_cap is not None and info.st_size > member_cap:
        return f"{_size(info.st_size)}, over the cap of {_size(member_cap)} per file"
    return None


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


def _copy_from_source(source: Path, out: Path, repo_id: str, progress: Callable[[list], Iterable] | None,
                      caps: _Caps, refused: list[str]) -> tuple[int, int]:
    """Copy ``source``'s scene files into ``out``; returns ``(copied, kept)`` and appends
    ``"<file>: why"`` to ``refused`` for every file left out (a refused file takes its partner)."""
    if not source.is_dir():
        raise ValueError(f"{source}: not a folder; expected a local copy of the hub dataset {repo_id} "
                         f"(<name>.json beside <name>.jpg|png)")
    found: list[tuple[str, str]] = []
    names = _scene_files(source, found, caps.member)
    bad_stems = {os.path.splitext(name)[0] for name, _ in found}
    found += [(name, "its partner was refused") for name in names if os.path.splitext(name)[0] in bad_stems]
    names = [name for name in names if os.path.splitext(name)[0] not in bad_stems]
    if not names:
        raise ValueError(f"{source}: no file matching {', '.join(MIRAGE_PATTERNS)}"
                         f"{f' that can be copied ({_refusal_line(_named(found))})' if found else ''}; "
                         f"expected a local copy of the hub dataset {repo_id}")
    unpaired = _unpaired(names)
    if unpaired:  # a broken mirror: copy nothing rather than half of it
        raise ValueError(f"{source}: {_pairing_problem(unpaired)}")
    pending = []
    for name in names:
        target = out / name
        if not (target.is_file() and target.stat().st_size == (source / name).stat().st_size):
            pending.append(name)
    # images first: an image refused while copying keeps its annotation out too
    pending.sort(key=lambda name: (name.lower().endswith(".json"), name))
    failed: set[str] = set()
    copied = 0
    for name in progress(pending) if progress else pending:
        stem = os.path.splitext(name)[0]
        if stem in failed:
            found.append((name, "its partner was refused"))
            continue
        try:
            _copy_file(source / name, out, Path(name), caps)
        except _Refused as why:
            found.append((name, str(why)))
            failed.add(stem)
            continue
        copied += 1
    refused.extend(_named(found))
    return copied, len(names) - len(pending)


def _named(found: list[tuple[str, str]]) -> list[str]:
    return [f"{name}: {why}" for name, why in sorted(found)]


def _copy_file(origin: Path, out: Path, relative: Path, caps: _Caps) -> None:
    """Copy ``origin`` to ``out / relative`` through a hidden partial file (an interrupted copy
    never passes for a complete one), checked like an archive member; the file is opened without
    following a link, and must be a regular one when it is open."""
    folder = _folder_inside(out, relative.parent)
    try:
        handle = os.open(origin, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    except OSError as err:  # ELOOP: it became a link since it was listed
        raise _Refused(f"cannot be opened without following a link ({err.strerror or err})") from None
    with os.fdopen(handle, "rb") as stream:
        info = os.fstat(stream.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise _Refused("not a regular file")
        image = relative.suffix.lower() in MIRAGE_IMAGE_SUFFIXES
        _write_checked(_reader(stream), info.st_size, folder / relative.name, caps, image)


# --- negatives -----------------------------------------------------------------------------------


def unpack_negatives(out: Path, pennfudan: Path | None = None, camvid: Path | None = None, *,
                     max_member_bytes: int = MAX_MEMBER_BYTES, max_total_bytes: int = MAX_TOTAL_BYTES) -> NegativesSummary:
    """Photos only from the official archives into ``out/pennfudan/`` and ``out/camvid/``.

    ``pennfudan`` is ``PennFudanPed.zip`` (photos in ``PennFudanPed/PNGImages/``; ``PedMasks/``
    and ``Annotation/`` stay inside), ``camvid`` is ``701_StillsRaw_full.zip`` (photos in
    ``701_StillsRaw_full/``; label folders stay inside). Members are streamed one at a time. A
    photo already there with the same bytes is kept; a different file of that name is never
    overwritten: the photo gets the archive's name as a prefix. Running it twice writes nothing.

    A member that is a symbolic link or no regular file, encrypted, over ``max_member_bytes`` (or
    past ``max_total_bytes`` in all), corrupt, or not an image within the pixel budget is refused
    and named in ``summary["refused"]`` (see the module's docstring); the others are unpacked.

    Raises ``ValueError`` naming the archive when it is missing, not a zip, corrupt or without
    its photo folder, and naming ``out`` when no archive is given.
    """
    out = Path(out)
    given = {key: Path(path) for key, path in (("pennfudan", pennfudan), ("camvid", camvid)) if path is not None}
    if not given:
        names = " and/or ".join(f"{key}={spec.archive}" for key, spec in NEGATIVE_ARCHIVES.items())
        raise ValueError(f"{out}: no negatives archive given; pass {names}")
    counts = dict.fromkeys(NEGATIVE_ARCHIVES, 0)
    written = kept = 0
    refused: list[str] = []
    caps = _Caps(max_member_bytes, max_total_bytes)
    with contextlib.ExitStack() as stack:
        # every archive is checked before anything is written
        opened = {key: _open_archive(path, NEGATIVE_ARCHIVES[key], stack) for key, path in given.items()}
        for key, (archive, members) in opened.items():
            try:
                folder = _folder_inside(out, Path(key))
            except _Refused as why:
                raise ValueError(f"{out}: {why}") from None
            claimed: set[str] = set()
            for member in members:
                try:
                    taken = _unpack_photo(archive, given[key], member, folder, claimed, caps)
                except _Refused as why:
                    refused.append(f"{given[key].name}/{member.filename}: {why}")
                    continue
                written, kept = (written + 1, kept) if taken else (written, kept + 1)
                counts[key] += 1
    return NegativesSummary(out=str(out), pennfudan=counts["pennfudan"], camvid=counts["camvid"],
                            written=written, kept=kept, refused=refused)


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


def _member_problem(member: zipfile.ZipInfo) -> str | None:
    """Why a member cannot be unpacked as a photo, from the archive's directory alone, or None."""
    kind = stat.S_IFMT(member.external_attr >> 16)  # the Unix file type, 0 when the zip did not record one
    if kind == stat.S_IFLNK:
        return "a symbolic link, not followed"
    if kind not in (0, stat.S_IFREG):
        return "not a regular file"
    if member.flag_bits & 0x1:
        return "encrypted"
    return None


def _unpack_photo(archive: zipfile.ZipFile, path: Path, member: zipfile.ZipInfo, folder: Path,
                  claimed: set[str], caps: _Caps) -> bool:
    """Stream ``member`` into ``folder`` under a free name, checked (:func:`_write_checked`);
    ``False`` when the same bytes were there, :class:`_Refused` when it is not taken."""
    problem = _member_problem(member)
    if problem is not None:
        raise _Refused(problem)
    # only the base name is used, so a member path cannot point outside ``folder``
    name = member.filename.replace("\\", "/").rsplit("/", 1)[-1]
    for candidate in _candidate_names(name, path):
        target = folder / candidate
        if candidate in claimed:
            continue
        if target.exists() or target.is_symlink():
            if _same_bytes(target, member):
                claimed.add(candidate)
                return False
            continue
        try:
            stream = archive.open(member)
        except (zipfile.BadZipFile, zlib.error, NotImplementedError, RuntimeError, OSError) as err:
            raise _Refused(f"cannot be opened ({_one_line(err)})") from None  # bad header, method, password
        with stream:
            _write_checked(_reader(stream), member.file_size, target, caps, image=True)
        claimed.add(candidate)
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
    if path.is_symlink() or not path.is_file() or path.stat().st_size != member.file_size:
        return False
    crc = 0
    with open(path, "rb") as stream:
        while chunk := stream.read(_COPY_CHUNK):
            crc = zlib.crc32(chunk, crc)
    return crc == member.CRC


# --- reporting -----------------------------------------------------------------------------------


def describe(summary: MirageSummary | NegativesSummary) -> str:
    """One line saying what :func:`fetch_3d_mirage` or :func:`unpack_negatives` wrote, and a
    second naming a few refused files and counting the rest, when there are any."""
    if "scenes" in summary:
        line = (f"3D-Mirage: {summary['scenes']} scenes ({summary['images']} images, "
                f"{summary['annotations']} annotations) in {summary['out']}; "
                f"{summary['copied']} file(s) copied, {summary['kept']} kept")
    else:
        line = (f"negatives: {summary['pennfudan']} Penn-Fudan and {summary['camvid']} CamVid photos in "
                f"{summary['out']}; {summary['written']} written, {summary['kept']} kept")
    refused = summary.get("refused") or []
    return f"{line}\n{_refusal_line(refused)}" if refused else line
