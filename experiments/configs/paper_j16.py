"""Ablation of paper.py: J = 16 motion components (root + 15; appendix A, table of primitive counts).

  .venv/bin/python -m blarm_jax.train --config experiments/configs/paper_j16.py --workdir workdirs/paper_j16

Trains on the same data as paper.py (see its docstring for preparing and caching it); ':quick' for a short check.
"""

from blarm_jax.train.defaults import paper_config


def get_config(arg: str = ""):
  cfg = paper_config(arg)
  cfg.system.model.num_components = 16
  return cfg
