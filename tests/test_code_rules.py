"""Rules of the code that a linter does not check, read from the source (no import):

- a callback module stays a callback (at most 250 lines): what it computes or draws is a library module's;
- a callback reads the module's state and writes: it sets no attribute of the module and calls none of
  its private methods;
- no module imports a ``_private`` name from another module (``from x import _y``), in the package, the
  backbone plugins, the benches and the tests alike: a name another module needs is public, or is
  reached through the public function that uses it.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CALLBACKS = REPO / "mirage_gsd" / "callbacks"
MAX_CALLBACK_LINES = 250
SCANNED = ("mirage_gsd", "backbones", "bench", "tests")
MODULE_NAMES = {"pl_module", "module"}  # how a callback's hooks name the LightningModule


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_imports(source: str) -> list[tuple[int, str]]:
    """``(line, "module.name")`` of every ``from module import _name`` in ``source``."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            module = "." * node.level + (f"{node.module}." if node.module else "")
            found += [(node.lineno, f"{module}{alias.name}") for alias in node.names if _private(alias.name)]
    return found


def _root(node: ast.AST) -> str | None:
    """The name an attribute or item chain starts from: ``pl_module`` for ``pl_module.a["b"].c``."""
    while isinstance(node, (ast.Attribute, ast.Subscript)):
        node = node.value
    return node.id if isinstance(node, ast.Name) else None


def module_state_touched(source: str) -> list[tuple[int, str]]:
    """``(line, what)`` where code sets an attribute of a name in :data:`MODULE_NAMES` (or of anything
    reached through it), hands it to ``setattr``, or calls a private method through it."""
    found = []
    for node in ast.walk(ast.parse(source)):
        targets = []
        if isinstance(node, ast.Assign):
            targets = node.targets
        elif isinstance(node, (ast.AugAssign, ast.AnnAssign)):
            targets = [node.target]
        for target in targets:
            for part in target.elts if isinstance(target, (ast.Tuple, ast.List)) else [target]:
                if isinstance(part, (ast.Attribute, ast.Subscript)) and _root(part) in MODULE_NAMES:
                    found.append((node.lineno, f"sets {ast.unparse(part)}"))
        if isinstance(node, ast.Call):
            function = node.func
            if isinstance(function, ast.Name) and function.id in ("setattr", "delattr") and node.args \
                    and _root(node.args[0]) in MODULE_NAMES:
                found.append((node.lineno, ast.unparse(node)))
            if isinstance(function, ast.Attribute) and _private(function.attr) and _root(function) in MODULE_NAMES:
                found.append((node.lineno, f"calls {ast.unparse(function)}"))
    return found


def _python_files() -> list[Path]:
    return [path for folder in SCANNED for path in sorted((REPO / folder).rglob("*.py"))]


def test_no_callback_module_is_over_250_lines():
    modules = sorted(CALLBACKS.glob("*.py"))
    assert len(modules) >= 10, modules  # the package's callbacks were found
    lengths = {path.name: len(path.read_text().splitlines()) for path in modules}
    assert {name: n for name, n in lengths.items() if n > MAX_CALLBACK_LINES} == {}


def test_no_callback_sets_a_module_attribute_or_calls_its_private_methods():
    touched = {path.name: module_state_touched(path.read_text()) for path in sorted(CALLBACKS.glob("*.py"))}
    assert len(touched) >= 10
    assert {name: found for name, found in touched.items() if found} == {}


def test_no_module_imports_a_private_name_from_another():
    files = _python_files()
    assert len(files) > 200, len(files)  # the package, the plugins, the benches and the tests were read
    imports = {str(path.relative_to(REPO)): private_imports(path.read_text()) for path in files}
    assert {path: found for path, found in imports.items() if found} == {}


def test_the_rules_see_what_they_forbid():
    # the checks themselves, on code that breaks each rule and on code that keeps it
    assert private_imports("from a.b import c, _d\nfrom . import _e\nfrom x import __version__\nimport _paths\n") == [
        (1, "a.b._d"), (2, "._e")]
    hooks = ("def on_test_end(self, trainer, pl_module):\n"
             "    pl_module.predict_who = self.who\n"
             "    pl_module.last_results['test']['x'] = 1\n"
             "    pl_module.counter += 1\n"
             "    setattr(pl_module, 'a', 1)\n"
             "    pl_module._write_table('test', {})\n"
             "    pl_module.add_to_table('test', 'x', {})\n"
             "    self.report = pl_module.last_results\n")
    assert [line for line, _ in module_state_touched(hooks)] == [2, 3, 4, 5, 6]
