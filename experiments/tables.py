"""What the experiment scripts beside this file share: `name=path` run arguments and writing a result table.

Each script saves `<results-dir>/<name>.json` (the figures and the command that made them) and `<name>.md` (the
same as a markdown table), both written atomically, and prints the table.
"""

from __future__ import annotations

from collections.abc import Sequence
import json
import os
import sys
from typing import Any

from blarm_jax.errors import UserError
from blarm_jax.io.atomic import write_text


def parse_runs(specs: Sequence[str]) -> list[tuple[str, str]]:
  """["name=path", ...] -> [(name, path), ...]; anything else is a UserError."""
  runs = []
  for spec in specs:
    name, _, path = spec.partition("=")
    if not name or not path:
      raise UserError(f"expected name=path, got {spec!r}")
    runs.append((name, path))
  return runs


def command_line(script: str, argv: Sequence[str] | None) -> str:
  """The command that reproduces a run of `script` (a path under experiments/) with `argv` (None: sys.argv)."""
  return f"python {script} " + " ".join(sys.argv[1:] if argv is None else argv)


def write_table(results_dir: str, name: str, results: dict[str, Any], lines: list[str]) -> None:
  os.makedirs(results_dir, exist_ok=True)
  write_text(os.path.join(results_dir, name + ".json"), json.dumps(results, indent=1))
  write_text(os.path.join(results_dir, name + ".md"), "\n".join(lines) + "\n")
  print("\n".join(lines))
