"""The periodic-evaluation metrics of several training runs at one step, as a JSON file and a markdown table.

  .venv/bin/python experiments/ablation_table.py --step 600 --name demo_ablations \
      recipe=workdirs/demo no_contrastive=workdirs/demo_no_contrastive vertex_offsets=workdirs/demo_vertex_offsets

Each run's `metrics.jsonl` is read for its `eval` row at `--step` (the held-out split of its training data,
`data.eval_examples` examples); runs of one table should share the data, the schedule and the step, so that
they differ only by the change each one makes.
"""

from __future__ import annotations

import argparse
import json
import os

from blarm_jax.errors import UserError, run_cli
from tables import command_line, parse_runs, write_table

COLUMNS = (("l2", "Vtx L2 box"), ("l2_static", "static Vtx L2 box"), ("cd_motion", "CD-Motion box"),
           ("cd_motion_static", "static CD-Motion box"), ("lat_per_vtx", "Lat./Vtx"), ("lat_per_shape", "Lat./Shape"))


def eval_row(workdir: str, step: int) -> dict:
  path = os.path.join(workdir, "metrics.jsonl")
  try:
    with open(path) as f:
      for line in f:
        row = json.loads(line)
        if row.get("split") == "eval" and row.get("step") == step:
          return row
  except (OSError, json.JSONDecodeError) as e:
    raise UserError(f"not a readable training log ({e.__class__.__name__}: {e})", path) from None
  raise UserError(f"no eval row at step {step}", path)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("runs", nargs="+", help="name=workdir")
  p.add_argument("--step", type=int, required=True)
  p.add_argument("--name", default="ablations")
  p.add_argument("--results-dir", default=os.path.join("experiments", "results"))
  args = p.parse_args(argv)
  rows = {}
  for name, workdir in parse_runs(args.runs):
    config_path = os.path.join(workdir, "config.json")
    try:
      with open(config_path) as f:
        config = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
      raise UserError(f"not a training workdir's config ({e.__class__.__name__})", config_path) from None
    rows[name] = {"workdir": workdir, "metrics": eval_row(workdir, args.step),
                  "representation": config["system"]["model"]["representation"],
                  "con_weight": config["loss"]["con_weight"]}
  results = {"step": args.step, "command": command_line("experiments/ablation_table.py", argv),
             "runs": rows}
  lines = [f"# {args.name}", "", f"Periodic evaluation at step {args.step} (held-out split, unit box of each "
           "window's first frame; '-' = not computed by that run). Made by `" + results["command"] + "`.", "",
           "| run | representation | lambda_con | " + " | ".join(c for _, c in COLUMNS) + " |",
           "|---|---|---|" + "---|" * len(COLUMNS)]
  for name, row in rows.items():
    m = row["metrics"]
    cells = [f"{m[k]:.4g}" if k in m else "-" for k, _ in COLUMNS]
    lines.append(f"| {name} | {row['representation']} | {row['con_weight']:g} | " + " | ".join(cells) + " |")
  write_table(args.results_dir, args.name, results, lines)
  return 0


if __name__ == "__main__":
  run_cli(main)
