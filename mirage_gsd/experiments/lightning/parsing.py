"""How the LightningCLI's parsers read a command line: named as the user runs them, raising instead
of printing their usage, no abbreviations (:func:`parser_kwargs`), and a refused option said in one
line with its closest valid spelling (:func:`one_line_parse_error`)."""

from __future__ import annotations

import inspect
import sys

PROG = "python -m mirage_gsd"
SUBCOMMANDS = ("fit", "validate", "test", "predict")


def parser_kwargs() -> dict:
    """Every parser raises instead of printing its usage, takes no abbreviation
    (``--trainer.max_step`` is not ``--trainer.max_steps``) and is named as the user runs it."""
    common = {"exit_on_error": False, "allow_abbrev": False}
    return {**common, "prog": PROG, **{name: {**common, "prog": f"{PROG} {name}"} for name in SUBCOMMANDS}}


def one_line_parse_error(parser, message: str) -> str:
    """``message`` on one line, with the closest valid option for an unknown one."""
    import difflib
    import re

    text = " ".join(message.split())
    subcommand = next((a for a in sys.argv[1:] if a in SUBCOMMANDS), None)
    action = getattr(parser, "_subcommands_action", None)
    sub_parser = action._name_parser_map.get(subcommand) if action is not None and subcommand else None
    unknown = re.search(r"(--[\w.\-]+)", text)
    hint = ""
    if sub_parser is not None and unknown and ("nrecognized" in text or "not expected" in text or "No action" in text):
        options = [o for a in sub_parser._actions for o in a.option_strings if o.startswith("--")]
        close = difflib.get_close_matches(unknown.group(1), options, n=1, cutoff=0.75)
        hint = f" (did you mean {close[0]}?)" if close else ""
    where = f"{PROG} {subcommand}" if subcommand else PROG
    rejected = rejected_init_arg(text)
    if rejected is not None:  # jsonargparse's paragraph on a Union of class types, for one misspelt init arg
        line, class_name, top = rejected
        # a class's options are not in --help under subclass mode: --model.help CLASS lists them
        listed = f"{where} --{top}.help {class_name} lists its options" if class_name else f"{where} --help lists the options"
        return f"{subcommand or 'command'}: {line}; {listed}"
    return f"{subcommand or 'command'}: {text}{hint}; {where} --help lists the options"


def rejected_init_arg(text: str) -> tuple[str, str | None, str] | None:
    """``--model.loss.init_args.planez``: jsonargparse says every subtype of each Union on the way
    failed, with "Option 'planez' is not accepted" inside; this says that alone, naming the class that
    refused it (the innermost ``class_path``) and its closest parameter as a flag. Returns the line,
    the name of the top-level class whose ``--KEY.help`` lists its options (None for a nested class's
    option) and that key; None for any other message."""
    import difflib
    import importlib
    import re

    keys = re.findall(r'Parser key "([\w.]+)"', text)
    class_paths = re.findall(r"class_path '([\w.]+)'", text)
    option = re.search(r"Option '([\w.]+)' is not accepted", text)
    if not (keys and class_paths and option):
        return None
    refused = class_paths[-1]
    module, _, name = refused.rpartition(".")
    try:
        parameters = [p for p in inspect.signature(getattr(importlib.import_module(module), name).__init__).parameters
                      if p not in ("self", "args", "kwargs")]
    except (ImportError, AttributeError, TypeError, ValueError):
        parameters = []
    close = difflib.get_close_matches(option.group(1), parameters, n=1, cutoff=0.6)
    # a nested class's options sit under its own init_args: --model.loss.init_args.planes
    flag = keys[0] + "".join(f".{key}.init_args" for key in keys[1:])
    hint = f" (did you mean --{flag}.{close[0]}?)" if close else ""
    line = f"{'.'.join(keys)}: {refused} takes no option {option.group(1)!r}{hint}"
    return line, (name if len(keys) == 1 else None), keys[0]
