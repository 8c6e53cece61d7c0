"""The bundled default model: small trainable encoders on procedural articulated objects, on 2 CPU cores.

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

That run is 2,400 steps under one cosine schedule, about 40 minutes. The bundled model is four runs, each resuming
a copy of the previous workdir under a new cosine schedule (a warm restart: from the resumed step the learning
rate is the new schedule's):

  1. the run above, 2,400 steps on `data/demo`;
  2. to step 6,000 under a 6,000-step schedule (learning rate 6.7e-4 at step 2,400, decaying to 1e-5):

       cp -r workdirs/demo workdirs/demo_long
       .venv/bin/python -m blarm_jax.train --config experiments/configs/demo.py --workdir workdirs/demo_long \
           --config.steps=6000 --config.eval_every=200 --config.checkpoint_every=200

  3. on 12,000 objects (the data command above with `--out data/demo_12k --synthetic 12000`: seeds 0-11999, a
     superset of the first 4,000), still evaluated on the 64 held-out objects of `data/demo`, under a 20,000-step
     schedule, stopped at step 10,101:

       cp -r workdirs/demo_long workdirs/demo_more
       .venv/bin/python -m blarm_jax.train --config experiments/configs/demo.py --workdir workdirs/demo_more \
           --config.data.train_dir=data/demo_12k --config.data.eval_dir=data/demo --config.steps=20000 \
           --config.eval_every=250 --config.checkpoint_every=250

  4. the same command with `--config.steps=16000`, to step 16,000 (learning rate 5.0e-4 before the restart,
     3.1e-4 after); runs 3 and 4 take about 2 hours together.

The bundle's `config.json` holds these commands with other folder names (data/demo_front, data/demo_front12k,
workdirs/front_fd, front_long, front_more).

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
