"""The one exception type the command-line tools turn into a one-line message."""

from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad user input: names the file and the problem; the CLI prints it and exits 2."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)
