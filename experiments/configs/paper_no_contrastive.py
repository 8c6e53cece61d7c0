"""Ablation of paper.py: without the motion-aware contrastive loss (lambda_con = 0; appendix A,
'w/o contrastive').

  .venv/bin/python -m blarm_jax.train --config experiments/configs/paper_no_contrastive.py \
      --workdir workdirs/paper_no_contrastive

Trains on the same data as paper.py (see its docstring for preparing and caching it); ':quick' for a short check.
"""

from blarm_jax.train.defaults import paper_config


def get_config(arg: str = ""):
  cfg = paper_config(arg)
  cfg.loss.con_weight = 0.0
  return cfg
