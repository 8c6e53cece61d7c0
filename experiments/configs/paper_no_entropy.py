"""Ablation of paper.py: without the skinning entropy regularizer (lambda_ent = 0; appendix A,
'w/o entropy').

  .venv/bin/python -m blarm_jax.train --config experiments/configs/paper_no_entropy.py \
      --workdir workdirs/paper_no_entropy

Trains on the same data as paper.py (see its docstring for preparing and caching it); ':quick' for a short check.
"""

from blarm_jax.train.defaults import paper_config


def get_config(arg: str = ""):
  cfg = paper_config(arg)
  cfg.loss.ent_weight = 0.0
  return cfg
