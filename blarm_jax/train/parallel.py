"""Data parallelism with `jax.sharding`: one `Mesh` over every device of every host, batch split on `data`.

Params and optimizer state are replicated (`P()`), the batch's leading axis is split over the `data` axis
(`P('data')`); XLA inserts the gradient all-reduce. On several hosts each process feeds only its own rows
(`jax.make_array_from_process_local_data`), after `jax.distributed.initialize` has connected the processes.
"""

from __future__ import annotations

import os
from typing import Any, Mapping

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P


def maybe_initialize_distributed(coordinator: str | None = None, num_processes: int | None = None,
                                 process_id: int | None = None) -> None:
  """Connects the processes of a multi-host run; a no-op for a single process.

  Explicit arguments win; otherwise JAX's own cluster detection (SLURM, TPU pods, ...) runs when the environment
  asks for it through JAX_COORDINATOR_ADDRESS or a cluster scheduler.
  """
  if coordinator or num_processes:
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)
  elif os.environ.get("JAX_COORDINATOR_ADDRESS") or os.environ.get("SLURM_NTASKS", "1") != "1":
    jax.distributed.initialize()


def data_mesh(devices: list[Any] | None = None) -> Mesh:
  devices = jax.devices() if devices is None else devices
  return Mesh(np.asarray(devices), ("data",))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def batch_sharding(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P("data"))


def global_batch(local_batch: Mapping[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
  """This process's rows -> global arrays sharded on `data` (rows of all processes concatenated in order)."""
  sharding = batch_sharding(mesh)
  return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in local_batch.items()}


def check_batch_size(global_batch_size: int, mesh: Mesh) -> None:
  if global_batch_size % mesh.devices.size:
    raise ValueError(
        f"data.batch_size {global_batch_size} must be a multiple of the {mesh.devices.size} devices")
