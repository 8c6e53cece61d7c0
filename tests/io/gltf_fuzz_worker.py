"""Child process of the glTF fuzz test: mutates the shared assets with a seeded generator and loads every mutant.

Run by `test_fuzz_gltf.py` under an address-space cap. Each case ends as a loaded `Sequence` (or a first-frame
mesh), or as a `UserError`; anything else (another exception, a case past its time, an open of a file outside the
case's folder) is written to the JSON report as a failure, with the mutations that made the case.

  python gltf_fuzz_worker.py ASSET_DIR WORK_DIR REPORT --seed S --cases N [--case-seconds T] [--address-space B]
"""

from __future__ import annotations

import argparse
import base64
import copy
import json
import math
import os
import random
import resource
import shutil
import signal
import struct
import sys
import time
import traceback
import warnings

# Small, fast assets are drawn more often than the large ones.
ASSET_WEIGHTS = {
    "AnimatedMorphCube.glb": 4, "AnimatedMorphSphere/AnimatedMorphSphere.gltf": 1, "AnimatedTriangle.gltf": 4,
    "BoxAnimated.glb": 4, "CesiumMan.glb": 1, "Fox.glb": 1, "MorphPrimitivesTest/MorphPrimitivesTest.gltf": 3,
    "MorphStressTest.gltf": 1, "RiggedFigure.glb": 2, "RiggedSimple.glb": 4, "SimpleMorph/SimpleMorph.gltf": 4,
    "SimpleSkin.gltf": 4, "greenman.glb": 1,
}
# Members whose values size or address something: mutated more often than the rest.
SIZE_KEYS = {"count", "byteOffset", "byteLength", "byteStride", "bufferView", "buffer", "componentType", "type",
             "input", "output", "node", "mesh", "skin", "indices", "POSITION", "sampler", "source", "index",
             "inverseBindMatrices", "mode", "scene", "texCoord", "material", "JOINTS_0", "WEIGHTS_0", "TEXCOORD_0"}
INTERESTING = [0, 1, 2, 3, -1, 4, 7, 255, 65535, 2 ** 31 - 2, 2 ** 31 - 1, 2 ** 31, 2 ** 32, 2 ** 32 + 4, 2 ** 63,
               2 ** 64, 10 ** 30, -(2 ** 31), 1e308, -1e308, math.nan, math.inf, -math.inf, 0.5, -0.0, 5126, 5125,
               5121, "", "VEC3", "MAT4", "SCALAR", "x", None, [], {}, True, [0], [0, 0, 0], "CUBICSPLINE", "STEP"]
TIMES = [1e9, -1e9, 1e6, 3e38, -3e38, math.nan, math.inf, -math.inf, 0.0, 1e-30, 1e4, 4.0]
HOSTILE_URIS = ["../outside_secret.bin", "%2e%2e/outside_secret.bin", "..\\outside_secret.bin", "link_out.bin",
                "dir_out/outside_secret.bin", "/etc/passwd", "{outside}", "file:///etc/passwd", "https://x.y/z.bin",
                "data:application/octet-stream;base64", "data:application/octet-stream;base64,@@@",
                "data:,%ZZ", "data:application/octet-stream;base64," + "A" * 7, "a%00.bin", "", ".", "..", "sub/",
                "missing.bin", "C:\\x.bin", "\\\\server\\share\\x.bin"]


class CaseTimeout(BaseException):
  """A case ran past its time (a BaseException, so no `except Exception` in the reader swallows it)."""


def _on_alarm(signum, frame):
  raise CaseTimeout()


# ----------------------------------------------------------------------------------------------------------------
# Assets: JSON + buffers, serialized back after mutation.


class Asset:
  def __init__(self, root: str, name: str):
    self.name = name
    self.path = os.path.join(root, name)
    self.folder = os.path.dirname(self.path)
    data = open(self.path, "rb").read()
    self.is_glb = data[:4] == b"glTF"
    if self.is_glb:
      (n,) = struct.unpack("<I", data[12:16])
      self.doc = json.loads(data[20:20 + n])
      self.bin = data[20 + n + 8:]
    else:
      self.doc = json.loads(data)
      self.bin = None
    self.siblings = [f for f in os.listdir(self.folder) if f != os.path.basename(self.path)] \
        if self.folder != root else []
    self.raw = data

  def buffers(self) -> list[bytes | None]:
    """The bytes of every buffer (None where the file names one this worker does not read)."""
    out = []
    for i, b in enumerate(self.doc.get("buffers", [])):
      uri = b.get("uri")
      if uri is None:
        out.append(self.bin)
      elif uri.startswith("data:"):
        out.append(base64.b64decode(uri.partition(",")[2]))
      else:
        out.append(open(os.path.join(self.folder, uri), "rb").read())
    return out


