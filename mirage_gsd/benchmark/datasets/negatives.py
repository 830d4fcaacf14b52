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


class NegativesSummary(TypedDict, total=False):
    """What :func:`unpack_negatives` left in ``out``; ``written`` + ``kept`` = every photo (``people``,
    ``people_out``: the held-out photos with their masks, with ``--masks``)."""

    out: str
    pennfudan: int
    camvid: int
    written: int
    kept: int
    refused: list[str]
    people: int
    people_out: str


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

#: every PEOPLE_EVERY-th Penn-Fudan photo (sorted by name) is held out with its mask by ``--masks``
PEOPLE_EVERY = 5
PEOPLE_MASKS = "PennFudanPed/PedMasks"


def _held_out_people(members: list[zipfile.ZipInfo]) -> set[str]:
    """The names of the Penn-Fudan photos held out as real people (a fixed fifth, by sorted name)."""
    names = sorted(info.filename for info in members)
    return set(names[PEOPLE_EVERY - 1::PEOPLE_EVERY])


def unpack_people(archive: zipfile.ZipFile, path: Path, members: list[zipfile.ZipInfo], people: Path, caps: Caps,
                  refused: list[str]) -> int:
    """The held-out people: their photos into ``people/images/`` and their ``PedMasks`` (instance ids, 0
    background) into ``people/masks/<stem>_mask.png``, each checked like a negative (a refused photo or
    mask leaves its pair out, named in ``refused``); a photo whose mask is missing is a ``ValueError``."""
    try:
        images, masks_folder = folder_inside(people, Path("images")), folder_inside(people, Path("masks"))
    except Refused as why:
        raise ValueError(f"--masks {people}: {why}") from None
    masks = {info.filename.rsplit("/", 1)[-1]: info for info in archive.infolist()
             if not info.is_dir() and PEOPLE_MASKS in info.filename.replace("\\", "/")}
    count = 0
    for member in members:
        stem = member.filename.replace("\\", "/").rsplit("/", 1)[-1].rsplit(".", 1)[0]
        mask = masks.get(f"{stem}_mask.png")
        if mask is None:
            raise ValueError(f"{path}: no {PEOPLE_MASKS}/{stem}_mask.png for {member.filename}")
        try:
            _unpack_photo(archive, path, mask, masks_folder, set(), caps)
            _unpack_photo(archive, path, member, images, set(), caps)
        except Refused as why:
            refused.append(f"{path.name}/{member.filename} (held-out person): {why}")
            continue
        count += 1
    return count


def unpack_negatives(out: Path, pennfudan: Path | None = None, camvid: Path | None = None,
                     people: Path | None = None, *, max_member_bytes: int = MAX_MEMBER_BYTES,
                     max_total_bytes: int = MAX_TOTAL_BYTES) -> NegativesSummary:
    """Photos only from the official archives into ``out/pennfudan/`` and ``out/camvid/``.

    ``pennfudan`` is ``PennFudanPed.zip`` (photos in ``PennFudanPed/PNGImages/``; ``PedMasks/``
    and ``Annotation/`` stay inside), ``camvid`` is ``701_StillsRaw_full.zip`` (photos in
    ``701_StillsRaw_full/``; label folders stay inside). Members are streamed one at a time. A
    photo already there with the same bytes is kept; a different file of that name is never
    overwritten: the photo gets the archive's name as a prefix. Running it twice writes nothing.

    A member that is a symbolic link or no regular file, encrypted, over ``max_member_bytes`` (or
    past ``max_total_bytes`` in all), corrupt, or not an image within the pixel budget is refused
    and named in ``summary["refused"]`` (see :mod:`mirage_gsd.benchmark.datasets.checked`); the others are unpacked.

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
    held = 0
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
            if key == "pennfudan" and people is not None:
                names = _held_out_people(members)
                held = unpack_people(archive, given[key], [m for m in members if m.filename in names], people, caps,
                                     refused)
                members = [m for m in members if m.filename not in names]
            for member in members:
                try:
                    taken = _unpack_photo(archive, given[key], member, folder, claimed, caps)
                except Refused as why:
                    refused.append(f"{given[key].name}/{member.filename}: {why}")
                    continue
                written, kept = (written + 1, kept) if taken else (written, kept + 1)
                counts[key] += 1
    summary = NegativesSummary(out=str(out), pennfudan=counts["pennfudan"], camvid=counts["camvid"],
                               written=written, kept=kept, refused=refused)
    if people is not None:
        summary["people"], summary["people_out"] = held, str(people)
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
