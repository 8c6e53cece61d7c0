"""Periodic evaluation: every statistic against a numpy reference computed from the network's own outputs."""

from __future__ import annotations

import functools

import jax
import numpy as np

import trainutil
from blarm_jax.data import pipeline
from blarm_jax.system import build_system
from blarm_jax.train import loop, parallel
from blarm_jax.train.config import TrainConfig
from blarm_jax.train.step import eval_step
from blarm_jax.typed_config import from_config


def _brute_chamfer(a_Nx3: np.ndarray, b_Mx3: np.ndarray) -> float:
  d = np.linalg.norm(a_Nx3[:, None] - b_Mx3[None], axis=-1)
  return float(d.min(axis=0).mean() + d.min(axis=1).mean())


def _brute_motion(pred_TxNx3: np.ndarray, gt_TxMx3: np.ndarray) -> float:
  d0 = np.linalg.norm(pred_TxNx3[0][:, None] - gt_TxMx3[0][None], axis=-1)  # (N, M)
  pred_of_gt, gt_of_pred = d0.argmin(axis=0), d0.argmin(axis=1)
  return float(np.linalg.norm(pred_TxNx3[:, pred_of_gt] - gt_TxMx3, axis=-1).mean()
               + np.linalg.norm(gt_TxMx3[:, gt_of_pred] - pred_TxNx3, axis=-1).mean())


def test_evaluate_matches_a_per_example_reference(tmp_path):
  cfg = from_config(TrainConfig, trainutil.tiny_config(str(tmp_path), dropout=0.0))
  system = build_system(cfg.system)
  # Three examples on four devices: the last batch is padded, and the padding must not count.
  examples = [pipeline.evaluation_view(trainutil.two_part_example(s), cfg.data.num_points, False) for s in (3, 4, 5)]
  for e in examples:
    e.pop("part_labels")
  one = {k: v[None] for k, v in examples[0].items()}
  params = jax.jit(lambda k: system.init(k, frames=one["frames"], points=one["points"], normals=one["normals"],
                                         query_points=one["points"], query_normals=one["normals"]))(
                                             jax.random.PRNGKey(1))["params"]
  mesh = parallel.data_mesh(jax.devices()[:4])
  eval_fn = jax.jit(functools.partial(eval_step, system=system), out_shardings=parallel.replicated(mesh))
  got = loop.evaluate(params, system, cfg, mesh, examples, eval_fn)

  want: dict[str, list[float]] = {}
  for e in examples:
    pred = system.apply({"params": params}, frames=e["frames"][None], points=e["points"][None],
                        normals=e["normals"][None], query_points=e["points"][None],
                        query_normals=e["normals"][None], deterministic=True)
    verts = np.asarray(pred.vertices[0], np.float64)
    weights = np.asarray(pred.weights[0], np.float64)
    gt = e["trajectories"].astype(np.float64)
    stats = {
        "l2": np.linalg.norm(verts - gt, axis=-1).mean(),
        "l2_static": np.linalg.norm(gt - gt[:1], axis=-1).mean(),
        "lat_per_vtx": (weights > 0.01).sum(axis=-1).mean(),
        "lat_per_shape": (weights > 0.01).any(axis=0).sum(),
        "chamfer": np.mean([_brute_chamfer(p, g) for p, g in zip(verts, gt)]),
        "cd_motion": _brute_motion(verts, gt),
        "cd_motion_static": _brute_motion(np.broadcast_to(gt[:1], gt.shape), gt),
    }
    for k, v in stats.items():
      want.setdefault(k, []).append(float(v))
  assert set(got) == set(want)
  for k in want:
    np.testing.assert_allclose(got[k], np.mean(want[k]), rtol=2e-4, atol=1e-6, err_msg=k)
  # The untrained network moves the points: its motion error is not the static one.
  assert abs(got["cd_motion"] - got["cd_motion_static"]) > 1e-4
