"""The README's quickstart quotes the demo's committed console output (docs/demo_output.txt): its
table block is that output's, and every figure its prose gives is printed there or computed from
what is printed there (ratios to the flat answer, the share of the teacher's distance closed)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DEMO_OUTPUT = REPO / "docs" / "demo_output.txt"
# the quickstart's prose about the demo: from the sentence that introduces the table to the picture
SECTION_START, SECTION_END = "`make demo` renders", "![Mirage World test examples"
# a paragraph about another run (ATen's portable kernels), whose figures that run printed
OTHER_RUNS = ("**How much the numbers move across CPUs.**",)
# decimals (``8.02``, ``-59.3%``, ``6.5x``) and whole percentages (``-57%``; not the ``1%/99%`` clamp)
NUMBER = re.compile(r"(?<![\w.\-+/])[+-]?(?:\d+\.\d+(?:%|x)?(?![\w.])|\d+%(?!/))")


def _section(text: str) -> str:
    return text[text.index(SECTION_START):text.index(SECTION_END)]


def _block(section: str) -> list[str]:
    """The fenced block of the section."""
    return section.split("```", 2)[1].strip("\n").splitlines()


def _prose(section: str) -> list[str]:
    """The section's paragraphs outside the block, without those about other runs."""
    before, _, after = section.split("```", 2)
    paragraphs = [p for part in (before, after) for p in part.split("\n\n") if p.strip()]
    return [p for p in paragraphs if not p.lstrip().startswith(OTHER_RUNS)]


def _value(output: str, label: str, column: int = 0) -> float:
    """The ``column``-th number (intervals skipped) of the output line starting with ``label``."""
    for line in output.splitlines():
        if line.startswith(label):
            rest = re.sub(r"\[[^\]]*\]", "", line[len(label):])
            return float(re.findall(r"[+-]?\d+\.\d+", rest)[column])
    raise AssertionError(f"docs/demo_output.txt has no line starting with {label!r}")


@pytest.fixture(scope="module")
def output() -> str:
    return DEMO_OUTPUT.read_text()


def test_the_readme_block_is_the_committed_demo_output(output):
    block = _block(_section(README.read_text()))
    lines = output.splitlines()
    assert block[0] in lines, "the README's demo table is not in docs/demo_output.txt"
    start = lines.index(block[0])
    assert lines[start:start + len(block)] == block


def _check_prose(readme: str, output: str) -> None:
    plane, teacher, student = (_value(output, label) for label in ("ground truth, ROI = plane", "teacher", "student"))
    plane_ccs, teacher_ccs, student_ccs = (_value(output, label, 1) for label in
                                           ("ground truth, ROI = plane", "teacher", "student"))
    closed = round(100 * (teacher - student) / (teacher - plane))
    closed_ccs = round(100 * (teacher_ccs - student_ccs) / (teacher_ccs - plane_ccs))
    derived = {f"{teacher / plane:.1f}x", f"{student / plane:.1f}x", f"{closed}%", f"{closed_ccs}%"}
    printed = set(NUMBER.findall(output)) | {n.lstrip("+") for n in NUMBER.findall(output)}
    prose = _prose(_section(readme))
    quoted = [n for paragraph in prose for n in NUMBER.findall(paragraph)]
    assert len(quoted) >= 20  # the prose does quote the table
    unknown = [n for n in quoted if n not in printed and n not in derived]
    assert not unknown, f"README quickstart figures not in docs/demo_output.txt nor derived from it: {unknown}"
    text = " ".join(" ".join(prose).split())
    assert f"closed {closed}% of the teacher's distance to a flat answer (CCS: {closed_ccs}%)" in text


def test_every_figure_of_the_quickstart_prose_is_the_demo_outputs(output):
    _check_prose(README.read_text(), output)


def test_the_check_catches_a_figure_the_output_does_not_hold(output):
    """The README's earlier prose (a student DCS the output does not print) fails the check."""
    readme = README.read_text()
    student = f"{_value(output, 'student'):.2f}"
    assert f"student DCS {student}" in readme
    with pytest.raises(AssertionError, match="98.76"):
        _check_prose(readme.replace(f"student DCS {student}", "student DCS 98.76", 1), output)
