"""Timings: wall and CPU seconds per named stage of a command, for its report."""

from __future__ import annotations

import contextlib
import time
from typing import Iterator


class Timings:
  """Wall seconds and CPU seconds (all threads of this process) per stage; a stage timed again adds up.

  Both are kept because the cores may be shared: wall time grows with other load, CPU time much less.
  """

  def __init__(self):
    self.wall: dict[str, float] = {}
    self.cpu: dict[str, float] = {}

  @contextlib.contextmanager
  def __call__(self, stage: str) -> Iterator[None]:
    wall0, cpu0 = time.perf_counter(), time.process_time()
    try:
      yield
    finally:
      self.wall[stage] = self.wall.get(stage, 0.0) + time.perf_counter() - wall0
      self.cpu[stage] = self.cpu.get(stage, 0.0) + time.process_time() - cpu0
