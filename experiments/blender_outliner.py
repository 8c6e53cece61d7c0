"""Blender's reading of a tree-rig GLB: the vertices its glTF importer evaluates, and its Outliner of the bones.

  .venv/bin/python experiments/blender_outliner.py --glb out/demo/animated_skinned.glb \
      --png docs/images/demo_rig_outliner.png

Runs Blender (`blender` on PATH; under `xvfb-run` for the screenshot, in background mode without one) with this
same file as its script. Inside Blender: the factory-settings scene emptied, the GLB imported by Blender's own glTF importer
(bone heuristic BLENDER: the file's bones already point along +Y), the scene at the file's frame rate, and at a few
animation keys the vertices of the skinned mesh as Blender's depsgraph evaluates them (armature modifier), written
to an npz with the vertices of the rest pose; then, with `--png`, a screen with one Outliner showing the armature's
bones fully expanded, captured by `screen.screenshot_area`. Back in the project's Python: Blender's vertices (Z-up,
back to glTF's Y-up) matched to the file's by rest position, and compared with what the glTF spec's skinning formula
computes from the file at the same keys (node hierarchy, inverse bind matrices, JOINTS/WEIGHTS). The largest
distance is printed as a fraction of the bounding-box diagonal: it should be float32 rounding, well below the
export's own top-k error.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np

# ----------------------------------------------------------------------------------------------- inside Blender


def _blender_main(args) -> None:  # pragma: no cover - runs in Blender's Python
  import bpy

  if "bool" not in np.__dict__:  # Blender 3.4's glTF importer still uses np.bool, which NumPy 1.24 removed
    np.bool = bool
  for obj in list(bpy.data.objects):  # the factory scene's cube, camera and light
    bpy.data.objects.remove(obj)
  bpy.context.scene.render.fps = int(round(args.fps))
  bpy.context.scene.render.fps_base = round(args.fps) / args.fps
  bpy.ops.import_scene.gltf(filepath=args.glb, bone_heuristic="BLENDER")
  meshes = [o for o in bpy.context.scene.objects if o.type == "MESH"]
  armatures = [o for o in bpy.context.scene.objects if o.type == "ARMATURE"]
  if len(meshes) != 1 or len(armatures) != 1:
    raise RuntimeError(f"expected one mesh and one armature, got {len(meshes)} and {len(armatures)}")
  mesh, armature = meshes[0], armatures[0]
  action = armature.animation_data.action
  first, last = action.frame_range
  keys = [int(k) for k in args.keys.split(",")]
  step = (last - first) / max(1, args.num_keys - 1)

  def evaluated() -> np.ndarray:
    depsgraph = bpy.context.evaluated_depsgraph_get()
    data = mesh.evaluated_get(depsgraph).to_mesh()
    co = np.empty(3 * len(data.vertices))
    data.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    world = np.array(mesh.matrix_world)
    mesh.evaluated_get(depsgraph).to_mesh_clear()
    return co @ world[:3, :3].T + world[:3, 3]

  posed = []
  for k in keys:
    frame = first + k * step
    bpy.context.scene.frame_set(int(np.floor(frame)), subframe=float(frame - np.floor(frame)))
    posed.append(evaluated())
  armature.data.pose_position = "REST"
  bpy.context.view_layer.update()
  rest = evaluated()
  armature.data.pose_position = "POSE"
  bones = [(b.name, b.parent.name if b.parent else "") for b in armature.data.bones]
  np.savez(args.npz, keys=np.array(keys), posed=np.stack(posed), rest=rest, frame_range=np.array([first, last]),
           bones=np.array(json.dumps(bones)), version=np.array(bpy.app.version_string))
  if not args.png:
    return

  window = bpy.context.window_manager.windows[0]
  screen = window.screen
  area = max(screen.areas, key=lambda a: a.width * a.height)
  area.type = "OUTLINER"
  space = area.spaces.active
  space.display_mode = "VIEW_LAYER"
  space.use_filter_object_mesh = False  # the armature's own tree only (its bones, not the mesh's vertex groups)
  space.use_filter_children = True
  region = next(r for r in area.regions if r.type == "WINDOW")
  # Other areas out of the way: Outliners too, so that the window shows nothing else.
  for other in list(screen.areas):
    if other != area:
      other.type = "OUTLINER"
  # The Outliner builds its tree when it draws: open one level per redraw (the armature object, its data, then the
  # bones level by level), then capture.
  levels = [len(armature.data.bones) + 3]

  def step():
    with bpy.context.temp_override(window=window, screen=screen, area=area, region=region):
      if levels[0] > 0:
        bpy.ops.outliner.show_one_level(open=True)
        area.tag_redraw()
        levels[0] -= 1
        return 0.2
      bpy.ops.screen.screenshot_area(filepath=args.png)
    bpy.ops.wm.quit_blender()
    return None

  bpy.app.timers.register(step, first_interval=1.0)


# ----------------------------------------------------------------------------------------------- the project's side


def spec_skinning(path: str, key_indices) -> tuple[np.ndarray, np.ndarray]:
  """Rest positions (V, 3) and vertices (len(keys), V, 3) of a skinned GLB at animation keys, by the glTF spec's
  formula (node hierarchy TRS, v' = sum_j w_j jointWorld_j IBM_j v over every JOINTS_n/WEIGHTS_n set)."""
  import pygltflib
  from scipy.spatial.transform import Rotation

  gltf = pygltflib.GLTF2().load(str(path))
  blob = gltf.binary_blob()
  sizes = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}
  dtypes = {5126: "<f4", 5121: "u1", 5123: "<u2"}

  def accessor(index):
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    width = sizes[acc.type]
    dtype = np.dtype(dtypes[acc.componentType])
    stride = view.byteStride or width * dtype.itemsize
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    rows = [np.frombuffer(blob, dtype, width, start + i * stride) for i in range(acc.count)]
    return np.stack(rows).astype(np.float64)

  anim = gltf.animations[0]
  channels = [(ch.target.node, ch.target.path, accessor(anim.samplers[ch.sampler].output)) for ch in anim.channels]
  parent = {c: i for i, n in enumerate(gltf.nodes) for c in n.children}
  skin = gltf.skins[0]
  ibm = accessor(skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
  attrs = gltf.meshes[0].primitives[0].attributes
  pos = accessor(attrs.POSITION)
  sets = []
  s = 0
  while getattr(attrs, f"JOINTS_{s}", None) is not None:
    sets.append((accessor(getattr(attrs, f"JOINTS_{s}")).astype(int), accessor(getattr(attrs, f"WEIGHTS_{s}"))))
    s += 1
  out = []
  for key in key_indices:
    trs = {i: [np.array(n.translation or [0, 0, 0], float), np.array(n.rotation or [0, 0, 0, 1], float)]
           for i, n in enumerate(gltf.nodes)}
    for node, target, values in channels:
      trs[node][0 if target == "translation" else 1] = values[key]

    def world(i):
      local = np.eye(4)
      local[:3, :3] = Rotation.from_quat(trs[i][1] / np.linalg.norm(trs[i][1])).as_matrix()
      local[:3, 3] = trs[i][0]
      return world(parent[i]) @ local if i in parent else local

    mats = np.stack([world(j) @ ibm[n] for n, j in enumerate(skin.joints)])
    verts = np.zeros_like(pos)
    for joints, weights in sets:
      for c in range(joints.shape[1]):
        m = mats[joints[:, c]]
        verts += weights[:, c, None] * (np.einsum("vij,vj->vi", m[:, :3, :3], pos) + m[:, :3, 3])
    out.append(verts)
  return pos, np.stack(out)


def key_count_and_fps(path: str) -> tuple[int, float]:
  import pygltflib

  gltf = pygltflib.GLTF2().load(str(path))
  times = gltf.accessors[gltf.animations[0].samplers[0].input]
  first, last = float(times.min[0]), float(times.max[0])
  return times.count, (times.count - 1) / (last - first) if last > first else 24.0


def run_blender(glb: str, npz: str, keys, png: str | None = None, timeout: float = 300.0) -> None:
  """Runs Blender on this file: in background mode, or, for the screenshot, in a window under xvfb-run with
  preferences of its own (no splash screen) in a temporary folder."""
  num_keys, fps = key_count_and_fps(glb)
  env = dict(os.environ)
  with tempfile.TemporaryDirectory() as config:
    if png:
      env["BLENDER_USER_CONFIG"] = config
      prefs = ("import bpy; bpy.context.preferences.view.show_splash = False; "
               "bpy.context.preferences.use_preferences_save = False; bpy.ops.wm.save_userpref()")
      subprocess.run(["blender", "-b", "--python-expr", prefs], capture_output=True, env=env, timeout=timeout,
                     check=True)
      cmd = ["xvfb-run", "-a", "-s", "-screen 0 1280x1024x24", "blender", "-p", "0", "0", "560", "900"]
    else:
      cmd = ["blender", "--factory-startup", "-b"]
    cmd += ["--python", os.path.abspath(__file__), "--", "--in-blender", "--glb", os.path.abspath(glb), "--npz",
            os.path.abspath(npz), "--keys", ",".join(str(k) for k in keys), "--num-keys", str(num_keys), "--fps",
            repr(fps)] + (["--png", os.path.abspath(png)] if png else [])
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
  if done.returncode != 0 or not os.path.exists(npz) or (png and not os.path.exists(png)):
    raise RuntimeError(f"blender failed ({done.returncode}):\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")


def compare(glb: str, npz: str, reference_TxVx3: np.ndarray | None = None) -> dict:
  """Blender's vertices against the spec's skinning of the file, matched by rest position; with
  `reference_TxVx3` (the file's vertices, all keys), also against that (`max_error_reference`)."""
  from scipy.spatial import cKDTree

  with np.load(npz) as z:
    keys, posed, rest, version = z["keys"], z["posed"], z["rest"], str(z["version"])
    bones = json.loads(str(z["bones"]))
  to_gltf = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float)  # Blender's Z-up back to glTF's Y-up
  rest_g, posed_g = rest @ to_gltf.T, posed @ to_gltf.T
  pos, spec = spec_skinning(glb, keys)
  diag = float(np.linalg.norm(pos.max(0) - pos.min(0)))
  dist, match = cKDTree(pos).query(rest_g)
  err = np.linalg.norm(posed_g - spec[:, match], axis=-1)
  out = dict(blender=version, keys=[int(k) for k in keys], vertices_blender=len(rest), vertices_file=len(pos),
             rest_match_max=float(dist.max() / diag), max_error=float(err.max() / diag),
             mean_error=float(err.mean() / diag), bones=bones)
  if reference_TxVx3 is not None:
    ref = np.asarray(reference_TxVx3, np.float64)[keys][:, match]
    out["max_error_reference"] = float(np.linalg.norm(posed_g - ref, axis=-1).max() / diag)
  return out


