"""User-facing errors and the one-line reporting every command-line entry uses.

A `UserError` is a problem with what the user gave us (a missing file, a malformed mesh, a bad flag).
Command-line entries wrap their `main` with `run_cli`, which prints such errors as one line,
``error: <file>: <problem>``, and exits with status 2 instead of dumping a traceback.
"""

from __future__ import annotations

from collections.abc import Sequence
import os
import sys
from typing import Callable


class UserError(Exception):
  """A bad input: the message names the file (when there is one) and the problem."""

  def __init__(self, problem: str, path: str | os.PathLike | None = None):
    self.path = None if path is None else os.fspath(path)
    self.problem = problem
    super().__init__(f"{self.path}: {problem}" if self.path else problem)


EXIT_USER_ERROR = 2


def run_cli(main: Callable[[Sequence[str] | None], int | None], argv: Sequence[str] | None = None) -> None:
  """Runs `main(argv)`; a UserError becomes one line on stderr and exit status 2."""
  try:
    code = main(argv)
  except UserError as e:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(EXIT_USER_ERROR)
  except KeyboardInterrupt:
    print("error: interrupted", file=sys.stderr)
    sys.exit(130)
  sys.exit(code or 0)
