"""The demo recipe (demo.py) with per-vertex offset prediction instead of blended rigid components.

  .venv/bin/python -m blarm_jax.train --config experiments/configs/demo_vertex_offsets.py \
      --workdir workdirs/demo_vertex_offsets

Data and training as demo.py (see its docstring for preparing data/demo); ':quick' is not offered: it is the
demo recipe with one change.
"""

from blarm_jax.train.defaults import demo_config


def get_config(arg: str = ""):
  del arg
  cfg = demo_config()
  cfg.system.model.representation = "vertex_offsets"
  return cfg