def main(argv=None) -> int:
  argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv and argv is None else argv
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--glb", required=True)
  p.add_argument("--png", default=None, help="the Outliner's screenshot (needs xvfb-run)")
  p.add_argument("--keys", default=None, help="animation keys to compare (comma-separated; default four spread)")
  p.add_argument("--in-blender", action="store_true", help=argparse.SUPPRESS)
  p.add_argument("--npz", default=None, help=argparse.SUPPRESS)
  p.add_argument("--num-keys", type=int, default=0, help=argparse.SUPPRESS)
  p.add_argument("--fps", type=float, default=24.0, help=argparse.SUPPRESS)
  args = p.parse_args(argv)
  if args.in_blender:
    _blender_main(args)
    return 0
  if shutil.which("blender") is None:
    print("blender is not on PATH", file=sys.stderr)
    return 2
  num_keys, _ = key_count_and_fps(args.glb)
  keys = args.keys or ",".join(str(k) for k in sorted({0, num_keys // 3, (2 * num_keys) // 3, num_keys - 1}))
  with tempfile.TemporaryDirectory() as tmp:
    npz = os.path.join(tmp, "blender.npz")
    png = None
    if args.png:
      png = os.path.join(tmp, "outliner.png")
    run_blender(args.glb, npz, [int(k) for k in keys.split(",")], png)
    result = compare(args.glb, npz)
    if args.png:
      _save_cropped(png, args.png)
  print(f"Blender {result['blender']}: {len(result['bones'])} bones; vertices at keys {result['keys']} vs the "
        f"spec's skinning of the file: max {100 * result['max_error']:.2g}%, mean {100 * result['mean_error']:.2g}% "
        f"of the diagonal ({result['vertices_blender']} Blender vertices, {result['vertices_file']} in the file)")
  for name, parent in result["bones"]:
    print(f"  {name}  (parent {parent or '-'})")
  return 0


def _save_cropped(src: str, dst: str) -> None:
  """The screenshot cropped to the Outliner's rows (down to the last line of light text, right to its end) and
  written as a PNG."""
  from PIL import Image

  image = Image.open(src).convert("RGB")
  text = np.asarray(image).astype(int).min(axis=-1) > 150  # the theme's light text and icons on dark rows
  rows, cols = np.flatnonzero(text.any(1)), np.flatnonzero(text.any(0))
  if rows.size and cols.size:
    image = image.crop((0, 0, min(image.width, cols.max() + 16), min(image.height, rows.max() + 12)))
  os.makedirs(os.path.dirname(os.path.abspath(dst)), exist_ok=True)
  image.save(dst, optimize=True)


if __name__ == "__main__":
  code = main()
  if "bpy" not in sys.modules:  # inside Blender the script returns to it (its timer takes the screenshot)
    sys.exit(code)
