"""The bundled default model: small trainable encoders on procedural articulated objects, 2 CPU cores, ~1 hour.

Data (rendered at 64 px, 16-frame windows, 2048 points per example, cameras within 45 degrees of the objects'
+Z side and 0-30 degrees above them; eval seeds disjoint from training; about 3 minutes on 2 cores):

  .venv/bin/python -m blarm_jax.data.prepare --out data/demo --synthetic 4000 --synthetic-seed 0 \
      --frames 16 --resolution 64 --points 2048 --max-windows 1 --workers 2 --azimuth -45 45 --elevation 0 30
  .venv/bin/python -m blarm_jax.data.prepare --out data/demo --split eval --synthetic 64 \
      --synthetic-seed 1000000 --frames 16 --resolution 64 --points 2048 --max-windows 1 \
      --azimuth -45 45 --elevation 0 30

The camera band is recorded in the dataset's manifest and, from there, in a bundle made of the workdir
(`model_io.bundle_from_workdir`): the demo and the benchmark render their inputs from it.

Train (resumes automatically from the workdir's latest checkpoint):

  make train CONFIG=experiments/configs/demo.py WORKDIR=workdirs/demo

The bundled model is this run (2,400 steps, one cosine schedule) continued in a copy of its workdir for 3,600
more steps under a longer cosine schedule (a warm restart: the resumed run's learning rate is the 6,000-step
schedule's at step 2,400, 6.7e-4, decaying to 1e-5 at step 6,000):

  cp -r workdirs/demo workdirs/demo_long
  .venv/bin/python -m blarm_jax.train --config experiments/configs/demo.py --workdir workdirs/demo_long \
      --config.steps=6000 --config.eval_every=200 --config.checkpoint_every=200

A run of a few minutes: `--config=experiments/configs/demo.py:quick`.
"""

from blarm_jax.train.defaults import demo_config


def get_config(arg: str = ""):
  cfg = demo_config()
  if arg == "quick":
    cfg.steps = 50
    cfg.eval_every = 25
    cfg.checkpoint_every = 25
    cfg.log_every = 5
  return cfg
