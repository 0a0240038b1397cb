"""The one exception type that library code raises for bad input.

Library code never exits the process: it raises `DvloInputError` naming the file and the problem, and the
CLI turns it into a one-line message with exit code 2.
"""

from __future__ import annotations

from pathlib import Path


class DvloInputError(Exception):
    """Bad input: `path` is the offending file (or folder), `problem` says what is wrong with it."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path is not None else problem)


class FrameError(DvloInputError):
    """A bad frame inside a long run: the message also says which frame it was."""

    def __init__(self, path: str | Path | None, frame: int, problem: str):
        self.frame = frame
        super().__init__(path, f"frame {frame}: {problem}")