def serialize(asset: Asset, doc: dict, buffers: list, case_dir: str, name: str) -> str:
  """Writes the mutated document (and any mutated external buffer) into the case folder; returns its path."""
  declared = doc.get("buffers")
  for b, data in zip(declared if isinstance(declared, list) else [], buffers):
    if data is None or not isinstance(b, dict):
      continue
    uri = b.get("uri")
    if isinstance(uri, str) and uri.startswith("data:"):
      b["uri"] = "data:application/octet-stream;base64," + base64.b64encode(data).decode()
    elif isinstance(uri, str) and uri in asset.siblings:
      with open(os.path.join(case_dir, uri), "wb") as f:
        f.write(data)
  text = json.dumps(doc).encode()
  extras = doc.get("extras")
  if isinstance(extras, str) and extras.startswith("DEEP"):  # nesting too deep for json.dumps to write
    depth = int(extras[4:])
    text = text.replace(json.dumps(extras).encode(), b"[" * depth + b"]" * depth)
  if asset.is_glb:
    text += b" " * (-len(text) % 4)
    blob = buffers[0] if buffers and buffers[0] is not None else (asset.bin or b"")
    blob += b"\0" * (-len(blob) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(blob), 0x004E4942) + blob
    data = struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body
  else:
    data = text
  path = os.path.join(case_dir, name)
  with open(path, "wb") as f:
    f.write(data)
  return path


# ----------------------------------------------------------------------------------------------------------------
# Mutations.


def _slots(value, trail=()):
  """Every (container, key, trail) of a JSON value."""
  out = []
  stack = [(value, trail)]
  while stack:
    node, t = stack.pop()
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
      out.append((node, k, t + (k,)))
      if isinstance(v, (dict, list)):
        stack.append((v, t + (k,)))
  return out


def _value_for(rng: random.Random, old):
  if isinstance(old, int) and not isinstance(old, bool) and rng.random() < 0.4:
    return rng.choice([old + 1, old - 1, old * 2, old * 1000, old + 2 ** 31, -old, old + 4])
  return copy.deepcopy(rng.choice(INTERESTING))


def mutate_member(rng, doc, buffers, ctx):
  slots = _slots(doc)
  sized = [s for s in slots if s[1] in SIZE_KEYS]
  container, key, trail = rng.choice(sized if sized and rng.random() < 0.7 else slots)
  container[key] = _value_for(rng, container[key])
  return f"set {'.'.join(map(str, trail))}"


def delete_member(rng, doc, buffers, ctx):
  container, key, trail = rng.choice(_slots(doc))
  if isinstance(container, dict):
    del container[key]
  else:
    container.pop(key)
  return f"delete {'.'.join(map(str, trail))}"


def grow_list(rng, doc, buffers, ctx):
  lists = [s for s in _slots(doc) if isinstance(s[0][s[1]], list) and s[0][s[1]]]
  if not lists:
    return "no list"
  container, key, trail = rng.choice(lists)
  items = container[key]
  factor = rng.choice([2, 3, 100, 10_000])
  container[key] = (items * factor)[:20_000] if rng.random() < 0.7 else items[::-1]
  return f"grow {'.'.join(map(str, trail))} x{factor}"


def hostile_uri(rng, doc, buffers, ctx):
  targets = [b for b in doc.get("buffers", []) + doc.get("images", []) if isinstance(b, dict)]
  if not targets:
    return "no uri"
  uri = rng.choice(HOSTILE_URIS).replace("{outside}", ctx["outside"])
  rng.choice(targets)["uri"] = uri
  return f"uri {uri!r}"


