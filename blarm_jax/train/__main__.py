"""`python -m blarm_jax.train --config experiments/configs/demo.py --workdir DIR [--config.steps=...]`

Any config field can be overridden on the command line (`--config.optim.learning_rate=1e-3`). Multi-host runs
pass `--coordinator host:port --num_processes N --process_id I` (or rely on JAX's cluster detection).
"""

from __future__ import annotations

import os
import sys

from absl import app, flags, logging
from ml_collections import config_flags

from blarm_jax.errors import UserError
from blarm_jax.typed_config import ConfigError, from_config

_CONFIG = config_flags.DEFINE_config_file("config", None, "experiment config file (experiments/configs/*.py)",
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "run folder: config, checkpoints, metrics, logs")
_COORDINATOR = flags.DEFINE_string("coordinator", None, "multi-host: address of process 0, host:port")
_NUM_PROCESSES = flags.DEFINE_integer("num_processes", None, "multi-host: number of processes")
_PROCESS_ID = flags.DEFINE_integer("process_id", None, "multi-host: this process's index")


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)  # orbax logs every save at INFO
  if _CONFIG.value is None or not _WORKDIR.value:
    print("error: --config and --workdir are required", file=sys.stderr)
    sys.exit(2)
  # JAX and the training code are imported once the command line is checked, so that a missing flag fails at
  # once; `loop` only after the distributed runtime is up, so that nothing it imports can start a JAX backend
  # before `jax.distributed.initialize`.
  from blarm_jax.train import parallel
  from blarm_jax.train.config import TrainConfig
  try:
    cfg = from_config(TrainConfig, _CONFIG.value)
  except ConfigError as e:
    print(f"error: {flags.FLAGS['config'].config_filename}: {e}", file=sys.stderr)
    sys.exit(2)
  parallel.maybe_initialize_distributed(_COORDINATOR.value, _NUM_PROCESSES.value, _PROCESS_ID.value)
  from blarm_jax.train.loop import NonFiniteLoss, train
  try:
    train(cfg, os.path.abspath(_WORKDIR.value), config_json=_CONFIG.value.to_dict())
  except UserError as e:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(2)
  except NonFiniteLoss as e:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(3)


if __name__ == "__main__":
  app.run(main)
