"""The released 3D-Mirage scenes onto disk, from the Hugging Face hub or from a local copy of it.

A folder that already holds a complete copy is used as is, with no network call; a partial one is
completed. A ``.complete`` record written after each success lists the files, so a later run can
tell. A local copy is a stranger's folder: each file is copied through :mod:`.checked`.
"""

from __future__ import annotations

import fnmatch
import json
import os
import stat
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TypedDict

from mirage_gsd.benchmark.datasets.checked import (
    MAX_MEMBER_BYTES,
    MAX_TOTAL_BYTES,
    PARTIAL_SUFFIX,
    Caps,
    Refused,
    folder_inside,
    one_line,
    refusal_line,
    refusing_reader,
    size_text,
    write_checked,
)
from mirage_gsd.io import read_json

MIRAGE_REPO_ID = "hdnndh/3D-Mirage"
#: scenes in the paper's release (47 test + 421 train)
RELEASE_SCENES = 468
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
    #: the scenes a full copy holds (None: not known for this repository)
    expected: int | None
    #: fewer scenes than expected, marked complete because the caller allowed it
    partial: bool



def fetch_3d_mirage(
    out: Path,
    repo_id: str = MIRAGE_REPO_ID,
    revision: str | None = None,
    *,
    source: Path | None = None,
    progress: Callable[[list], Iterable] | None = None,
    max_member_bytes: int = MAX_MEMBER_BYTES,
    max_total_bytes: int = MAX_TOTAL_BYTES,
    expected_scenes: int | None = None,
    allow_partial: bool = False,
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
    (see :mod:`mirage_gsd.benchmark.datasets.checked`) is refused with its scene's other file and named in
    ``summary["refused"]``; the other scenes are copied.

    No file in ``out`` is deleted (a copy of another size than ``source``'s is replaced). On
    success a ``.complete`` record (file names, repo_id, revision) is written; a complete copy
    that has one is used without writing to it (it may be read-only). Raises ``ValueError`` in one line when the hub cannot be reached,
    ``source`` is not a usable copy, or the files do not come in json/image pairs.

    With ``expected_scenes`` (the release's :data:`RELEASE_SCENES`), a copy with fewer scenes is
    not complete: it is kept (a later run completes it) but not recorded, and ``ValueError`` says
    found vs expected, unless ``allow_partial`` records it as complete anyway (``partial`` in the summary).
    """
    out = Path(out)
    before = set(_scene_files(out))
    reused = source is None and _is_complete(out, repo_id, revision, expected_scenes)
    refused: list[str] = []
    if source is not None:
        caps = Caps(max_member_bytes, max_total_bytes)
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
    scenes = len(_paired_stems(names))
    partial = expected_scenes is not None and scenes < expected_scenes
    if partial and not allow_partial and not (reused and _recorded_partial(out)):  # allowed once: recorded so
        where = f"--source {source}" if source is not None else repo_id
        raise ValueError(f"{out}: {scenes} of the release's {expected_scenes} scenes found (from {where}); kept but "
                         f"not marked complete: --allow-partial uses a partial copy as it is")
    if not (reused and (out / RECORD_NAME).is_file()):
        _write_record(out, names, repo_id, revision, source, partial)
    annotations = sum(name.lower().endswith(".json") for name in names)
    return MirageSummary(out=str(out), scenes=scenes, images=len(names) - annotations,
                         annotations=annotations, copied=copied, kept=kept, refused=refused,
                         expected=expected_scenes, partial=partial)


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
        return f"{size_text(info.st_size)}, over the cap of {size_text(member_cap)} per file"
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


def _is_complete(out: Path, repo_id: str, revision: str | None, expected_scenes: int | None = None) -> bool:
    """Every scene file has its partner and, where a record exists, the files are the recorded ones;
    without a record, at least ``expected_scenes`` scenes (a partial copy is complete only once recorded)."""
    names = _scene_files(out)
    if not names or _unpaired(names):
        return False
    record_path = out / RECORD_NAME
    if not record_path.is_file():
        return expected_scenes is None or len(_paired_stems(names)) >= expected_scenes
    try:
        record = read_json(record_path)
    except (OSError, ValueError):
        return False  # an unreadable record proves nothing: fetch again and rewrite it
    if not isinstance(record, dict) or record.get("repo_id") != repo_id:
        return False
    if revision is not None and record.get("revision") != revision:
        return False
    return record.get("names") == names


def _recorded_partial(out: Path) -> bool:
    try:
        return read_json(out / RECORD_NAME).get("partial") is True
    except (OSError, ValueError, AttributeError):
        return False


def _write_record(out: Path, names: list[str], repo_id: str, revision: str | None, source: Path | None,
                  partial: bool = False) -> None:
    record = {"files": len(names), "repo_id": repo_id, "revision": revision,
              "source": None if source is None else str(source), "partial": partial, "names": names}
    partial = out / (RECORD_NAME + PARTIAL_SUFFIX)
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
                         f"({one_line(err)})") from err
    except RepositoryNotFoundError as err:  # GatedRepoError too: a private or gated copy needs a token
        raise ValueError(f"{out}: the Hugging Face hub has no dataset {repo_id} that this machine may read "
                         f"({one_line(err)}); check the name or log in with `hf auth login`") from err
    except Exception as err:  # offline, DNS, proxy, timeout: the hub raises a different class for each
        command = f"hf download {repo_id} --repo-type dataset --local-dir DIR"
        if revision is not None:
            command += f" --revision {revision}"
        raise ValueError(f"{out}: cannot reach the Hugging Face hub for dataset {repo_id} ({one_line(err)}); "
                         f"download it on a machine with network ({command}) and pass --source DIR") from err


def _copy_from_source(source: Path, out: Path, repo_id: str, progress: Callable[[list], Iterable] | None,
                      caps: Caps, refused: list[str]) -> tuple[int, int]:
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
                         f"{f' that can be copied ({refusal_line(_named(found))})' if found else ''}; "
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
        except Refused as why:
            found.append((name, str(why)))
            failed.add(stem)
            continue
        copied += 1
    refused.extend(_named(found))
    return copied, len(names) - len(pending)


def _named(found: list[tuple[str, str]]) -> list[str]:
    return [f"{name}: {why}" for name, why in sorted(found)]


def _copy_file(origin: Path, out: Path, relative: Path, caps: Caps) -> None:
    """Copy ``origin`` to ``out / relative`` through a hidden partial file (an interrupted copy
    never passes for a complete one), checked like an archive member; the file is opened without
    following a link, and must be a regular one when it is open."""
    folder = folder_inside(out, relative.parent)
    try:
        handle = os.open(origin, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    except OSError as err:  # ELOOP: it became a link since it was listed
        raise Refused(f"cannot be opened without following a link ({err.strerror or err})") from None
    with os.fdopen(handle, "rb") as stream:
        info = os.fstat(stream.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise Refused("not a regular file")
        image = relative.suffix.lower() in MIRAGE_IMAGE_SUFFIXES
        write_checked(refusing_reader(stream), info.st_size, folder / relative.name, caps, image)
