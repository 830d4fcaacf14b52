"""The demo's figures in the docs are its committed console output's (docs/demo_output.txt): the
README's table block is that output's, and every figure the README's lines about it and
docs/world.md's explanation quote is printed there or computed from what is printed there (ratios
to the flat answer, the share of the teacher's distance closed)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
WORLD = REPO / "docs" / "world.md"
DEMO_OUTPUT = REPO / "docs" / "demo_output.txt"
# the README's block and the paragraph after it: from the block's opening marker to the next heading
BLOCK_BEGIN, BLOCK_END, NEXT_HEADING = "<!-- demo table: begin", "<!-- demo table: end -->", "\n## "
# docs/world.md's explanation: from the sentence that introduces the demo to its picture
SECTION_START, SECTION_END = "`make demo` renders", "![Mirage World test examples"
# decimals (``8.02``, ``-59.3%``, ``6.5x``) and whole percentages (``-57%``; not the ``1%/99%`` clamp)
NUMBER = re.compile(r"(?<![\w.\-+/])[+-]?(?:\d+\.\d+(?:%|x)?(?![\w.])|\d+%(?!/))")
CLOSED = "closed {closed}% of the teacher's distance to a flat answer (CCS: {closed_ccs}%)"


def _readme_parts(readme: str) -> tuple[list[str], str]:
    """The README's demo block (its lines) and the prose after it, up to the next heading."""
    begin = readme.index(BLOCK_BEGIN)
    end = readme.index(BLOCK_END, begin)
    block = readme[begin:end].split("```")[1].strip("\n").splitlines()
    after = readme[end + len(BLOCK_END):]
    return block, after[:after.find(NEXT_HEADING)] if NEXT_HEADING in after else after


def _world_section(page: str) -> str:
    return page[page.index(SECTION_START):page.index(SECTION_END)]


def _paragraphs(text: str) -> list[str]:
    """Paragraphs outside fenced blocks."""
    outside = text.split("```")[::2]
    return [p for part in outside for p in part.split("\n\n") if p.strip()]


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
    block, _ = _readme_parts(README.read_text())
    lines = output.splitlines()
    assert len(block) >= 3, "the README's demo table is not in docs/demo_output.txt"
    assert block[0] in lines, "the README's demo table is not in docs/demo_output.txt"
    start = lines.index(block[0])
    assert lines[start:start + len(block)] == block


def _closed(output: str) -> dict[str, int]:
    """The share of the teacher's distance to the flat answer the student closed, DCS and CCS."""
    labels = ("ground truth, ROI = plane", "teacher", "student")
    plane, teacher, student = (_value(output, label) for label in labels)
    plane_ccs, teacher_ccs, student_ccs = (_value(output, label, 1) for label in labels)
    return {"closed": round(100 * (teacher - student) / (teacher - plane)),
            "closed_ccs": round(100 * (teacher_ccs - student_ccs) / (teacher_ccs - plane_ccs)),
            "teacher_x": f"{teacher / plane:.1f}x", "student_x": f"{student / plane:.1f}x"}


def _check_figures(prose: list[str], output: str, least: int, where: str) -> None:
    closed = _closed(output)
    derived = {closed["teacher_x"], closed["student_x"], f"{closed['closed']}%", f"{closed['closed_ccs']}%"}
    printed = set(NUMBER.findall(output)) | {n.lstrip("+") for n in NUMBER.findall(output)}
    quoted = [n for paragraph in prose for n in NUMBER.findall(paragraph)]
    assert len(quoted) >= least  # the prose does quote the table
    unknown = [n for n in quoted if n not in printed and n not in derived]
    assert not unknown, f"{where}: figures not in docs/demo_output.txt nor derived from it: {unknown}"
    assert CLOSED.format(**closed) in " ".join(" ".join(prose).split())


def test_every_figure_of_the_readme_lines_about_the_block_is_the_demo_outputs(output):
    _, after = _readme_parts(README.read_text())
    _check_figures(_paragraphs(after), output, 8, "README")


def test_every_figure_of_the_world_page_explanation_is_the_demo_outputs(output):
    _check_figures(_paragraphs(_world_section(WORLD.read_text())), output, 20, "docs/world.md")


@pytest.mark.parametrize("path", [README, WORLD], ids=["README", "world"])
def test_the_check_catches_a_figure_the_output_does_not_hold(output, path):
    """A student DCS the output does not print (the README's prose once had one) fails the check."""
    text = path.read_text()
    student = f"{_value(output, 'student'):.2f}"
    prose = _paragraphs(_readme_parts(text)[1] if path == README else _world_section(text))
    assert any(student in p for p in prose)
    broken = [p.replace(student, "98.76") for p in prose]
    with pytest.raises(AssertionError, match="98.76"):
        _check_figures(broken, output, 1, path.name)