def key_times(rng, doc, buffers, ctx):
  """Overwrites some key times of an animation's input accessor in its buffer."""
  inputs = [s.get("input") for a in doc.get("animations", []) for s in a.get("samplers", [])]
  inputs = [i for i in inputs if isinstance(i, int) and 0 <= i < len(doc.get("accessors", []))]
  if not inputs:
    return "no key times"
  acc = doc["accessors"][rng.choice(inputs)]
  try:
    view = doc["bufferViews"][acc["bufferView"]]
    b = view["buffer"]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    data = bytearray(buffers[b])
  except (KeyError, IndexError, TypeError):
    return "key times unreachable"
  count = acc["count"]
  for _ in range(min(64, rng.choice([1, 2, count]))):
    k = rng.randrange(count) if rng.random() < 0.5 else count - 1
    value = rng.choice(TIMES) * (1 if rng.random() < 0.8 else k)
    struct.pack_into("<f", data, start + 4 * k, value if abs(value) < 3.4e38 or not math.isfinite(value) else 3e38)
  buffers[b] = bytes(data)
  if rng.random() < 0.5 and isinstance(acc.get("max"), list):
    acc["max"] = [1e9]
  return f"key times of accessor {doc['accessors'].index(acc)}"


def deep_nesting(rng, doc, buffers, ctx):
  depth = rng.choice([10, 63, 64, 65, 1000, 100_000])
  doc["extras"] = json.loads("[" * depth + "]" * depth) if depth < 500 else "DEEP%d" % depth
  return f"nesting {depth}"


def node_graph(rng, doc, buffers, ctx):
  nodes = doc.get("nodes") or [{}]
  i = rng.randrange(len(nodes))
  j = rng.randrange(len(nodes))
  if isinstance(nodes[i], dict):
    nodes[i]["children"] = list(nodes[i].get("children", [])) + [rng.choice([i, j, len(nodes), -1])]
  return f"child of node {i}"


def morph_weights(rng, doc, buffers, ctx):
  holders = [m for m in doc.get("meshes", []) + doc.get("nodes", []) if isinstance(m, dict)]
  if not holders:
    return "no weights"
  h = rng.choice(holders)
  h["weights"] = rng.choice([[math.nan], [math.inf] * 2, [1e308, -1e308], list(range(50)), [0.5], "w"])
  return "weights"


MUTATIONS = [(mutate_member, 8), (delete_member, 2), (grow_list, 2), (hostile_uri, 2), (key_times, 3),
             (deep_nesting, 1), (node_graph, 1), (morph_weights, 1)]


def raw_bytes(rng: random.Random, data: bytes) -> tuple[bytes, str]:
  """A byte-level mutation of the serialized file."""
  data = bytearray(data)
  kind = rng.choice(["flip", "truncate", "insert", "header", "chunk"])
  if kind == "flip":
    for _ in range(rng.choice([1, 4, 32])):
      data[rng.randrange(len(data))] = rng.randrange(256)
  elif kind == "truncate":
    data = data[:rng.randrange(len(data))]
  elif kind == "insert":
    at = rng.randrange(len(data))
    data[at:at] = bytes(rng.randrange(256) for _ in range(rng.choice([1, 3, 16])))
  elif kind == "header" and len(data) >= 12:
    struct.pack_into("<I", data, rng.choice([4, 8]), rng.choice([0, 1, 3, 12, 2 ** 31, 2 ** 32 - 1, len(data) + 8]))
  elif len(data) >= 20:
    struct.pack_into("<I", data, rng.choice([12, 16]), rng.choice([0, 1, 2 ** 31, 0x004E4942, len(data)]))
  return bytes(data), f"bytes {kind}"


# ----------------------------------------------------------------------------------------------------------------
# The run.


