"""The docstring examples (``>>>``) of the public functional API run as tests.

Each module listed must hold examples (a module whose examples were deleted fails here, not
silently), and every example must print what its docstring says.
"""

import doctest
import importlib

import pytest

MODULES = [
    "mirage_gsd.geometry.second_order",
    "mirage_gsd.geometry.reductions",
    "mirage_gsd.geometry.morphology",
    "mirage_gsd.geometry.planes",
    "mirage_gsd.metrics.functional.mirage",
    "mirage_gsd.metrics.functional.depth",
    "mirage_gsd.metrics.functional.selectivity",
    "mirage_gsd.metrics.functional.preservation",
]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_print_what_they_say(name, capsys):
    result = doctest.testmod(importlib.import_module(name), report=True)
    report = capsys.readouterr().out  # doctest's account of each failing example
    assert result.attempted > 0, f"{name} has no docstring examples"
    assert result.failed == 0, report
