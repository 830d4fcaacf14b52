"""The docs stay true to the code they describe: every relative link and image of README.md and
docs/ reaches a file (and a heading) that exists; every ``python -m mirage_gsd`` command they quote is
registered, with flags its parser knows; every ``make`` target and every quoted path under
configs/, bench/, tests/, docs/, mirage_gsd/ or backbones/ exists; and docs/design.md's layer table
names exactly the packages under mirage_gsd/, row for row the layers of pyproject's contract.

Checked in-process against ``mirage_gsd.cli.main.build_parser()``, which imports no torch. The
flags after ``fit`` / ``validate`` / ``test`` / ``predict`` are not checked: jsonargparse builds those
parsers from the model, data and callback classes and the configs a command names (torch, Lightning
and seconds per command), and a dotted flag such as ``--model.loss.init_args.X`` depends on the
config's ``class_path``. Drafts under docs/_pending/ (notes the lead merges into a page) are
checked for commands and paths but not for links, which they write for the page they will join."""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from urllib.parse import unquote

import pytest

from mirage_gsd.cli.main import LIGHTNING_COMMANDS, build_parser

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DESIGN = REPO / "docs" / "design.md"
DRAFTS = REPO / "docs" / "_pending"
PAGES = [README, *sorted((REPO / "docs").rglob("*.md"))]
PUBLISHED = [page for page in PAGES if DRAFTS not in page.parents]
README_MAX_LINES = 250  # a front page: the manual lives in docs/

