"""One line for the command that fetched or unpacked the data, and a second naming what was refused."""

from __future__ import annotations

from mirage_gsd.benchmark.datasets.checked import refusal_line
from mirage_gsd.benchmark.datasets.mirage import MirageSummary
from mirage_gsd.benchmark.datasets.negatives import NegativesSummary


def describe(summary: MirageSummary | NegativesSummary) -> str:
    """One line saying what :func:`fetch_3d_mirage` or :func:`unpack_negatives` wrote, and a
    second naming a few refused files and counting the rest, when there are any."""
    if "scenes" in summary:
        expected = summary.get("expected")
        found = f"{summary['scenes']} of {expected}" if expected is not None else f"{summary['scenes']}"
        partial = " (a partial copy, marked complete by --allow-partial)" if summary.get("partial") else ""
        line = (f"3D-Mirage: {found} scenes{partial} ({summary['images']} images, "
                f"{summary['annotations']} annotations) in {summary['out']}; "
                f"{summary['copied']} file(s) copied, {summary['kept']} kept")
    else:
        line = (f"negatives: {summary['pennfudan']} Penn-Fudan and {summary['camvid']} CamVid photos in "
                f"{summary['out']}; {summary['written']} written, {summary['kept']} kept")
        if "people" in summary:
            line += f"; {summary['people']} held-out people with their masks in {summary['people_out']}"
    refused = summary.get("refused") or []
    return f"{line}\n{refusal_line(refused)}" if refused else line
