"""Orbax checkpoints of a training run: the train state (params, optimizer state, step, RNG) and the data iterator.

Saving both makes resume exact: the restored run sees the same batches in the same order as an uninterrupted one.
Orbax writes each step into a temporary folder and renames it when complete, so a kill mid-save leaves the last
finished checkpoint as the latest one.
"""

from __future__ import annotations

import json
import os
from typing import Any

import jax
import orbax.checkpoint as ocp


class Checkpoints:
  """Checkpoints under `<workdir>/checkpoints`, keeping the last `keep`."""

  def __init__(self, workdir: str, keep: int = 3):
    self.directory = os.path.abspath(os.path.join(workdir, "checkpoints"))
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False)
    self.manager = ocp.CheckpointManager(self.directory, options=options, item_names=("state", "data"))

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def save(self, step: int, state: Any, data_state: Any) -> None:
    data_json = {"iterator": json.dumps(data_state, default=_json_default)}
    self.manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                    data=ocp.args.JsonSave(data_json)), force=True)
    self.manager.wait_until_finished()

  def restore(self, abstract_state: Any, step: int | None = None) -> tuple[Any, Any]:
    """Restores into the shardings of `abstract_state` (a pytree of jax.ShapeDtypeStruct with shardings)."""
    step = self.latest_step() if step is None else step
    restored = self.manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state),
                                                                  data=ocp.args.JsonRestore()))
    return restored["state"], json.loads(restored["data"]["iterator"])

  def close(self) -> None:
    self.manager.close()


def _json_default(obj):
  if hasattr(obj, "tolist"):
    return obj.tolist()
  if isinstance(obj, bytes):
    return obj.decode("latin-1")
  raise TypeError(f"cannot store {type(obj).__name__} in the data iterator state")


def abstract_like(tree: Any) -> Any:
  return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), tree)
