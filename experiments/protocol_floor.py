"""What the benchmark's protocol gives an exact answer: the truth scored as a prediction, beside the static mesh.

  python experiments/protocol_floor.py [--out experiments/results/protocol_floor]

For each of the fit benchmark's 20 windows (the four real assets' first windows and 12 synthetic test objects),
at its CPU protocol (5,000 points, 256-point ICP subsets, 50 iterations), it prints CD-Motion (x100 unit box) of
the window's own vertices and of the static first frame, and the rotation the frame-0 ICP puts on the truth (in
degrees, and about which axis). The truth's score is not zero (the two sides' surface points are sampled
apart), and where the frame-0 ICP settles on a turned pose of a nearly symmetric object, its correspondences
pair each point with a point on the other side, and the truth's motion scores worse than none.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import numpy as np
from scipy.spatial.transform import Rotation

from blarm_jax.eval import benchmark, metrics
from blarm_jax.geometry import unit_box_transform
from blarm_jax.io import atomic

ASSETS = ("Fox", "CesiumMan", "RiggedFigure", "greenman")
PROTOCOL = metrics.Protocol(num_samples=5000, num_queries=5000, icp_points=256, icp_iters=50)


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("--out", default="experiments/results/protocol_floor")
  p.add_argument("--gltf-dir", default=os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "gltf"))
  args = p.parse_args(argv)
  paths = [os.path.join(args.gltf_dir, f"{name}.glb") for name in ASSETS]
  windows, _ = benchmark.collect_windows(paths, 12, benchmark.SYNTHETIC_TEST_SEED, num_frames=16, fps=24.0)
  rows = []
  for win in windows:
    seq = win.sequence
    verts = seq.vertices.astype(np.float32)
    gt = metrics.surfaces_from_mesh(seq.vertices, seq.faces, PROTOCOL.num_samples, seed=benchmark.GT_SEED)
    scores = {name: metrics.score_sequence(v, seq.faces, gt, protocol=PROTOCOL, conventions=("paper",))
              for name, v in (("truth", verts), ("static", np.repeat(verts[:1], len(verts), axis=0)))}
    # The frame-0 ICP of the paper's convention, as `metrics.score_sequence` fits it.
    gt_xyz = gt[..., :3]  # xyz (+ normal)
    center, scale = unit_box_transform(gt_xyz[0])
    center = center.astype(np.float64)
    norm = lambda x: (x - center) * scale  # noqa: E731
    first = metrics.sample_frames(verts[:1], seq.faces, PROTOCOL.num_samples, PROTOCOL.seed)
    sim = metrics.frame_icps(norm(first), norm(gt_xyz[:1]), PROTOCOL)[0]
    rotvec = Rotation.from_matrix(np.asarray(sim.rotation, np.float64)).as_rotvec()
    angle = float(np.degrees(np.linalg.norm(rotvec)))
    row = {"uid": win.uid, "truth_cd_motion": round(scores["truth"]["paper_cd_motion"], 3),
           "static_cd_motion": round(scores["static"]["paper_cd_motion"], 3), "icp_angle_deg": round(angle, 1),
           "icp_axis": [round(float(a), 2) for a in rotvec / max(np.linalg.norm(rotvec), 1e-12)]}
    rows.append(row)
    print(json.dumps(row), flush=True)
  atomic.write_text(args.out + ".json", json.dumps(
      {"command": "python " + " ".join([os.path.relpath(__file__)] + list(argv if argv is not None else sys.argv[1:])),
       "protocol": dataclasses.asdict(PROTOCOL), "rows": rows}, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