def main(argv=None) -> int:
  p = argparse.ArgumentParser()
  p.add_argument("assets")
  p.add_argument("work")
  p.add_argument("report")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--cases", type=int, default=1000)
  p.add_argument("--case-seconds", type=float, default=10.0, help="CPU seconds a case may take")
  p.add_argument("--address-space", type=int, default=None, help="bytes: RLIMIT_AS for this process")
  args = p.parse_args(argv)
  if args.address_space is not None:  # set before the reader is imported: everything it does runs under the cap
    resource.setrlimit(resource.RLIMIT_AS, (args.address_space, args.address_space))

  from blarm_jax.errors import UserError
  from blarm_jax.data.sequence import load_sequence
  from blarm_jax.io import limits
  from blarm_jax.io import mesh as mesh_io

  warnings.simplefilter("ignore")  # notes become warnings; showing them would read source files
  assets = [Asset(args.assets, name) for name in ASSET_WEIGHTS]
  weights = [ASSET_WEIGHTS[a.name] for a in assets]
  outside = os.path.join(args.work, "outside_secret.bin")
  with open(outside, "wb") as f:
    f.write(assets[0].bin or b"\0" * 4096)
  case_dirs = {}
  for a in assets:
    d = os.path.join(args.work, "case_" + os.path.basename(a.path).replace(".", "_"))
    os.makedirs(d)
    for s in a.siblings:
      shutil.copy(os.path.join(a.folder, s), d)
    os.symlink(outside, os.path.join(d, "link_out.bin"))
    os.symlink(args.work, os.path.join(d, "dir_out"))
    case_dirs[a.name] = os.path.realpath(d)
  # Warm up: every lazy import (OpenCV, PIL plugins, the Sequence class) happens before opens are watched.
  for a in assets:
    load_sequence(a.path)
  limits.check_image_size(b"not an image", "warm-up", None)

  watch = {"dir": None, "outside": []}

  def audit(event, ev_args):
    if event == "open" and watch["dir"] is not None:
      target = ev_args[0]
      if isinstance(target, int):
        return
      real = os.path.realpath(os.fsdecode(target))
      if os.path.commonpath([real, watch["dir"]]) != watch["dir"]:
        watch["outside"].append(real)

  sys.addaudithook(audit)
  # A case may take `case_seconds` of this process's CPU time (a case that is slow only because the machine is busy
  # is no hang), and 6 times that of wall time (a case blocked without computing is one).
  signal.signal(signal.SIGPROF, _on_alarm)
  signal.signal(signal.SIGALRM, _on_alarm)
  rng = random.Random(args.seed)
  counts = {"loaded": 0, "user_error": 0}
  failures = []
  began = time.perf_counter()
  for case in range(args.cases):
    asset = rng.choices(assets, weights)[0]
    doc = copy.deepcopy(asset.doc)
    buffers = asset.buffers()
    ctx = {"outside": outside}
    steps = []
    for _ in range(rng.choice([1, 1, 2, 3])):
      fn = rng.choices([m for m, _ in MUTATIONS], [w for _, w in MUTATIONS])[0]
      try:
        steps.append(fn(rng, doc, buffers, ctx))
      except (KeyError, IndexError, TypeError, ValueError, AttributeError, struct.error):
        steps.append(f"{fn.__name__} skipped")
    case_dir = case_dirs[asset.name]
    for s in asset.siblings:  # restore buffers an earlier case rewrote
      shutil.copy(os.path.join(asset.folder, s), case_dir)
    name = os.path.basename(asset.path)
    path = serialize(asset, doc, buffers, case_dir, name)
    if rng.random() < 0.15:
      data, step = raw_bytes(rng, open(path, "rb").read())
      steps.append(step)
      with open(path, "wb") as f:
        f.write(data)
    first_frame = rng.random() < 0.25
    outcome = None
    watch["dir"], watch["outside"] = case_dir, []
    signal.setitimer(signal.ITIMER_PROF, args.case_seconds)
    signal.setitimer(signal.ITIMER_REAL, 6 * args.case_seconds)
    try:
      if first_frame:
        mesh_io.load_mesh(path)
      else:
        load_sequence(path)
      outcome = "loaded"
    except UserError as e:
      outcome = "user_error"
      message = str(e)
    except CaseTimeout:
      outcome = f"took more than {args.case_seconds} s"
    except BaseException as e:  # noqa: BLE001 - any other exception is what the test looks for
      outcome = f"{type(e).__name__}: {str(e)[:300]}"
      signal.setitimer(signal.ITIMER_PROF, 0)
      signal.setitimer(signal.ITIMER_REAL, 0)
      watch["dir"] = None
      outcome += " | " + traceback.format_exc().strip().splitlines()[-3][:200]
    finally:
      signal.setitimer(signal.ITIMER_PROF, 0)
      signal.setitimer(signal.ITIMER_REAL, 0)
      watch["dir"] = None
    if outcome == "user_error" and ("\n" in message or not message.startswith(path)):
      outcome = f"UserError not one line naming the file: {message[:300]!r}"
    if watch["outside"]:
      outcome = f"opened outside the asset's folder: {sorted(set(watch['outside']))[:3]}"
    if outcome in counts:
      counts[outcome] += 1
    else:
      failures.append({"case": case, "asset": asset.name, "steps": steps, "first_frame": first_frame,
                       "outcome": outcome})
  report = {"seed": args.seed, "cases": args.cases, "seconds": time.perf_counter() - began, **counts,
            "failures": failures,
            "max_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "address_space": resource.getrlimit(resource.RLIMIT_AS)[0]}
  with open(args.report, "w") as f:
    json.dump(report, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
