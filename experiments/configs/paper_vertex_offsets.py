"""Ablation of paper.py: per-vertex direct prediction of offset trajectories instead of blended rigid
components (appendix A, 'per-vertex direct prediction').

  .venv/bin/python -m blarm_jax.train --config experiments/configs/paper_vertex_offsets.py \
      --workdir workdirs/paper_vertex_offsets

Trains on the same data as paper.py (see its docstring for preparing and caching it); ':quick' for a short check.
Without skinning weights the entropy and contrastive terms do not apply; only the trajectory loss trains.
"""

from blarm_jax.train.defaults import paper_config


def get_config(arg: str = ""):
  cfg = paper_config(arg)
  cfg.system.model.representation = "vertex_offsets"
  return cfg
