"""The benchmark's data onto disk, offline: a folder laid out like the hub snapshot stands in for
the hub, a stand-in ``snapshot_download`` for the network, tiny zips for the official archives."""

from __future__ import annotations

import json
import os
import shutil
import stat
import zipfile
from pathlib import Path

import cv2
import huggingface_hub
import numpy as np
import pytest
import requests
from huggingface_hub.errors import LocalEntryNotFoundError

from mirage_gsd.benchmark.datasets import MIRAGE_PATTERNS, RECORD_NAME, describe, fetch_3d_mirage, unpack_negatives

SCENE_FILES = ["0001.jpg", "0001.json", "0002.png", "0002.json", "0003.jpeg", "0003.json"]


def _png(seed: int, size: tuple[int, int] = (6, 4)) -> bytes:
    pixels = np.random.default_rng(seed).integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
    ok, encoded = cv2.imencode(".png", pixels)
    assert ok
    return encoded.tobytes()


def _labelme(image_name: str) -> str:
    shape = {"label": "illu", "points": [[1, 1], [4, 1], [4, 3]], "shape_type": "polygon"}
    return json.dumps({"shapes": [shape], "imagePath": image_name, "imageWidth": 6, "imageHeight": 4})


def _files(root: Path) -> set[str]:
    """Every file under ``root`` (relative POSIX paths), hidden ones included."""
    return {path.relative_to(root).as_posix() for path in root.rglob("*") if path.is_file()}


@pytest.fixture
def hub_copy(tmp_path: Path) -> Path:
    """A folder laid out like the hub snapshot: three scenes and files the patterns leave out."""
    root = tmp_path / "hub"
    root.mkdir()
    for index, name in enumerate(SCENE_FILES):
        if name.endswith(".json"):
            image = next(n for n in SCENE_FILES if n.startswith(name[:4]) and not n.endswith(".json"))
            (root / name).write_text(_labelme(image), encoding="utf-8")
        else:
            (root / name).write_bytes(_png(index))
    (root / "README.md").write_text("# 3D-Mirage\n", encoding="utf-8")
    (root / ".gitattributes").write_text("*.jpg filter=lfs\n", encoding="utf-8")
    (root / "extra.png").write_bytes(_png(99))
    return root