FENCE = re.compile(r"^ {0,3}(```|~~~)")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
# [text](target) and ![alt](target); the text may hold one level of brackets
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?([^()\s<>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
INLINE_CODE = re.compile(r"`([^`]+)`")
INVOCATION = re.compile(r"(?:^|[\s(/])python -m mirage_gsd(?=\s|$)(.*)")
COMMAND_END = re.compile(r"\s(?:;|&&|\|\||\||>|2>&1|2>)(?:\s|$)")
MAKE = re.compile(r"(?:^|[\s;&|(])make\s+([A-Za-z_][\w.-]*)")
MAKE_TARGET = re.compile(r"^([A-Za-z_][\w.-]*)\s*:(?!=)", re.M)
PATH = re.compile(r"(?<![\w./-])((?:configs|bench|tests|docs|mirage_gsd|backbones)/[\w./*-]*"
                  r"\.(?:py|yaml|yml|md|csv|png|txt|json|toml))(?![\w/])")


# --- reading a page ------------------------------------------------------------------------------


def split_fences(text: str) -> tuple[str, list[str]]:
    """The page outside fenced blocks (a fence's lines left empty, so paragraphs stay apart) and
    the blocks' contents."""
    prose, blocks, block = [], [], None
    for line in text.splitlines():
        if FENCE.match(line):
            if block is None:
                block = []
            else:
                blocks.append("\n".join(block))
                block = None
            prose.append("")
        elif block is not None:
            block.append(line)
        else:
            prose.append(line)
    return "\n".join(prose), blocks


def _paragraphs(prose: str) -> list[str]:
    return [p for p in re.split(r"\n\s*\n", prose) if p.strip()]


def slug(title: str) -> str:
    """GitHub's anchor for a heading: link text kept, lower case, punctuation but ``-`` and ``_``
    dropped, spaces to hyphens."""
    title = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", title)
    return re.sub(r"[^\w\- ]", "", title.strip().lower()).replace(" ", "-")


def anchors(text: str) -> set[str]:
    """Every heading's anchor; a repeated one gets ``-1``, ``-2``, ... as on GitHub."""
    found, seen = set(), {}
    for line in split_fences(text)[0].splitlines():
        heading = HEADING.match(line)
        if heading:
            base = slug(heading.group(2))
            count = seen.get(base, 0)
            seen[base] = count + 1
            found.add(base if count == 0 else f"{base}-{count}")
    return found


def broken_links(page: Path, text: str) -> tuple[int, list[str]]:
    """How many relative links the page has, and the ones whose file or heading is missing."""
    prose = "\n\n".join(INLINE_CODE.sub("", p) for p in _paragraphs(split_fences(text)[0]))
    checked, broken = 0, []
    for target in LINK.findall(prose):
        if re.match(r"[A-Za-z][\w+.-]*:|//", target):  # https:, mailto:
            continue
        checked += 1
        name, _, anchor = target.partition("#")
        if not name:
            if anchor not in anchors(text):
                broken.append(f"{target}: no heading with the anchor #{anchor} on this page")
            continue
        destination = (page.parent / unquote(name)).resolve()
        if not destination.exists():
            broken.append(f"{target}: no such file")
        elif anchor and destination.suffix == ".md" and anchor not in anchors(destination.read_text()):
            broken.append(f"{target}: no heading with the anchor #{anchor} in {destination.name}")
    return checked, broken


def code_texts(text: str) -> list[str]:
    """What the page writes as code: each fenced line (continuations joined, comments cut) and each
    inline span (whitespace collapsed: a span may wrap)."""
    prose, blocks = split_fences(text)
    code = []
    for block in blocks:
        for line in block.replace("\\\n", " ").splitlines():
            code.append(re.sub(r"(^|\s)#.*", "", line))
    for paragraph in _paragraphs(prose):
        code += [" ".join(span.split()) for span in INLINE_CODE.findall(paragraph)]
    return code


def invocations(code: str) -> list[list[str]]:
    """The words after each ``python -m mirage_gsd`` of a line of code, up to a shell separator;
    the brackets of optional parts dropped."""
    found = []
    for match in INVOCATION.finditer(code):
        rest = COMMAND_END.split(f" {match.group(1)} ")[0]
        found.append([word.strip("[]") for word in rest.split() if word.strip("[]")])
    return found


def command_tables(text: str) -> list[list[str]]:
    """The words of each code span in the first column of a table headed ``| command |``."""
    found, in_table = [], False
    for line in split_fences(text)[0].splitlines():
        cells = [cell.strip() for cell in re.split(r"(?<!\\)\|", line.strip())[1:-1]]
        if not cells:
            in_table = False
        elif cells[0] == "command":
            in_table = True
        elif in_table and not set(cells[0]) <= set("-: "):
            found += [[w.strip("[]") for w in span.split() if w.strip("[]")] for span in INLINE_CODE.findall(cells[0])]
    return found


# --- the command line ------------------------------------------------------------------------------


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _options(parser: argparse.ArgumentParser) -> dict[str, bool]:
    """Each ``--option`` of the parser and whether it takes a value."""
    return {o: action.nargs != 0 for action in parser._actions for o in action.option_strings if o.startswith("--")}


def _placeholder(word: str) -> bool:
    return word.startswith("<") or word == "..."


def command_problems(words: list[str], parser: argparse.ArgumentParser) -> list[str]:
    """What in ``python -m mirage_gsd WORDS`` the parser does not know: a top-level flag, the
    command (and a ``data`` source), a flag of a non-Lightning command."""
    problems, top = [], _options(parser)
    while words and words[0].startswith("--"):
        flag, equals, _ = words[0].partition("=")
        if flag == "--help":
            return problems
        if flag not in top:
            problems.append(f"{flag}: not a top-level flag")
        words = words[2:] if top.get(flag) and not equals else words[1:]
    if not words or _placeholder(words[0]):
        return problems
    command, words = words[0], words[1:]
    commands = _subcommands(parser)
    if command not in commands:
        return [*problems, f"{command}: not a command"]
    if command in LIGHTNING_COMMANDS:
        return problems  # LightningCLI's flags: see the module docstring
    sub = commands[command]
    sources = _subcommands(sub)
    if sources and words and not _placeholder(words[0]) and not words[0].startswith("-"):
        if words[0] not in sources:
            return [*problems, f"{command} {words[0]}: not a source of {command}"]
        sub, words = sources[words[0]], words[1:]
    known = _options(sub)
    problems += [f"{command} {w.split('=')[0]}: not an option of {command}"
                 for w in words if w.startswith("--") and w.split("=")[0] not in known]
    return problems


@pytest.fixture(scope="module")
def parser() -> argparse.ArgumentParser:
    return build_parser()


def _quoted_commands(text: str) -> list[list[str]]:
    return [words for code in code_texts(text) for words in invocations(code)] + command_tables(text)


# --- the layer table -------------------------------------------------------------------------------


def layer_rows(design: str) -> list[list[str]]:
    """The names in the first column of each row of the table under "Packages and layers"."""
    section = split_fences(design)[0].split("### Packages and layers", 1)[1]
    rows, started = [], False
    for line in section.splitlines():
        if line.strip().startswith("|"):
            started = True
            first = re.split(r"(?<!\\)\|", line.strip())[1]
            names = re.findall(r"`([\w.]+)`", first)
            if names:
                rows.append(names)
        elif started:
            break
    return rows


def contract_layers() -> list[set[str]]:
    """The ``layers`` of pyproject's layers contract, read as text (``tomllib`` is Python 3.11+)."""
    text = "\n".join(line.split("#")[0] for line in (REPO / "pyproject.toml").read_text().splitlines())
    (contract,) = [c for c in text.split("[[tool.importlinter.contracts]]") if re.search(r'type\s*=\s*"layers"', c)]
    layers = re.search(r"^layers\s*=\s*\[(.*?)\]", contract, re.M | re.S).group(1)
    return [{name.strip() for name in layer.split("|")} for layer in re.findall(r'"([^"]*)"', layers)]


def layer_texts(design: str) -> list[str]:
    """The whole text of each row of the table under "Packages and layers"."""
    section = split_fences(design)[0].split("### Packages and layers", 1)[1]
    lines = [line.strip() for line in section.splitlines()]
    start = next(i for i, line in enumerate(lines) if line.startswith("|"))
    table = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        table.append(line)
    return table[2:]  # after the header and its rule


def module_problems(texts: list[str], package_root: Path) -> list[str]:
    """What the table's rows say of the modules that differs from the package: a ``name.py`` no
    module of the package has, a sub-package a row leaves out (named ``name/``)."""
    modules = {f.name for f in package_root.rglob("*.py")}
    code = [re.sub(r"\btests/[\w/]+\.py", "", text) for text in texts]  # a test the row cites is no module
    problems = [f"{name}: named in the layer table, no such module under {package_root.name}/"
                for text in code for name in sorted(set(re.findall(r"(\w+\.py)\b", text)) - modules)]
    for text in texts:
        layers = re.findall(r"`([\w.]+)`", re.split(r"(?<!\\)\|", text)[1])
        for layer in layers:
            for init in sorted((package_root / layer).rglob("__init__.py")) if (package_root / layer).is_dir() else []:
                folder = init.parent
                if folder != package_root / layer and f"{folder.name}/" not in text:
                    problems.append(f"{folder.relative_to(package_root)}/: a sub-package the {layer!r} row leaves out")
    return problems


def layer_problems(rows: list[list[str]], package_root: Path, layers: list[set[str]]) -> list[str]:
    """How the table and the package differ: a name with no package or module, a package or module
    the table leaves out, rows that are not the contract's layers."""
    packages = {d.name for d in package_root.iterdir() if (d / "__init__.py").is_file()}
    modules = {f.stem for f in package_root.glob("*.py")} - {"__init__", "__main__"}
    named = {name for row in rows for name in row}
    problems = [f"{name}: in the table, not under {package_root.name}/" for name in sorted(named - packages - modules)]
    problems += [f"{name}: under {package_root.name}/, not in the table" for name in sorted((packages | modules) - named)]
    if [set(row) for row in rows] != layers:
        problems.append(f"the table's rows {rows} are not pyproject's layers {layers}")
    return problems


# --- the docs as they are --------------------------------------------------------------------------


def test_the_readme_is_a_front_page():
    assert len(README.read_text().splitlines()) <= README_MAX_LINES


@pytest.mark.parametrize("page", PUBLISHED, ids=[str(p.relative_to(REPO)) for p in PUBLISHED])
def test_every_relative_link_and_image_reaches_a_file_and_heading(page):
    _, broken = broken_links(page, page.read_text())
    assert not broken, f"{page.relative_to(REPO)}: {broken}"


def test_the_links_are_checked_at_all():
    assert sum(broken_links(page, page.read_text())[0] for page in PUBLISHED) >= 60
    assert {"the-demos-table-explained", "packages-and-layers"} <= anchors(
        (REPO / "docs" / "world.md").read_text()) | anchors(DESIGN.read_text())


def test_every_quoted_command_is_registered_with_flags_its_parser_knows(parser):
    quoted = {page: _quoted_commands(page.read_text()) for page in PAGES}
    problems = [f"{page.relative_to(REPO)}: python -m mirage_gsd {' '.join(words)}: {problem}"
                for page, commands in quoted.items() for words in commands
                for problem in command_problems(words, parser)]
    assert not problems, "\n".join(problems)
    checked = {words[0] for commands in quoted.values() for words in commands if words}
    # every command the parser registers is quoted somewhere, so each was checked at least once
    unquoted = set(_subcommands(parser)) - checked
    assert not unquoted, f"commands no page quotes: {sorted(unquoted)}"


def test_every_make_target_and_quoted_path_exists():
    targets = set(MAKE_TARGET.findall((REPO / "Makefile").read_text()))
    made, paths, missing = set(), set(), []
    for page in PAGES:
        text = page.read_text()
        made |= {target for code in code_texts(text) for target in MAKE.findall(code)}
        paths |= set(PATH.findall(text))
    missing += [f"make {target}" for target in sorted(made - targets)]
    missing += [path for path in sorted(paths) if not any(REPO.glob(path)) and not (REPO / path).exists()]
    assert not missing, missing
    assert {"demo", "test", "lint"} <= made
    assert len(paths) >= 50


def test_the_layer_table_names_every_package_and_the_contracts_layers():
    rows = layer_rows(DESIGN.read_text())
    assert len(rows) >= 8
    assert not layer_problems(rows, REPO / "mirage_gsd", contract_layers())


def test_the_layer_table_names_only_modules_that_exist_and_every_sub_package():
    texts = layer_texts(DESIGN.read_text())
    assert len(texts) == len(layer_rows(DESIGN.read_text()))
    assert not module_problems(texts, REPO / "mirage_gsd")


# --- the checks fail where they should -------------------------------------------------------------


def test_the_link_check_names_a_missing_file_and_a_missing_heading(tmp_path):
    (tmp_path / "other.md").write_text("# Other\n\n## A section: `with` code\n")
    page = tmp_path / "page.md"
    text = ("# Page\n\n[ok](other.md#a-section-with-code), [self](#page), ![img](other.md)\n"
            "[gone](missing.md) and [no heading](other.md#nowhere), `[not a link](missing.md)`\n\n"
            "```\n[in a block](missing.md)\n```\n[web](https://example.org/x)\n")
    checked, broken = broken_links(page, text)
    assert checked == 5
    assert broken == ["missing.md: no such file", "other.md#nowhere: no heading with the anchor #nowhere in other.md"]


def test_the_command_check_names_an_unknown_command_option_and_source(parser):
    assert command_problems(["wrold", "--out", "x"], parser) == ["wrold: not a command"]
    assert command_problems(["score", "--manifst", "M", "--predictions", "P"], parser) == [
        "score --manifst: not an option of score"]
    assert command_problems(["data", "3d-mirrage", "--out", "D"], parser) == ["data 3d-mirrage: not a source of data"]
    assert command_problems(["--verbos", "demo"], parser) == ["--verbos: not a top-level flag"]
    assert command_problems(["--max-image-pixels", "9", "data", "negatives", "--out", "D", "--masks", "P"], parser) == []
    assert command_problems(["fit", "--model.anything=1"], parser) == []  # LightningCLI's own
    line = code_texts("```bash\npython -m mirage_gsd score --manifest M \\\n    --predictins P  # a comment --nope\n```\n")
    assert [command_problems(words, parser) for code in line for words in invocations(code)] == [
        ["score --predictins: not an option of score"]]


def test_the_make_and_path_patterns_find_what_the_docs_quote():
    code = code_texts("Run `make tset TEST_WORKERS=0`; `how_to_make` is a key.\n\n```bash\nmake demo  # make nothing\n```\n")
    assert sorted(target for c in code for target in MAKE.findall(c)) == ["demo", "tset"]
    assert PATH.findall("see `configs/nope.yaml`, bench/score.py and runs/x.py, not tests/test_<module>.py") == [
        "configs/nope.yaml", "bench/score.py"]


def test_the_module_check_names_a_stale_module_and_a_left_out_sub_package():
    texts = layer_texts(DESIGN.read_text())
    stale = [texts[0] + " (`ghost_module.py`)", *texts[1:]]
    assert module_problems(stale, REPO / "mirage_gsd") == [
        "ghost_module.py: named in the layer table, no such module under mirage_gsd/"]
    (gsd,) = [i for i, text in enumerate(texts) if "`gsd`" in text.split("|")[1]]
    without = [*texts[:gsd], texts[gsd].replace("gsd/mask/", "gsd/the-mask"), *texts[gsd + 1:]]
    assert "gsd/mask/: a sub-package the 'gsd' row leaves out" in module_problems(without, REPO / "mirage_gsd")


def test_the_layer_check_names_a_fake_package_and_a_missing_one(tmp_path):
    rows = layer_rows(DESIGN.read_text())
    layers = contract_layers()
    fake = [*rows[:-1], [*rows[-1], "ghosts"]]
    assert layer_problems(fake, REPO / "mirage_gsd", layers)[0] == "ghosts: in the table, not under mirage_gsd/"
    dropped = [row for row in rows if "metrics" not in row]
    assert "metrics: under mirage_gsd/, not in the table" in layer_problems(dropped, REPO / "mirage_gsd", layers)
    swapped = [rows[1], rows[0], *rows[2:]]
    (problem,) = layer_problems(swapped, REPO / "mirage_gsd", layers)
    assert problem.startswith("the table's rows")
