"""Ablation of paper.py: one full self-attention over all T*J latents instead of the factorized spatial
then temporal attention (sec. 3.2).

  .venv/bin/python -m blarm_jax.train --config experiments/configs/paper_full_attention.py \
      --workdir workdirs/paper_full_attention

Trains on the same data as paper.py (see its docstring for preparing and caching it); ':quick' for a short check.
"""

from blarm_jax.train.defaults import paper_config


def get_config(arg: str = ""):
  cfg = paper_config(arg)
  cfg.system.model.attention = "full"
  return cfg
