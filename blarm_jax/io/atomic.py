"""Atomic writes: a file, or a whole output folder, appears whole under its final name or not at all."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from typing import Iterator

from blarm_jax.errors import UserError


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[str]:
  """Yields a temporary path in the same folder; renames it onto `path` only if the block succeeds.

  The temporary name keeps the final suffix, so writers that choose a format by extension work.
  """
  path = os.fspath(path)
  folder = os.path.dirname(os.path.abspath(path))
  os.makedirs(folder, exist_ok=True)
  base = os.path.basename(path)
  fd, tmp = tempfile.mkstemp(prefix=f".{base}.", suffix=f".tmp{os.path.splitext(base)[1]}", dir=folder)
  os.close(fd)
  try:
    yield tmp
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes it private; the final file gets the usual permissions
    os.replace(tmp, path)
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
  with atomic_path(path) as tmp:
    with open(tmp, "wb") as f:
      f.write(data)
      f.flush()
      os.fsync(f.fileno())


def write_text(path: str | os.PathLike, text: str) -> None:
  write_bytes(path, text.encode("utf-8"))


def _umask() -> int:
  mask = os.umask(0)
  os.umask(mask)
  return mask


def check_output_folder(out_dir: str, overwrite: bool) -> None:
  """A clear error unless `out_dir` is absent, an empty folder, or (with `overwrite`) any folder."""
  if os.path.exists(out_dir):
    if not os.path.isdir(out_dir):
      raise UserError("the output path exists and is not a folder", out_dir)
    if os.listdir(out_dir) and not overwrite:
      raise UserError("the output folder exists and is not empty (pass --overwrite to replace it)", out_dir)


@contextlib.contextmanager
def staging_folder(out_dir: str, overwrite: bool) -> Iterator[str]:
  """A temporary sibling folder, renamed onto `out_dir` when the block succeeds; removed when it fails.

  An existing `out_dir` is replaced only after success (and only when empty or with `overwrite`).
  """
  out_dir = os.path.abspath(out_dir)
  check_output_folder(out_dir, overwrite)
  parent = os.path.dirname(out_dir)
  created = []
  probe = parent
  while not os.path.exists(probe):
    created.append(probe)
    probe = os.path.dirname(probe)
  try:
    os.makedirs(parent, exist_ok=True)
  except OSError as e:
    raise UserError(f"cannot create the output folder ({e.strerror})", parent) from None
  tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(out_dir)}.", suffix=".partial", dir=parent)
  try:
    yield tmp
    os.chmod(tmp, 0o777 & ~_umask())
    if os.path.exists(out_dir):
      check_output_folder(out_dir, overwrite)
      old = tempfile.mkdtemp(prefix=f".{os.path.basename(out_dir)}.", suffix=".old", dir=parent)
      os.rmdir(old)
      os.rename(out_dir, old)
      try:
        os.rename(tmp, out_dir)
      except OSError:
        os.rename(old, out_dir)
        raise
      shutil.rmtree(old, ignore_errors=True)
    else:
      os.rename(tmp, out_dir)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    for folder in created:
      with contextlib.suppress(OSError):
        os.rmdir(folder)
    raise
