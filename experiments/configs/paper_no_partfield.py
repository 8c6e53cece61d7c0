"""Ablation of paper.py: without PartField features in the skinning descriptors (appendix A,
'w/o PartField').

  .venv/bin/python -m blarm_jax.train --config experiments/configs/paper_no_partfield.py \
      --workdir workdirs/paper_no_partfield

Trains on the same data as paper.py (see its docstring for preparing and caching it); ':quick' for a short check.
The cached dataset's part_features are then left unread.
"""

from blarm_jax.train.defaults import paper_config


def get_config(arg: str = ""):
  cfg = paper_config(arg)
  cfg.system.model.use_part_features = False
  return cfg
