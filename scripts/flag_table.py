"""Every flag of every command of the four tools, one row per flag: the README's flag table.

    python scripts/flag_table.py            # print the table (Markdown)
    python scripts/flag_table.py --check    # exit 1 when README.md's table differs from it

The rows come from the commands' config dataclasses (`cerevla_data.config`), so a flag has one
row, and one spelling, whichever commands take it (tests/test_cli_style.py runs --check).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cerevla_data.cli import TOOL as DATA
from cerevla_data.config.parse import flags_of
from cerevla_deploy.control.cli import TOOL as DEPLOY
from cerevla_deploy.evaluation.cli import TOOL as EVAL
from cerevla_models.cli import TOOL as MODELS

README = Path(__file__).resolve().parents[1] / "README.md"
BEGIN, END = "<!-- flag table: scripts/flag_table.py -->", "<!-- end of flag table -->"


def rows() -> dict[str, list[str]]:
    """flag -> the commands that take it (`tool command`)."""
    found: dict[str, list[str]] = {}
    for tool in (DATA, MODELS, EVAL, DEPLOY):
        for command in tool.commands:
            module = command.load()
            for name in sorted(flags_of(module.CONFIG).names):
                shown = f"`{name}` (positional)" if name in module.CONFIG.POSITIONAL else f"`--{name}`"
                found.setdefault(shown, []).append(f"{tool.prog.removeprefix('cerevla-')} {command.name}")
    return found


def table() -> str:
    found = rows()
    every = max(len(c) for c in found.values())
    lines = ["| flag | commands |", "| --- | --- |", "| `--config_path` | every command (a YAML / JSON file of its fields; flags win) |"]
    order = sorted(found.items(), key=lambda kv: (kv[0].count("."), kv[0].strip("`-")))
    lines += [f"| {flag} | {'every command' if len(commands) == every else ', '.join(commands)} |"
              for flag, commands in order]
    return "\n".join(lines)


def in_readme() -> str:
    text = README.read_text()
    return text.split(BEGIN, 1)[1].split(END, 1)[0].strip() if BEGIN in text else ""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true")
    if ap.parse_args().check:
        if in_readme() != table():
            print("README.md's flag table is out of date: run python scripts/flag_table.py", file=sys.stderr)
            return 1
        return 0
    print(table())
    return 0


if __name__ == "__main__":
    sys.exit(main())
