"""Shared command-line behaviour for every cerevla tool.

A handler takes the parsed args and returns a summary dict. The runner prints it as one JSON
line with `--json`, turns `InputError` into one line on stderr with exit code 2, and Ctrl-C
into exit code 130: never a traceback for bad input.
"""

from __future__ import annotations

import argparse
import json
import sys

from cerevla_data.errors import InputError


def build_parser(prog: str, description: str) -> argparse.ArgumentParser:
    return argparse.ArgumentParser(prog=prog, description=description)


def add_common(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Flags every subcommand has."""
    parser.add_argument("--json", action="store_true", help="print a one-line JSON summary last")
    return parser


def run(parser: argparse.ArgumentParser, argv: list[str] | None) -> int:
    args = parser.parse_args(argv)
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
