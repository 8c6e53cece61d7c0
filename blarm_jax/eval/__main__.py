"""`python -m blarm_jax.eval`: the benchmark (see `blarm_jax.eval.benchmark`).

  # Score any method's outputs laid out as ActionBench does:
  python -m blarm_jax.eval score --gt GT --pred PRED --out results.json
  # The benchmark set end to end (static, oracle, our model), tables in experiments/results/:
  python -m blarm_jax.eval run --inputs ../shared/data/gltf --synthetic 16 --name bench_gltf_synth

The protocol's sizes default to ActionBench's (100,000 points, 10,000-point ICP, 200 iterations); its ICP takes
hours per sequence on a CPU, where `--icp-points 256` (metrics.CPU_PROTOCOL) is the practical setting. `--quick`
shrinks everything for smoke tests (its numbers mean little).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
import dataclasses
import json
import os
import shlex
import sys

from blarm_jax import compile_cache
from blarm_jax.errors import UserError, run_cli
from blarm_jax.eval import benchmark, metrics
from blarm_jax.fit.stage import SECOND_STARTS
from blarm_jax.io import atomic
from blarm_jax.model_io import DEFAULT_VIEWS
from blarm_jax.render.camera import check_band


def _positive(kind):
  def parse(text: str):
    value = kind(text)
    if value <= 0:
      raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value
  return parse


def _add_protocol(p: argparse.ArgumentParser) -> None:
  g = p.add_argument_group("protocol (defaults: ActionBench's)")
  g.add_argument("--points", type=_positive(int), default=None, help="surface points per predicted frame and of "
                                                                     "the ground truth (default 100000)")
  g.add_argument("--icp-points", type=_positive(int), default=None, help="ICP subset size (default 10000; 256 is "
                                                                         "practical on a CPU)")
  g.add_argument("--icp-iters", type=_positive(int), default=None, help="ICP Adam iterations (default 200)")
  g.add_argument("--queries", type=_positive(int), default=None, help="chamfer query points per side "
                                                                      "(default 10000)")
  g.add_argument("--quick", action="store_true", help="tiny sizes for smoke tests (flags given explicitly win)")


def _protocol(args):
  base = benchmark.QUICK_PROTOCOL if args.quick else metrics.Protocol()
  overrides = {k: v for k, v in (("num_samples", args.points), ("icp_points", args.icp_points),
                                 ("icp_iters", args.icp_iters), ("num_queries", args.queries)) if v is not None}
  return dataclasses.replace(base, **overrides)


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(prog="python -m blarm_jax.eval", description=__doc__.split("\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter,
                              epilog="Errors print one line and exit with status 2.")
  sub = p.add_subparsers(dest="command", required=True)
  s = sub.add_parser("score", help="score GT/<uid>/surfaces.npy against PRED/<uid>/mesh_*.glb")
  s.add_argument("--gt", required=True, help="folder of <uid>/surfaces.npy, (T, V, 6) xyz + normal")
  s.add_argument("--pred", required=True, help="folder of <uid>/mesh_00.glb, mesh_01.glb, ... (naturally sorted)")
  s.add_argument("--out", default=None, help="write the per-uid and mean scores to this JSON file")
  _add_protocol(s)
  r = sub.add_parser("run", help="run static / oracle / our model on animated meshes and write result tables")
  r.add_argument("--inputs", nargs="*", default=[], help="animated glTF files, sequence .npz files or folders")
  r.add_argument("--synthetic", type=int, default=0, help="procedural objects of the test split to add")
  r.add_argument("--synthetic-seed", type=int, default=None, help="seed of the first (default 2000000: disjoint "
                                                                  "from training's seeds)")
  r.add_argument("--frames", type=int, default=16, help="frames per window (default 16)")
  r.add_argument("--fps", type=_positive(float), default=24.0, help="rate at which glTF clips are sampled")
  r.add_argument("--all-windows", action="store_true", help="every window at a stride of --frames (default: the "
                                                            "first window of each clip)")
  r.add_argument("--max-windows", type=_positive(int), default=4, help="windows per clip at most (--all-windows)")
  r.add_argument("--checkpoint", default=None, help="our model: bundle folder or training workdir (default: the "
                                                    "bundled model; skipped with a note if there is none)")
  r.add_argument("--no-model", action="store_true", help="run the baselines only")
  r.add_argument("--offsets-checkpoint", default=None, help="a per-vertex-offset model to run as well")
  r.add_argument("--oracle-components", type=int, default=None, help="J of the oracle (default: the model's J, "
                                                                     "else 32)")
  r.add_argument("--oracle-iters", type=int, default=None, help="oracle Adam iterations (default 1000, quick 100)")
  r.add_argument("--oracle-init", choices=("kmeans", "random"), default="kmeans")
  r.add_argument("--view-seed", type=int, default=0, help="seed of the rendered viewpoints")
  r.add_argument("--azimuth", type=float, nargs=2, default=None, metavar=("MIN", "MAX"),
                 help="band of camera azimuths in degrees (default: the model's training band)")
  r.add_argument("--elevation", type=float, nargs=2, default=None, metavar=("MIN", "MAX"),
                 help="band of camera elevations in degrees (default: the model's training band)")
  r.add_argument("--fit", action="store_true", help="also the fitting methods: model+fit (estimated camera), "
                 "model+fit known camera, static+fit, global oracle, articulation oracle, truth (videos at 256 px "
                 "with masks)")
  r.add_argument("--fit-sequential", action="store_true", help="with --fit: the fits also articulate frame by "
                 "frame from no motion (a third candidate of the choice; off by default: docs/FITTING.md)")
  r.add_argument("--fit-turns-margin", type=float, default=None, metavar="M",
                 help="with --fit: the choice keeps the articulation from the turns over the one from no motion "
                 "only where its image terms are lower by more than M of its own (default: the stage's, "
                 "docs/FITTING.md)")
  r.add_argument("--fit-restarts", type=int, default=0, metavar="N",
                 help="with --fit: N more articulations from the turns, each with its own seed, among the choice's "
                 "candidates (off by default: docs/FITTING.md)")
  r.add_argument("--fit-second-start", choices=SECOND_STARTS, default=None,
                 help="with --fit: the articulation's second start, no motion ('static') or no motion with the "
                 "parts turned where the silhouette gains ('turned_static'; default: the stage's, "
                 "docs/FITTING.md)")
  r.add_argument("--fit-proxy", default=None, metavar="MAX:SIZE",
                 help="with --fit: a welded mesh of more than MAX vertices is fitted through a simplified proxy of "
                 "at most SIZE (0:0: never; default: the stage's, docs/FITTING.md)")
  r.add_argument("--fit-shading-crease", type=float, default=None, metavar="DEG",
                 help="with --fit: the articulation's shading term uses only surface points whose 3x3 pixels in "
                 "frame 0 show faces within DEG degrees of their own (0: all; default: the stage's, docs/FITTING.md)")
  r.add_argument("--fit-steps", type=int, default=None, metavar="N",
                 help="with --fit: optimizer steps of each articulation of all frames (default: the stage's)")
  r.add_argument("--name", default="benchmark", help="results file name (without extension)")
  r.add_argument("--results-dir", default=os.path.join("experiments", "results"))
  r.add_argument("--export", default=None, metavar="DIR", help="also write gt/, inputs/ (mesh + video) and one "
                                                               "<method>/ folder of mesh_XX.glb per uid (for score)")
  _add_protocol(r)
  return p


def main(argv: Sequence[str] | None = None) -> int:
  argv = list(sys.argv[1:] if argv is None else argv)
  args = build_parser().parse_args(argv)

  protocol = _protocol(args)
  if args.command == "score":
    results = benchmark.score_folders(args.gt, args.pred, protocol)
    print(benchmark.score_report(results))
    if args.out:
      if not os.path.isdir(os.path.dirname(os.path.abspath(args.out))):
        raise UserError("its folder does not exist", args.out)
      atomic.write_text(args.out, json.dumps(results, indent=1))
    return 0
  if args.synthetic < 0:
    raise UserError(f"--synthetic must be >= 0, got {args.synthetic}")
  if args.fit_sequential and not args.fit:
    raise UserError("--fit-sequential needs --fit")
  if args.fit_restarts and not args.fit:
    raise UserError("--fit-restarts needs --fit")
  if args.fit_restarts < 0:
    raise UserError(f"--fit-restarts must be >= 0, got {args.fit_restarts}")
  if args.fit_second_start is not None and not args.fit:
    raise UserError("--fit-second-start needs --fit")
  fit_proxy = None
  if args.fit_proxy is not None:
    if not args.fit:
      raise UserError("--fit-proxy needs --fit")
    try:
      fit_proxy = tuple(int(n) for n in args.fit_proxy.split(":"))
    except ValueError:
      fit_proxy = ()
    if len(fit_proxy) != 2 or min(fit_proxy) < 0:
      raise UserError(f"--fit-proxy must be MAX:SIZE, two counts >= 0, got {args.fit_proxy!r}")
  if args.fit_shading_crease is not None and not (args.fit and 0 <= args.fit_shading_crease < 90):
    raise UserError("--fit-shading-crease needs --fit" if not args.fit else
                    f"--fit-shading-crease must be in [0, 90) degrees, got {args.fit_shading_crease}")
  if args.fit_steps is not None and not (args.fit and 0 <= args.fit_steps <= 100_000):
    raise UserError("--fit-steps needs --fit" if not args.fit else
                    f"--fit-steps must lie in [0, 100000], got {args.fit_steps}")
  if args.fit_turns_margin is not None and not args.fit:
    raise UserError("--fit-turns-margin needs --fit")
  if args.fit_turns_margin is not None and not args.fit_turns_margin >= 0:
    raise UserError(f"--fit-turns-margin must be >= 0, got {args.fit_turns_margin}")
  if args.oracle_components is not None and args.oracle_components < 2:
    raise UserError(f"--oracle-components must be at least 2, got {args.oracle_components}")
  oracle_iters = args.oracle_iters if args.oracle_iters is not None else (
      benchmark.QUICK_ORACLE_ITERS if args.quick else None)
  if oracle_iters is not None and oracle_iters < 0:
    raise UserError(f"--oracle-iters must be >= 0, got {oracle_iters}")
  views = None
  if args.azimuth is not None or args.elevation is not None:
    views = dict(DEFAULT_VIEWS)
    for flag, key, band in (("--azimuth", "azimuth_deg", args.azimuth),
                            ("--elevation", "elevation_deg", args.elevation)):
      if band is not None:
        views[key] = check_band(flag, band)
  settings = benchmark.RunSettings(
      inputs=tuple(args.inputs), synthetic=args.synthetic,
      synthetic_seed=benchmark.SYNTHETIC_TEST_SEED if args.synthetic_seed is None else args.synthetic_seed,
      num_frames=args.frames, fps=args.fps, all_windows=args.all_windows, max_windows=args.max_windows,
      checkpoint=args.checkpoint, use_model=not args.no_model, offsets_checkpoint=args.offsets_checkpoint,
      oracle_components=args.oracle_components, oracle_iters=oracle_iters, oracle_init=args.oracle_init,
      protocol=protocol, view_seed=args.view_seed, views=views, name=args.name,
      results_dir=args.results_dir, export_dir=args.export, fit=args.fit, fit_sequential=args.fit_sequential,
      fit_turns_margin=args.fit_turns_margin, fit_restarts=args.fit_restarts,
      fit_second_start=args.fit_second_start, fit_proxy=fit_proxy, fit_shading_crease=args.fit_shading_crease,
      fit_steps=args.fit_steps,
      command="python -m blarm_jax.eval " + shlex.join(argv))
  if args.no_model and args.checkpoint:
    raise UserError("--no-model and --checkpoint contradict each other")
  benchmark.run_benchmark(settings)
  return 0


if __name__ == "__main__":
  compile_cache.enable()
  run_cli(main)