@pytest.fixture
def no_hub(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fail the test if anything asks the hub."""
    def refuse(*args, **kwargs):
        pytest.fail(f"snapshot_download was called ({kwargs.get('repo_id', args)})")
    monkeypatch.setattr(huggingface_hub, "snapshot_download", refuse)


def fake_hub(hub: Path, calls: list[dict]):
    """A ``snapshot_download`` that serves ``hub`` as the hub would: matching files, kept if there."""
    def snapshot_download(**kwargs) -> str:
        calls.append(kwargs)
        local_dir = Path(kwargs["local_dir"])
        for name in SCENE_FILES:
            if not (local_dir / name).exists():
                shutil.copyfile(hub / name, local_dir / name)
        (local_dir / ".cache" / "huggingface").mkdir(parents=True, exist_ok=True)
        return str(local_dir)
    return snapshot_download


# --- 3D-Mirage -----------------------------------------------------------------------------------


def test_source_copies_exactly_the_pattern_files(hub_copy: Path, tmp_path: Path, no_hub) -> None:
    out = tmp_path / "mirage"
    summary = fetch_3d_mirage(out, source=hub_copy)
    assert _files(out) == set(SCENE_FILES) | {RECORD_NAME}
    for name in SCENE_FILES:
        assert (out / name).read_bytes() == (hub_copy / name).read_bytes()
    assert summary == {"out": str(out), "scenes": 3, "images": 3, "annotations": 3, "copied": 6, "kept": 0,
                       "refused": [], "expected": None, "partial": False}
    record = json.loads((out / RECORD_NAME).read_text(encoding="utf-8"))
    assert record["names"] == sorted(SCENE_FILES)
    assert record["files"] == 6
    assert record["repo_id"] == "hdnndh/3D-Mirage"
    assert describe(summary) == f"3D-Mirage: 3 scenes (3 images, 3 annotations) in {out}; 6 file(s) copied, 0 kept"


def test_second_run_from_source_copies_nothing(hub_copy: Path, tmp_path: Path, no_hub) -> None:
    out = tmp_path / "mirage"
    fetch_3d_mirage(out, source=hub_copy)
    stamps = {name: (out / name).stat().st_mtime_ns for name in SCENE_FILES}
    again = fetch_3d_mirage(out, source=hub_copy)
    assert (again["copied"], again["kept"], again["scenes"]) == (0, 6, 3)
    assert {name: (out / name).stat().st_mtime_ns for name in SCENE_FILES} == stamps


def test_partial_copy_is_completed_from_source(hub_copy: Path, tmp_path: Path, no_hub) -> None:
    out = tmp_path / "mirage"
    fetch_3d_mirage(out, source=hub_copy)
    (out / "0001.jpg").unlink()
    (out / "0002.json").unlink()
    (out / "0003.jpeg").write_bytes(b"trunc")  # an interrupted copy: a different size is copied again
    wrapped = []
    summary = fetch_3d_mirage(out, source=hub_copy, progress=lambda items: wrapped.extend(items) or items)
    assert (summary["copied"], summary["kept"]) == (3, 3)
    assert sorted(wrapped) == ["0001.jpg", "0002.json", "0003.jpeg"]
    for name in SCENE_FILES:
        assert (out / name).read_bytes() == (hub_copy / name).read_bytes()


def test_unpaired_source_is_refused_before_copying(hub_copy: Path, tmp_path: Path, no_hub) -> None:
    (hub_copy / "0004.json").write_text(_labelme("0004.jpg"), encoding="utf-8")
    out = tmp_path / "mirage"
    with pytest.raises(ValueError) as caught:
        fetch_3d_mirage(out, source=hub_copy)
    message = str(caught.value)
    assert message.startswith(f"{hub_copy}: 1 file(s) without their partner (0004.json)")
    assert "\n" not in message
    assert not out.exists()


def test_complete_copy_with_record_makes_no_hub_call(hub_copy: Path, tmp_path: Path, no_hub) -> None:
    out = tmp_path / "mirage"
    fetch_3d_mirage(out, source=hub_copy)
    recorded = (out / RECORD_NAME).stat().st_mtime_ns
    summary = fetch_3d_mirage(out)  # no source: must trust the recorded copy, not ask the hub
    assert (summary["scenes"], summary["copied"], summary["kept"]) == (3, 0, 6)
    assert (out / RECORD_NAME).stat().st_mtime_ns == recorded  # nothing written: the copy may be read-only


def test_paired_copy_without_record_makes_no_hub_call_and_gets_one(hub_copy: Path, tmp_path: Path, no_hub) -> None:
    out = tmp_path / "mirage"
    out.mkdir()
    for name in SCENE_FILES:
        shutil.copyfile(hub_copy / name, out / name)  # e.g. unpacked by hand from another machine
    summary = fetch_3d_mirage(out)
    assert (summary["scenes"], summary["copied"], summary["kept"]) == (3, 0, 6)
    assert json.loads((out / RECORD_NAME).read_text(encoding="utf-8"))["names"] == sorted(SCENE_FILES)


def test_copy_that_lost_a_recorded_scene_is_fetched_again(hub_copy: Path, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "mirage"
    fetch_3d_mirage(out, source=hub_copy)
    (out / "0003.jpeg").unlink()
    (out / "0003.json").unlink()  # still json/image pairs, but no longer what the record lists
    calls: list[dict] = []
    monkeypatch.setattr(huggingface_hub, "snapshot_download", fake_hub(hub_copy, calls))
    summary = fetch_3d_mirage(out)
    assert len(calls) == 1
    assert (summary["scenes"], summary["copied"], summary["kept"]) == (3, 2, 4)


def test_hub_download_resumes_a_partial_copy(hub_copy: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "mirage"
    out.mkdir()
    shutil.copyfile(hub_copy / "0001.jpg", out / "0001.jpg")  # an earlier run stopped after one file
    calls: list[dict] = []
    monkeypatch.setattr(huggingface_hub, "snapshot_download", fake_hub(hub_copy, calls))
    summary = fetch_3d_mirage(out, revision="abc123")
    assert calls == [{"repo_id": "hdnndh/3D-Mirage", "repo_type": "dataset", "allow_patterns": list(MIRAGE_PATTERNS),
                      "local_dir": out, "revision": "abc123"}]
    assert (summary["copied"], summary["kept"], summary["scenes"]) == (5, 1, 3)
    assert _files(out) - {RECORD_NAME} == set(SCENE_FILES)  # the hub's .cache folder holds no file here
    assert json.loads((out / RECORD_NAME).read_text(encoding="utf-8"))["revision"] == "abc123"


@pytest.mark.parametrize("error", [
    LocalEntryNotFoundError("Cannot find the requested files in the disk cache\nand outgoing traffic is disabled"),
    requests.ConnectionError("Max retries exceeded with url: /api/datasets/hdnndh/3D-Mirage"),
    OSError("[Errno -3] Temporary failure in name resolution"),
], ids=["local-entry-not-found", "connection-error", "os-error"])
def test_unreachable_hub_is_one_line_error_that_keeps_partial_files(
        hub_copy: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, error: Exception) -> None:
    out = tmp_path / "mirage"

    def offline(**kwargs):
        shutil.copyfile(hub_copy / "0001.jpg", Path(kwargs["local_dir"]) / "0001.jpg")  # got one file, then lost it
        raise error

    monkeypatch.setattr(huggingface_hub, "snapshot_download", offline)
    with pytest.raises(ValueError) as caught:
        fetch_3d_mirage(out)
    message = str(caught.value)
    assert "\n" not in message
    assert message.startswith(f"{out}: cannot reach the Hugging Face hub for dataset hdnndh/3D-Mirage "
                              f"({type(error).__name__}: ")
    assert message.endswith("download it on a machine with network (hf download hdnndh/3D-Mirage --repo-type dataset "
                            "--local-dir DIR) and pass --source DIR")
    assert (out / "0001.jpg").is_file()
    assert not (out / RECORD_NAME).exists()


# --- negatives -----------------------------------------------------------------------------------

PENNFUDAN_PHOTOS = ["FudanPed00001.png", "PennPed00001.png"]
CAMVID_PHOTOS = ["0001TP_006690.png", "Seq05VD_f00000.png"]


@pytest.fixture
def pennfudan_zip(tmp_path: Path) -> Path:
    """``PennFudanPed.zip`` as released: photos, masks, annotation text and a readme."""
    path = tmp_path / "PennFudanPed.zip"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("PennFudanPed/", "")
        archive.writestr("PennFudanPed/PNGImages/", "")
        for index, name in enumerate(PENNFUDAN_PHOTOS):
            stem = name[:-4]
            archive.writestr(f"PennFudanPed/PNGImages/{name}", _png(10 + index))
            archive.writestr(f"PennFudanPed/PedMasks/{stem}_mask.png", _png(20 + index))
            archive.writestr(f"PennFudanPed/Annotation/{stem}.txt", "Image filename : ...\n")
        archive.writestr("PennFudanPed/readme.txt", "Penn-Fudan Database for Pedestrian Detection\n")
        archive.writestr("__MACOSX/PennFudanPed/PNGImages/._FudanPed00001.png", b"\x00\x05\x16\x07")
    return path


@pytest.fixture
def camvid_zip(tmp_path: Path) -> Path:
    """``701_StillsRaw_full.zip`` with a label folder beside the stills."""
    path = tmp_path / "701_StillsRaw_full.zip"
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for index, name in enumerate(CAMVID_PHOTOS):
            archive.writestr(f"701_StillsRaw_full/{name}", _png(30 + index))
            archive.writestr(f"LabeledApproved_full/{name[:-4]}_L.png", _png(40 + index))
    return path


def _member_bytes(archive_path: Path, member: str) -> bytes:
    with zipfile.ZipFile(archive_path) as archive:
        return archive.read(member)


def test_only_photos_come_out_of_the_archives(pennfudan_zip: Path, camvid_zip: Path, tmp_path: Path) -> None:
    out = tmp_path / "negatives"
    summary = unpack_negatives(out, pennfudan=pennfudan_zip, camvid=camvid_zip)
    assert _files(out) == {f"pennfudan/{n}" for n in PENNFUDAN_PHOTOS} | {f"camvid/{n}" for n in CAMVID_PHOTOS}
    assert (out / "pennfudan" / "FudanPed00001.png").read_bytes() == _member_bytes(
        pennfudan_zip, "PennFudanPed/PNGImages/FudanPed00001.png")
    assert (out / "camvid" / "Seq05VD_f00000.png").read_bytes() == _member_bytes(
        camvid_zip, "701_StillsRaw_full/Seq05VD_f00000.png")
    assert summary == {"out": str(out), "pennfudan": 2, "camvid": 2, "written": 4, "kept": 0, "refused": []}
    assert describe(summary) == f"negatives: 2 Penn-Fudan and 2 CamVid photos in {out}; 4 written, 0 kept"


def test_second_unpack_writes_nothing(pennfudan_zip: Path, camvid_zip: Path, tmp_path: Path) -> None:
    out = tmp_path / "negatives"
    unpack_negatives(out, pennfudan=pennfudan_zip, camvid=camvid_zip)
    stamps = {name: (out / name).stat().st_mtime_ns for name in _files(out)}
    again = unpack_negatives(out, pennfudan=pennfudan_zip, camvid=camvid_zip)
    assert (again["written"], again["kept"], again["pennfudan"], again["camvid"]) == (0, 4, 2, 2)
    assert {name: (out / name).stat().st_mtime_ns for name in _files(out)} == stamps


def test_one_archive_is_enough(camvid_zip: Path, tmp_path: Path) -> None:
    out = tmp_path / "negatives"
    summary = unpack_negatives(out, camvid=camvid_zip)
    assert (summary["pennfudan"], summary["camvid"], summary["written"]) == (0, 2, 2)
    assert _files(out) == {f"camvid/{n}" for n in CAMVID_PHOTOS}


def test_a_different_file_of_the_same_name_is_never_overwritten(pennfudan_zip: Path, tmp_path: Path) -> None:
    out = tmp_path / "negatives"
    (out / "pennfudan").mkdir(parents=True)
    mine = out / "pennfudan" / "FudanPed00001.png"
    mine.write_bytes(_png(77))
    summary = unpack_negatives(out, pennfudan=pennfudan_zip)
    assert mine.read_bytes() == _png(77)
    assert (out / "pennfudan" / "PennFudanPed_FudanPed00001.png").read_bytes() == _member_bytes(
        pennfudan_zip, "PennFudanPed/PNGImages/FudanPed00001.png")
    assert (summary["written"], summary["kept"]) == (2, 0)
    assert unpack_negatives(out, pennfudan=pennfudan_zip)["written"] == 0  # the renamed copy is found again


def _not_a_zip(tmp_path: Path) -> Path:
    path = tmp_path / "PennFudanPed.zip"
    path.write_text("<html>404 Not Found</html>", encoding="utf-8")
    return path


def _masks_only(tmp_path: Path) -> Path:
    path = tmp_path / "PennFudanPed.zip"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("PennFudanPed/PedMasks/FudanPed00001_mask.png", _png(1))
    return path


@pytest.mark.parametrize(("make", "problem"), [
    (lambda tmp: tmp / "missing" / "PennFudanPed.zip", "no such file"),
    (_not_a_zip, "not a zip archive"),
    (_masks_only, "no image under PennFudanPed/PNGImages/ inside"),
], ids=["missing", "not-a-zip", "no-photo-folder"])
def test_bad_archive_is_a_value_error_naming_it(make, problem: str, camvid_zip: Path, tmp_path: Path) -> None:
    archive = make(tmp_path)
    out = tmp_path / "negatives"
    with pytest.raises(ValueError) as caught:
        unpack_negatives(out, pennfudan=archive, camvid=camvid_zip)
    message = str(caught.value)
    assert message.startswith(f"{archive}: {problem}")
    assert "\n" not in message
    assert message.endswith("expected the Penn-Fudan archive PennFudanPed.zip with PennFudanPed/PNGImages/*.png")
    assert not out.exists()  # every archive is checked before anything is written


def test_no_archive_is_a_value_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"no negatives archive given; pass pennfudan=PennFudanPed.zip and/or "
                                         r"camvid=701_StillsRaw_full.zip$"):
        unpack_negatives(tmp_path / "negatives")


@pytest.mark.parametrize("second_seed", [2, 1], ids=["different-bytes", "same-bytes"])
def test_two_photos_of_one_name_in_an_archive_both_come_out(second_seed: int, tmp_path: Path) -> None:
    path = tmp_path / "701_StillsRaw_full.zip"
    with zipfile.ZipFile(path, "w") as archive:  # a re-zipped copy that holds the stills folder twice
        archive.writestr("701_StillsRaw_full/0001TP_006690.png", _png(1))
        archive.writestr("copy/701_StillsRaw_full/0001TP_006690.png", _png(second_seed))
    out = tmp_path / "negatives"
    summary = unpack_negatives(out, camvid=path)
    assert (out / "camvid" / "0001TP_006690.png").read_bytes() == _png(1)  # members go in sorted order
    assert (out / "camvid" / "701_StillsRaw_full_0001TP_006690.png").read_bytes() == _png(second_seed)
    assert (summary["camvid"], summary["written"]) == (2, 2)
    assert unpack_negatives(out, camvid=path)["written"] == 0


# --- a stranger's archive or folder ----------------------------------------------------------------


@pytest.fixture
def count_writes(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Every byte the package writes to a file, counted as it is written (one entry per write)."""
    import builtins

    from mirage_gsd.benchmark.datasets import checked  # every write of the package goes through it

    written: list[int] = []

    class Counting:
        def __init__(self, handle):
            self.handle = handle

        def write(self, data):
            written.append(len(data))
            return self.handle.write(data)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return self.handle.__exit__(*exc)

    def counting_open(path, mode="r", *args, **kwargs):
        handle = builtins.open(path, mode, *args, **kwargs)  # noqa: SIM115 - this is open(): the caller closes it
        return Counting(handle) if "w" in mode else handle

    monkeypatch.setattr(checked, "open", counting_open, raising=False)
    return written


def _tree(root: Path, leave_out: Path) -> set[str]:
    """Every entry under ``root`` outside ``leave_out``, links included."""
    return {p.relative_to(root).as_posix() for p in root.rglob("*") if leave_out not in (p, *p.parents)}


GIB = 1 << 30


@pytest.fixture(scope="module")
def zeros_2gib() -> tuple[bytes, int]:
    from _bad_files import zero_stream

    return zero_stream(2 * GIB)  # ~2 MB of deflate data


@pytest.mark.parametrize(("member_cap", "reason"), [(None, "2.0 GiB, over the cap of 256.0 MiB per file"),
                                                (4 * GIB, "not an image")], ids=["default-cap", "raised-cap"])
def test_a_zip_bomb_writes_nothing_and_is_named(zeros_2gib, member_cap, reason, tmp_path: Path, count_writes) -> None:
    import tracemalloc

    from _bad_files import REGULAR, deflated, raw_zip

    data, crc = zeros_2gib
    archive = raw_zip(tmp_path / "PennFudanPed.zip", [
        ("PennFudanPed/PNGImages/FudanPed00001.png", *deflated(_png(1)), REGULAR),
        ("PennFudanPed/PNGImages/FudanPed00002.png", data, crc, 2 * GIB, REGULAR),
    ])
    assert archive.stat().st_size < 4 << 20
    out = tmp_path / "negatives"
    caps = {} if member_cap is None else {"max_member_bytes": member_cap}
    tracemalloc.start()
    try:
        summary = unpack_negatives(out, pennfudan=archive, **caps)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert _files(out) == {"pennfudan/FudanPed00001.png"}
    [refused] = summary["refused"]
    assert refused.startswith(f"PennFudanPed.zip/PennFudanPed/PNGImages/FudanPed00002.png: {reason}"), refused
    assert (summary["pennfudan"], summary["written"]) == (1, 1)
    assert sum(count_writes) == len(_png(1))  # the good photo, not a byte of the bomb
    assert peak < 16 << 20, peak  # the first 4 MB of the member are read to find its header, no more
    assert _tree(tmp_path, out) == {"PennFudanPed.zip"}


def test_a_member_that_lies_about_its_size_is_cut_off(tmp_path: Path, count_writes) -> None:
    from _bad_files import REGULAR, deflated, raw_zip

    honest = _png(3) + bytes(32 << 20)  # a photo and 32 MB of zeros behind it
    data, crc, size = deflated(honest)
    archive = raw_zip(tmp_path / "701_StillsRaw_full.zip", [
        ("701_StillsRaw_full/0001TP_006690.png", *deflated(_png(1)), REGULAR),
        ("701_StillsRaw_full/0001TP_006720.png", data, crc, 64 << 10, REGULAR),  # says 64 KB
    ])
    out = tmp_path / "negatives"
    summary = unpack_negatives(out, camvid=archive)
    assert _files(out) == {"camvid/0001TP_006690.png"}
    [refused] = summary["refused"]
    assert refused.startswith("701_StillsRaw_full.zip/701_StillsRaw_full/0001TP_006720.png: corrupt"), refused
    assert sum(count_writes) <= len(_png(1)) + (64 << 10)


def test_links_and_members_that_are_no_image_are_refused_and_named(tmp_path: Path) -> None:
    from _bad_files import REGULAR, SYMLINK, deflated, raw_zip

    folder = "PennFudanPed/PNGImages"
    archive = raw_zip(tmp_path / "PennFudanPed.zip", [
        (f"{folder}/FudanPed00001.png", *deflated(_png(1)), REGULAR),
        (f"{folder}/FudanPed00002.png", *deflated(b"/etc/passwd"), SYMLINK),
        (f"{folder}/FudanPed00003.png", *deflated(b"a text file named like a photo\n"), REGULAR),
        (f"{folder}/FudanPed00004.png", *deflated(_png(4)[:-20]), REGULAR),  # cut short
        (f"{folder}/FudanPed00005.png", *deflated(b"\x89PNG\r\n\x1a\n" + bytes(100)), REGULAR),
        (f"{folder}/FudanPed00006.png", *deflated(_png(6)), stat.S_IFIFO | 0o644),
    ])
    out = tmp_path / "negatives"
    summary = unpack_negatives(out, pennfudan=archive)
    assert _files(out) == {"pennfudan/FudanPed00001.png"}
    assert not any(p.is_symlink() for p in out.rglob("*"))
    reasons = dict(line.rsplit("/", 1)[1].split(": ", 1) for line in summary["refused"])
    assert reasons["FudanPed00002.png"].startswith("a symbolic link, not followed")
    assert reasons["FudanPed00003.png"].startswith("not an image")
    assert reasons["FudanPed00004.png"].startswith("truncated PNG")
    assert reasons["FudanPed00005.png"].startswith("not an image")  # a PNG signature and no header
    assert reasons["FudanPed00006.png"].startswith("not a regular file")
    assert (summary["pennfudan"], summary["written"], len(summary["refused"])) == (1, 1, 5)
    main, refusals = describe(summary).split("\n")
    assert main == f"negatives: 1 Penn-Fudan and 0 CamVid photos in {out}; 1 written, 0 kept"
    assert refusals.startswith("refused 5: PennFudanPed.zip/PennFudanPed/PNGImages/FudanPed00002.png: a symbolic link")
    assert refusals.count("PennFudanPed.zip/") == 3
    assert refusals.endswith("; and 2 more")
    assert _tree(tmp_path, out) == {"PennFudanPed.zip"}


def test_a_link_in_out_is_never_written_through(camvid_zip: Path, tmp_path: Path) -> None:
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    out = tmp_path / "negatives"
    out.mkdir()
    (out / "camvid").symlink_to(elsewhere)
    with pytest.raises(ValueError, match=r"negatives/camvid is a symbolic link: nothing is written through one"):
        unpack_negatives(out, camvid=camvid_zip)
    assert not any(elsewhere.iterdir())


def test_the_total_cap_refuses_what_would_pass_it(pennfudan_zip: Path, tmp_path: Path) -> None:
    out = tmp_path / "negatives"
    summary = unpack_negatives(out, pennfudan=pennfudan_zip, max_total_bytes=len(_png(10)) + 10)
    assert _files(out) == {"pennfudan/FudanPed00001.png"}
    [refused] = summary["refused"]
    assert "PennPed00001.png" in refused
    assert "past its total cap" in refused


def test_a_stream_longer_than_its_size_is_cut_off(tmp_path: Path) -> None:
    import io

    from mirage_gsd.benchmark.datasets.checked import Caps, Refused, write_checked

    growing = io.BytesIO(_png(1) + bytes(1 << 20))  # a file that grew after it was measured
    target = tmp_path / "photo.png"
    with pytest.raises(Refused, match=f"streams more than the {len(_png(1))} bytes its header allows"):
        write_checked(growing.read, len(_png(1)), target, Caps(), image=True)
    assert list(tmp_path.iterdir()) == []  # no partial file left behind


def test_source_links_and_files_that_are_no_image_are_refused_with_their_scene(hub_copy: Path, tmp_path: Path,
                                                                              no_hub) -> None:
    secret = tmp_path / "secret.txt"
    secret.write_text("root:x:0:0:root:/root:/bin/bash\n")
    (hub_copy / "0004.jpg").symlink_to(secret)
    (hub_copy / "0004.json").write_text(_labelme("0004.jpg"), encoding="utf-8")
    (hub_copy / "0005.png").write_text("a text file named like a photo\n")
    (hub_copy / "0005.json").write_text(_labelme("0005.png"), encoding="utf-8")
    os.mkfifo(hub_copy / "0006.jpg")  # reading it would block for ever
    (hub_copy / "0006.json").write_text(_labelme("0006.jpg"), encoding="utf-8")
    linked = tmp_path / "linked"
    linked.mkdir()
    (linked / "0007.png").write_bytes(_png(7))
    (linked / "0007.json").write_text(_labelme("0007.png"), encoding="utf-8")
    (hub_copy / "8").symlink_to(linked)  # a folder whose files the patterns would select
    out = tmp_path / "mirage"
    before = _tree(tmp_path, out)
    summary = fetch_3d_mirage(out, source=hub_copy)
    assert _files(out) == set(SCENE_FILES) | {RECORD_NAME}
    assert not any(p.is_symlink() for p in out.rglob("*"))
    assert _tree(tmp_path, out) == before  # nothing written outside out, the linked folder untouched
    assert (summary["scenes"], summary["copied"]) == (3, 6)
    reasons = dict(line.split(": ", 1) for line in summary["refused"])
    assert reasons.pop("0005.png").startswith("not an image")
    assert reasons == {"0004.jpg": "a symbolic link, not followed", "0004.json": "its partner was refused",
                       "0005.json": "its partner was refused", "0006.jpg": "not a regular file",
                       "0006.json": "its partner was refused", "8": "a symbolic link to a folder, not followed"}
    assert describe(summary).split("\n")[1].startswith("refused 7: 0004.jpg: a symbolic link, not followed; ")
def test_a_short_copy_is_not_complete_without_allow_partial(hub_copy: Path, tmp_path: Path, monkeypatch, capsys) -> None:
    """The CLI knows the release's size: a 3-scene --source is copied (a later run completes it) but
    not recorded complete, and the one-line error says found vs expected; --allow-partial records it."""
    from mirage_gsd.cli import main

    out = tmp_path / "mirage"
    with pytest.raises(SystemExit) as stop:
        main(["data", "3d-mirage", "--out", str(out), "--source", str(hub_copy)])
    assert stop.value.code == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1
    assert "3 of the release's 468 scenes" in errors[0]
    assert "--allow-partial" in errors[0]
    assert not (out / RECORD_NAME).exists()
    assert (out / SCENE_FILES[0]).is_file()
    asked = []
    monkeypatch.setattr(huggingface_hub, "snapshot_download", lambda **kwargs: asked.append(kwargs) or str(out))
    with pytest.raises(SystemExit) as stop:  # nor is the short copy reused as complete by a plain rerun: it asks the hub
        main(["data", "3d-mirage", "--out", str(out)])
    assert stop.value.code == 2
    assert len(asked) == 1
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:
        main(["data", "3d-mirage", "--out", str(out), "--source", str(hub_copy), "--allow-partial"])
    assert stop.value.code == 0
    assert "3 of 468 scenes (a partial copy" in capsys.readouterr().out
    assert json.loads((out / RECORD_NAME).read_text(encoding="utf-8"))["partial"] is True
    with pytest.raises(SystemExit) as stop:  # recorded: used as it is, no hub call
        main(["data", "3d-mirage", "--out", str(out)])
    assert stop.value.code == 0
    assert len(asked) == 1
