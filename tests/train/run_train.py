"""Runs one training process (used by the multi-process and kill/resume tests) and saves its final params.

  python run_train.py DATA_DIR WORKDIR STEPS CHECKPOINT_EVERY [COORDINATOR NUM_PROCESSES PROCESS_ID]
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def main():
  data_dir, workdir, steps, every = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
  import jax
  if len(sys.argv) > 5:
    jax.config.update("jax_num_cpu_devices", 2)
    jax.distributed.initialize(coordinator_address=sys.argv[5], num_processes=int(sys.argv[6]),
                               process_id=int(sys.argv[7]))
  import numpy as np
  import trainutil
  from blarm_jax.train.config import TrainConfig
  from blarm_jax.train.loop import train
  from blarm_jax.typed_config import from_config

  cfg = trainutil.tiny_config(data_dir, steps=steps)
  cfg.checkpoint_every = every
  state = train(from_config(TrainConfig, cfg), workdir)
  if jax.process_index() == 0:
    leaves = jax.tree_util.tree_flatten_with_path(jax.device_get(state.params))[0]
    np.savez(os.path.join(workdir, "params.npz"), **{jax.tree_util.keystr(k): v for k, v in leaves})


if __name__ == "__main__":
  main()
