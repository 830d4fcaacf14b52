"""The negative photos onto disk: only the photos taken out of the official Penn-Fudan and CamVid archives.

Masks, annotations and labels stay inside; members are streamed one at a time, each checked
through :mod:`.checked` (the archives are a stranger's).
"""

from __future__ import annotations

import contextlib
import os
import stat
import zipfile
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TypedDict

from mirage_gsd.benchmark.datasets.checked import (
    COPY_CHUNK,
    MAX_MEMBER_BYTES,
    MAX_TOTAL_BYTES,
    Caps,
    Refused,
    folder_inside,
    one_line,
    refusing_reader,
    write_checked,
)
from mirage_gsd.io import IMAGE_SUFFIXES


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
    and named in ``summary["refused"]`` (see :mod:`mirage_gsd.benchmark.datasets.checked`); the others are unpacked.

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
    caps = Caps(max_member_bytes, max_total_bytes)
    with contextlib.ExitStack() as stack:
        # every archive is checked before anything is written
        opened = {key: _open_archive(path, NEGATIVE_ARCHIVES[key], stack) for key, path in given.items()}
        for key, (archive, members) in opened.items():
            try:
                folder = folder_inside(out, Path(key))
            except Refused as why:
                raise ValueError(f"{out}: {why}") from None
            claimed: set[str] = set()
            for member in members:
                try:
                    taken = _unpack_photo(archive, given[key], member, folder, claimed, caps)
                except Refused as why:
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
        raise ValueError(f"{path}: not a zip archive ({one_line(err)}); expected {expected}") from err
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
                  claimed: set[str], caps: Caps) -> bool:
    """Stream ``member`` into ``folder`` under a free name, checked (:func:`write_checked`);
    ``False`` when the same bytes were there, :class:`Refused` when it is not taken."""
    problem = _member_problem(member)
    if problem is not None:
        raise Refused(problem)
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
            raise Refused(f"cannot be opened ({one_line(err)})") from None  # bad header, method, password
        with stream:
            write_checked(refusing_reader(stream), member.file_size, target, caps, image=True)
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
        while chunk := stream.read(COPY_CHUNK):
            crc = zlib.crc32(chunk, crc)
    return crc == member.CRC
