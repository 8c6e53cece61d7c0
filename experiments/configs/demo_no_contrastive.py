"""The demo recipe (demo.py) without the contrastive loss (lambda_con = 0).

  .venv/bin/python -m blarm_jax.train --config experiments/configs/demo_no_contrastive.py \
      --workdir workdirs/demo_no_contrastive

Data and training as demo.py (see its docstring for preparing data/demo); ':quick' is not offered: it is the
demo recipe with one change.
"""

from blarm_jax.train.defaults import demo_config


def get_config(arg: str = ""):
  del arg
  cfg = demo_config()
  cfg.loss.con_weight = 0.0
  return cfg
