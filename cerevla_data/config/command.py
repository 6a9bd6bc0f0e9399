"""The one runner of every command of the four tools (`cerevla-data`, `cerevla-models`,
`cerevla-eval`, `cerevla-deploy`).

A command is a module with a `CommandConfig` dataclass, a `handle(cfg) -> summary dict` and a
docstring (its first paragraph is the one-line help, the whole is the description). The runner
parses the flags (`parse.parse`), runs the handler, prints the summary as one JSON line with
`--json`, turns `InputError` into one line on stderr with exit 2 and Ctrl-C into exit 130: never a
traceback for bad input. A handler may return an int summary["exit_code"] for the process to exit
with (the deploy loop's fault stops).
"""

from __future__ import annotations

import importlib
import json
import sys
from dataclasses import dataclass
from typing import Any, Callable

from cerevla_data.config.parse import parse
from cerevla_data.errors import InputError


def summary_of(doc: str | None) -> str:
    """A module docstring's first paragraph, without its "`command ...`: " lead, as one line."""
    first = " ".join((doc or "").strip().split("\n\n", 1)[0].split())
    return first.split("`: ", 1)[1] if first.startswith("`") and "`: " in first else first


@dataclass(frozen=True)
class Command:
    name: str
    module: str  # holds CONFIG (the dataclass), handle and the docstring

    def load(self):
        return importlib.import_module(self.module)


def run_command(prog: str, module, argv: list[str], usage: str | None = None,
                emit: Callable[[str], None] = print) -> int:
    """Parse, run, report. `prog` names the tool in error and deprecation lines, `usage` the
    command in its --help."""
    if "-h" in argv or "--help" in argv:
        print(f"{usage or prog}: {summary_of(module.__doc__)}\n")
    try:
        cfg = parse(module.CONFIG, argv, prog, usage)
        summary: dict[str, Any] = module.handle(cfg)
    except InputError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    if getattr(cfg, "json", False):
        emit(json.dumps(summary, sort_keys=True, default=str))
    return int(summary.get("exit_code", 0) or 0) if isinstance(summary, dict) else 0


@dataclass(frozen=True)
class Tool:
    """A console script with subcommands; `default` runs when the first token names none."""

    prog: str
    description: str
    commands: tuple[Command, ...]
    default: str | None = None

    def usage(self) -> str:
        lines = [f"usage: {self.prog} COMMAND [--flag=value ...] [--config_path=FILE] [--json]", "", self.description,
                 "", "commands (each with its own --help):"]
        for c in self.commands:
            name = f"{c.name} (default)" if c.name == self.default else c.name
            lines += [f"  {name}", *_wrap(summary_of(c.load().__doc__), "      ")]
        return "\n".join(lines)

    def main(self, argv: list[str] | None = None) -> int:
        argv = list(sys.argv[1:] if argv is None else argv)
        names = {c.name: c for c in self.commands}
        if argv[:1] in ([], ["-h"], ["--help"]) and not (argv == [] and self.default):
            print(self.usage())
            return 0 if argv else 2
        if argv and argv[0] in names:
            command, rest = names[argv[0]], argv[1:]
        elif self.default:
            command, rest = names[self.default], argv
        else:
            print(f"{self.prog}: error: unknown command {argv[0]!r}; known: {', '.join(names)}", file=sys.stderr)
            return 2
        return run_command(self.prog, command.load(), rest, f"{self.prog} {command.name}")


def _wrap(text: str, indent: str, width: int = 100) -> list[str]:
    lines, line = [], indent
    for word in text.split():
        if len(line) + len(word) + 1 > width and line.strip():
            lines.append(line)
            line = indent
        line += ("" if line == indent else " ") + word
    return lines + ([line] if line.strip() else [])
