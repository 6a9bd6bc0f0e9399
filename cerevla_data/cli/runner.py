"""Shared command-line behaviour for every cerevla tool.

A handler takes the parsed args and returns a summary dict. The runner prints it as one JSON
line with `--json`, turns `InputError` into one line on stderr with exit code 2, and Ctrl-C
into exit code 130: never a traceback for bad input.

Flags follow LeRobot's spelling (draccus, as `cerevla-deploy run` parses them): underscores
inside a name, dots between a section and its field (`--min_br`, `--governor.tau_k`,
`--policy.path`); `--flag value` and `--flag=value` both work. The hyphenated spellings of
release 0.x (`--min-br`) still work for one release, with a deprecation line on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys

from cerevla_data.errors import InputError


def build_parser(prog: str, description: str, epilog: str | None = None) -> argparse.ArgumentParser:
    return argparse.ArgumentParser(prog=prog, description=description, epilog=epilog,
                                   formatter_class=argparse.RawDescriptionHelpFormatter if epilog else argparse.HelpFormatter)


def summary_of(doc: str) -> str:
    """A module docstring's first paragraph, without its "`command ...`: " lead, as one line."""
    first = " ".join(doc.strip().split("\n\n", 1)[0].split())
    return first.split("`: ", 1)[1] if first.startswith("`") and "`: " in first else first


def add_common(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Flags every subcommand has."""
    parser.add_argument("--json", action="store_true", help="print a one-line JSON summary last")
    return parser


def _option_strings(parser: argparse.ArgumentParser) -> set[str]:
    """Every option of a parser and its subcommands."""
    found = set(parser._option_string_actions)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                found |= _option_strings(sub)
    return found


def modern_spellings(parser: argparse.ArgumentParser, argv: list[str]) -> list[str]:
    """`argv` with each deprecated hyphenated flag (`--min-br`) spelled as today (`--min_br`)."""
    known = _option_strings(parser)
    out = []
    for token in argv:
        name, eq, value = token.partition("=")
        new = "--" + name[2:].replace("-", "_")
        if name.startswith("--") and name not in known and new in known:
            print(f"{parser.prog}: {name} is deprecated and will be removed in the next release; use {new}",
                  file=sys.stderr)
            token = new + eq + value
        out.append(token)
    return out


def run(parser: argparse.ArgumentParser, argv: list[str] | None) -> int:
    args = parser.parse_args(modern_spellings(parser, sys.argv[1:] if argv is None else list(argv)))
    try:
        summary = args.func(args)
    except InputError as err:
        print(f"{parser.prog}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130
    if getattr(args, "json", False):
        print(json.dumps(summary, sort_keys=True, default=str))
    return 0
