"""Does the rig builder (`blarm_jax.rig`) find the true skeleton of procedural objects?

  .venv/bin/python experiments/rig_recovery.py --objects 64 --name rig_recovery

For each of `--objects` procedural objects (`data.synthetic`, seeds 0..N-1, `--frames` frames), two rigs are built
from the same object, with frame 0 as the rest pose (the oracle's convention):
- `oracle`: from the ground-truth motion fitted as `--components` components by the oracle (`eval.oracle`, a cheap
  configuration: `--iters` Adam steps after its rigid-cluster init);
- `truth`: from the generator's own weights and part motions (what the builder does given perfect components).

Against the generator's `parents` and `pivots` (pivots moved to frame 0 by their parent's motion):
- The distinguishable tree: a true joint whose child moves with its parent within the builder's part tolerance
  (one motion for the two, the cheapest of theirs and their fit, `rig.merge`, keeps their vertices within
  `part_tolerance` of the diagonal in every frame: the builder's step 5 would not make it a joint either) is
  contracted; its parts form one group. The same with `blend_tolerance` (the finer tree: joints that move the
  vertices by more than the blend's budget) is scored beside it (`fine_*`).
- Each bone is labelled with the group whose true weights it overlaps most. The built tree, bones of one label
  contracted, is `recovered` when every group has exactly one connected set of bones and every group's parent is
  the true one; `edges` is the fraction of non-root groups whose parent is right; `exact` counts objects with one
  bone per group. `skeleton_*`: the same with the minor bones (`Rig.minor`: leaves kept only because the blend
  needs them, light components or a part's other components) labelled as their parent, i.e. the skeleton of the
  major bones.
- Joint error: for every non-root group whose parent is right, the distance of its top bone's head from the true
  pivot, as a fraction of the bounding-box diagonal of frame 0.
- Export: the top-4 error of the tree GLB (`io.rig_export`) and of the flat GLB (`io.export.write_skinned_glb`)
  against the exact blend of the fitted components, as a fraction of the diagonal; and checks that every bone
  weights some vertex and every head lies in the mesh's bounding box.
The oracle's rigs are also built with other `min_mass_fraction` values (`--mass-fractions`: fewer components are
candidates for dropping) and other `blend_tolerance` values (`--tolerances`: the budget of what building the rig may
change in the blend; a larger one merges more and moves the export further from the blend) and other
`part_tolerance` values (`--part-tolerances`: each scored against the tree distinguishable at its own tolerance).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time

import numpy as np

from blarm_jax import rig as rig_lib
from blarm_jax.data import synthetic
from blarm_jax.errors import run_cli
from blarm_jax.eval import oracle
from blarm_jax.io import export, rig_export
from tables import command_line, write_table


def true_groups(truth: synthetic.SyntheticRig, rest_Vx3: np.ndarray, world_TxPx4x4: np.ndarray,
                tolerance: float) -> np.ndarray:
  """(P,) the group (its topmost part) of each part after contracting the joints that do not move: a child whose
  merge with its parent (`rig.merge`: one motion for both, the cheapest of the two and their fit) moves no vertex
  by more than `tolerance` in any frame."""
  group = np.arange(len(truth.parents))
  rot, trans = world_TxPx4x4[..., :3, :3], world_TxPx4x4[..., :3, 3]
  still = np.zeros((len(world_TxPx4x4), len(rest_Vx3), 3))
  for c in range(1, len(truth.parents)):  # parents come before children
    p = truth.parents[c]
    cost, _ = rig_lib.merge(truth.weights, still, rest_Vx3, rot, trans, (p, c))
    if cost <= tolerance:
      group[c] = group[p]
  return group


def score(rig: rig_lib.Rig, truth: synthetic.SyntheticRig, group_P: np.ndarray, pivots0_Px3: np.ndarray,
          diag: float) -> dict:
  groups = np.unique(group_P)
  true_parent = {int(g): (-1 if truth.parents[g] < 0 else int(group_P[truth.parents[g]])) for g in groups}
  group_w_VxG = np.stack([truth.weights[:, group_P == g].sum(axis=1) for g in groups], axis=1)
  label_B = groups[np.argmax(rig.weights.T @ group_w_VxG, axis=1)]
  out = dict(parts=len(truth.parents), groups=len(groups), bones=rig.num_bones, minor_bones=int(rig.minor.sum()))
  # Strict: every bone labelled by its weights. Skeleton: the minor leaves take their parent's label (they carry
  # what the blend needs beside the parts, not parts).
  skeleton_B = np.where(rig.minor, label_B[np.maximum(rig.parents, 0)], label_B)
  for key, labels in (("", label_B), ("skeleton_", skeleton_B)):
    found_parent, joint_err, joint_type = {}, [], []
    for g in groups:
      bones = np.flatnonzero(labels == g)
      tops = [b for b in bones if rig.parents[b] < 0 or labels[rig.parents[b]] != g]
      if len(tops) != 1:
        continue
      top = tops[0]
      found_parent[int(g)] = -1 if rig.parents[top] < 0 else int(labels[rig.parents[top]])
      if g != groups[0] and found_parent[int(g)] == true_parent[int(g)]:
        joint_err.append(float(np.linalg.norm(rig.heads[top] - pivots0_Px3[g]) / diag))
        joint_type.append(truth.joint_types[g])
    non_root = [int(g) for g in groups if true_parent[int(g)] >= 0]
    correct = sum(found_parent.get(g, -2) == true_parent[g] for g in non_root)
    out.update({f"{key}recovered": bool(len(found_parent) == len(groups)
                                        and all(found_parent[g] == true_parent[g] for g in true_parent)),
                f"{key}edges_correct": int(correct), f"{key}joint_errors": joint_err, f"{key}joint_types": joint_type})
  out.update(exact=bool(rig.num_bones == len(groups)), skeleton_exact=bool(int((~rig.minor).sum()) == len(groups)),
             edges=len(non_root))
  return out


def run_object(seed: int, args, configs: dict[str, rig_lib.RigConfig], tmp: str) -> dict:
  seq, truth = synthetic.generate_with_rig(seed, num_frames=args.frames)
  rest_Vx3 = seq.vertices[0].astype(np.float64)
  diag = float(np.linalg.norm(rest_Vx3.max(axis=0) - rest_Vx3.min(axis=0)))
  world_TxPx4x4 = truth.transforms @ np.linalg.inv(truth.transforms[0])[None]  # frame 0 -> frame t
  parent_of_P = np.maximum(truth.parents, 0)
  frame0_TxPx4x4 = truth.transforms[0][parent_of_P]
  pivots0_Px3 = np.einsum("pij,pj->pi", frame0_TxPx4x4[:, :3, :3], truth.pivots) + frame0_TxPx4x4[:, :3, 3]
  cfg = configs["default"]
  groups_at = {}

  def groups_of(config):  # the tree a rig of this config should find, and the finer one of the blend's budget
    for tol in (config.part_tolerance, config.blend_tolerance):
      if tol not in groups_at:
        groups_at[tol] = true_groups(truth, rest_Vx3, world_TxPx4x4, tol * diag)
    return groups_at[config.part_tolerance], groups_at[config.blend_tolerance]

  group_P, fine_P = groups_of(cfg)

  start = time.perf_counter()
  fit = oracle.fit_oracle(seq.vertices, oracle.OracleConfig(num_components=args.components, num_iters=args.iters))
  fit_seconds = time.perf_counter() - start
  rot, trans = fit.rotations.astype(np.float64), fit.translations.astype(np.float64)
  world_rot = np.einsum("tij,tkjl->tkil", rot[:, 0], rot[:, 1:])  # root o component
  world_trans = np.einsum("tij,tkj->tki", rot[:, 0], trans[:, 1:]) + trans[:, :1]

  out = dict(seed=seed, fit_error=fit.error, fit_seconds=fit_seconds,
             joints_true=[t for t, g, c in zip(truth.joint_types, group_P, range(len(group_P))) if g == c][1:])
  flat = export.write_skinned_glb(os.path.join(tmp, "flat.glb"), rest_Vx3, seq.faces, fit.weights, world_rot,
                                  world_trans, seq.fps, root_rot_Tx3x3=rot[:, 0], root_trans_Tx3=trans[:, 0])
  lo, hi = rest_Vx3.min(axis=0), rest_Vx3.max(axis=0)
  for key, config in configs.items():
    start = time.perf_counter()
    report, rig = rig_export.write_rig_glb(os.path.join(tmp, "tree.glb"), rest_Vx3, seq.faces, fit.weights,
                                           world_rot, world_trans, seq.fps, config=config)
    name = "oracle" if key == "default" else f"oracle_{key}"
    own_P, fine_P = groups_of(config)
    out[name] = score(rig, truth, own_P, pivots0_Px3, diag)
    fine = score(rig, truth, fine_P, pivots0_Px3, diag)
    out[name].update(fine_groups=fine["groups"], fine_recovered=fine["recovered"],
                     fine_skeleton_recovered=fine["skeleton_recovered"])
    out[name].update(tree_topk_error=report.relative_error, flat_topk_error=flat.relative_error,
                     flat_bones=flat.num_bones, unweighted_bones=int(np.sum(rig.weights.max(axis=0) <= 0)),
                     heads_outside_box=int(np.sum(np.any((rig.heads < lo - 1e-9) | (rig.heads > hi + 1e-9), -1))),
                     build_seconds=time.perf_counter() - start)
    if seed == 0 and key == "default":
      out["oracle_tree_text"] = rig_lib.describe(rig)
  truth_rig = rig_lib.build_rig(rest_Vx3, seq.faces, truth.weights, world_TxPx4x4[..., :3, :3],
                                world_TxPx4x4[..., :3, 3], cfg)
  out["truth"] = score(truth_rig, truth, group_P, pivots0_Px3, diag)
  fine = score(truth_rig, truth, fine_P, pivots0_Px3, diag)
  out["truth"].update(fine_groups=fine["groups"], fine_recovered=fine["recovered"],
                      fine_skeleton_recovered=fine["skeleton_recovered"])
  return out


def summarize(rows: list[dict], key: str) -> dict:
  s = [r[key] for r in rows]
  summary = dict(objects=len(s), mean_parts=float(np.mean([r["parts"] for r in s])),
                 mean_groups=float(np.mean([r["groups"] for r in s])), mean_bones=float(np.mean([r["bones"] for r in s])),
                 mean_minor_bones=float(np.mean([r["minor_bones"] for r in s])),
                 mean_fine_groups=float(np.mean([r["fine_groups"] for r in s])),
                 fine_recovered=int(sum(r["fine_recovered"] for r in s)),
                 fine_skeleton_recovered=int(sum(r["fine_skeleton_recovered"] for r in s)))
  for prefix in ("", "skeleton_"):
    errors = np.concatenate([r[f"{prefix}joint_errors"] for r in s]) if any(r[f"{prefix}joint_errors"] for r in s) \
        else np.zeros(0)
    types = sum((r[f"{prefix}joint_types"] for r in s), [])
    summary.update({f"{prefix}recovered": int(sum(r[f"{prefix}recovered"] for r in s)),
                    f"{prefix}exact": int(sum(r[f"{prefix}exact"] for r in s)),
                    f"{prefix}edge_accuracy": float(sum(r[f"{prefix}edges_correct"] for r in s)
                                                    / max(1, sum(r["edges"] for r in s))),
                    f"{prefix}joints": len(errors)})
    for name, sel in (("all", np.ones(len(errors), bool)), ("revolute", np.array([t == "revolute" for t in types])),
                      ("prismatic", np.array([t == "prismatic" for t in types]))):
      e = errors[sel] if len(errors) else errors
      summary[f"{prefix}joint_error_{name}"] = dict(
          count=int(len(e)), median=float(np.median(e)) if len(e) else None,
          p90=float(np.percentile(e, 90)) if len(e) else None,
          within_5pct=float(np.mean(e <= 0.05)) if len(e) else None,
          within_10pct=float(np.mean(e <= 0.10)) if len(e) else None)
  if key.startswith("oracle"):
    tree = np.array([r["tree_topk_error"] for r in s])
    flat = np.array([r["flat_topk_error"] for r in s])
    summary.update(tree_topk_error_median=float(np.median(tree)), tree_topk_error_max=float(tree.max()),
                   flat_topk_error_median=float(np.median(flat)), flat_topk_error_max=float(flat.max()),
                   tree_minus_flat_max=float((tree - flat).max()),
                   mean_flat_bones=float(np.mean([r["flat_bones"] for r in s])),
                   unweighted_bones=int(sum(r["unweighted_bones"] for r in s)),
                   heads_outside_box=int(sum(r["heads_outside_box"] for r in s)))
  return summary


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--objects", type=int, default=64)
  parser.add_argument("--frames", type=int, default=24)
  parser.add_argument("--components", type=int, default=12, help="the oracle's J (the root included)")
  parser.add_argument("--iters", type=int, default=100, help="the oracle's Adam steps")
  parser.add_argument("--mass-fractions", default="0.001", help="other values of RigConfig.min_mass_fraction to "
                      "build the oracle's rigs with (comma-separated), beside the default")
  parser.add_argument("--tolerances", default="0.002", help="other values of RigConfig.blend_tolerance to build the "
                      "oracle's rigs with (comma-separated), beside the default")
  parser.add_argument("--part-tolerances", default="0,0.02", help="other values of RigConfig.part_tolerance to "
                      "build the oracle's rigs with (comma-separated), beside the default")
  parser.add_argument("--name", default="rig_recovery")
  parser.add_argument("--results-dir", default=os.path.join(os.path.dirname(__file__), "results"))
  args = parser.parse_args(argv)
  cfg = rig_lib.RigConfig()
  configs = {"default": cfg}
  for value in filter(None, args.mass_fractions.split(",")):
    configs[f"mass_{value}"] = dataclasses.replace(cfg, min_mass_fraction=float(value))
  for value in filter(None, args.tolerances.split(",")):
    configs[f"tolerance_{value}"] = dataclasses.replace(cfg, blend_tolerance=float(value))
  for value in filter(None, args.part_tolerances.split(",")):
    configs[f"part_{value}"] = dataclasses.replace(cfg, part_tolerance=float(value))
  rows = []
  with tempfile.TemporaryDirectory() as tmp:
    for seed in range(args.objects):
      rows.append(run_object(seed, args, configs, tmp))
      r = rows[-1]["oracle"]
      print(f"object {seed}: {r['parts']} parts, {r['groups']} groups, {r['bones']} bones, recovered "
            f"{r['recovered']}, truth-built recovered {rows[-1]['truth']['recovered']}, fit "
            f"{rows[-1]['fit_seconds']:.1f} s", file=sys.stderr, flush=True)
  keys = ["oracle"] + [f"oracle_{k}" for k in configs if k != "default"] + ["truth"]
  results = dict(command=command_line("experiments/rig_recovery.py", argv), rig_config=dataclasses.asdict(cfg),
                 oracle_config=dict(num_components=args.components, num_iters=args.iters), frames=args.frames,
                 **{k: summarize(rows, k) for k in keys}, objects=rows)
  lines = [f"# Rig recovery on {args.objects} procedural objects", "", f"`{results['command']}`", "",
           f"Oracle: {args.components} components, {args.iters} Adam steps; {args.frames} frames; "
           f"rig thresholds {results['rig_config']}.", "",
           "The true tree: the generator's parts, a joint contracted where one motion for child and parent keeps "
           "their vertices within the rig's `part_tolerance` of the diagonal (the builder's definition of a part; "
           "`groups`); the finer tree of the blend's budget (`blend_tolerance`, 0.1%) beside it. Strict: every bone "
           "labelled by the group its weights overlap most. Skeleton: the minor bones (leaves kept only for the "
           "blend, `Rig.minor`) take their parent's label.", "",
           "| components from | tree recovered (strict / skeleton) | one bone per group (strict / skeleton) | parent "
           "right (strict / skeleton) | skeleton joints within 5% / 10% of the diagonal | median joint error | p90 | "
           "mean parts / groups / bones (minor) | the finer tree recovered (strict / skeleton; mean groups) |",
           "|---|---|---|---|---|---|---|---|---|"]
  for key in keys:
    s = results[key]
    j = s["skeleton_joint_error_all"]
    lines.append(f"| {key} | {s['recovered']}/{s['objects']} / {s['skeleton_recovered']}/{s['objects']} | "
                 f"{s['exact']}/{s['objects']} / {s['skeleton_exact']}/{s['objects']} | "
                 f"{100 * s['edge_accuracy']:.1f}% / {100 * s['skeleton_edge_accuracy']:.1f}% | "
                 f"{100 * (j['within_5pct'] or 0):.0f}% / {100 * (j['within_10pct'] or 0):.0f}% ({j['count']} joints) | "
                 f"{100 * (j['median'] or 0):.2f}% | {100 * (j['p90'] or 0):.2f}% | "
                 f"{s['mean_parts']:.1f} / {s['mean_groups']:.1f} / {s['mean_bones']:.1f} "
                 f"({s['mean_minor_bones']:.1f}) | {s['fine_recovered']}/{s['objects']} / "
                 f"{s['fine_skeleton_recovered']}/{s['objects']}; {s['mean_fine_groups']:.1f} |")
  lines += ["", "| joint type (oracle, skeleton) | joints | median error | p90 | within 5% |", "|---|---|---|---|---|"]
  for name in ("revolute", "prismatic"):
    j = results["oracle"][f"skeleton_joint_error_{name}"]
    if j["count"]:
      lines.append(f"| {name} | {j['count']} | {100 * j['median']:.2f}% | {100 * j['p90']:.2f}% | "
                   f"{100 * j['within_5pct']:.0f}% |")
  lines += ["", "| components from | tree export error median / max | flat export error median / max | largest tree - "
            "flat (one object) | bones tree / flat | bones without weights | heads outside the box |",
            "|---|---|---|---|---|---|---|"]
  for key in keys[:-1]:
    o = results[key]
    lines.append(f"| {key} | {100 * o['tree_topk_error_median']:.3f}% / {100 * o['tree_topk_error_max']:.3f}% | "
                 f"{100 * o['flat_topk_error_median']:.3f}% / {100 * o['flat_topk_error_max']:.3f}% | "
                 f"{100 * o['tree_minus_flat_max']:+.3f}% | "
                 f"{o['mean_bones']:.1f} / {o['mean_flat_bones']:.1f} | {o['unweighted_bones']} | "
                 f"{o['heads_outside_box']} |")
  o = results["oracle"]
  lines += ["", f"Top-4 export error vs the exact blend of the oracle's components (fraction of the diagonal): tree "
            f"median {100 * o['tree_topk_error_median']:.3f}%, max {100 * o['tree_topk_error_max']:.3f}%; flat median "
            f"{100 * o['flat_topk_error_median']:.3f}%, max {100 * o['flat_topk_error_max']:.3f}% "
            f"({o['mean_bones']:.1f} tree bones vs {o['mean_flat_bones']:.1f} flat bones on average). "
            f"Bones without weighted vertices: {o['unweighted_bones']}; heads outside the bounding box: "
            f"{o['heads_outside_box']}.", "", "The oracle's rig of object 0:", "", "```", rows[0]["oracle_tree_text"],
            "```"]
  write_table(args.results_dir, args.name, results, lines)
  return 0


if __name__ == "__main__":
  run_cli(main)
