"""Frames per second of the headless renderer on a 5k-face mesh, one context reused throughout.

The mesh is an icosphere with 5,120 faces whose vertices wobble every frame (so every frame uploads new
positions and, for smooth shading, new normals). Each configuration renders `--frames` frames through
`render_sequence` after a warm-up call, `--repeats` times; the best and median rates are reported. The default
configuration is the library's: 256 px, 4x MSAA, smooth shading, RGB + mask. The CPU load average is recorded
before and after, because the cores are shared and the rates fall when other work runs; the CPU time per
frame (all threads of this process) depends less on that load.

It also times the driver's part alone ("driver floor"): the same mesh, uploaded once, drawn with flat shading,
resolved and read back every frame, with no per-frame uploads, normals or copies: what the driver costs before
any of our per-frame work (on Mesa's llvmpipe, where 4x MSAA's rasterization and resolve dominate).

  .venv/bin/python experiments/bench/render_speed.py   # writes experiments/results/render_speed.json
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import time

import numpy as np
import trimesh

from blarm_jax.io.atomic import write_text
from blarm_jax.render import camera, renderer

RESULTS = pathlib.Path(__file__).resolve().parents[1] / "results" / "render_speed.json"

CONFIGS = [  # (name, render_sequence options)
    ("256px msaa4 smooth (default)", dict(width=256, samples=4, shading="smooth")),
    ("256px msaa4 flat", dict(width=256, samples=4, shading="flat")),
    ("256px no-aa smooth", dict(width=256, samples=0, shading="smooth")),
    ("256px no-aa flat", dict(width=256, samples=0, shading="flat")),
    ("256px msaa4 smooth +depth", dict(width=256, samples=4, shading="smooth", return_depth=True)),
    ("512px msaa4 smooth", dict(width=512, samples=4, shading="smooth")),
]


def wobbling_sphere(num_frames: int) -> tuple[np.ndarray, np.ndarray]:
  """(T, V, 3) vertices of a 5,120-face icosphere under a travelling radial wave, and its faces."""
  mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
  rest_Vx3 = np.asarray(mesh.vertices)
  phase_T = np.linspace(0.0, 2 * np.pi, num_frames, endpoint=False)
  radial_TxV = 1.0 + 0.1 * np.sin(4 * rest_Vx3[None, :, 1] * np.pi + phase_T[:, None])
  return (rest_Vx3[None] * radial_TxV[..., None]).astype(np.float32), np.asarray(mesh.faces, np.int32)


def measure(verts_TxVx3, faces_Fx3, cameras, options: dict, repeats: int) -> dict:
  renderer.render_sequence(verts_TxVx3[:4], faces_Fx3, cameras[:4], **options)  # warm-up: programs, targets
  rates, cpu_ms = [], []
  for _ in range(repeats):
    start, start_cpu = time.perf_counter(), time.process_time()
    renderer.render_sequence(verts_TxVx3, faces_Fx3, cameras, **options)
    rates.append(len(verts_TxVx3) / (time.perf_counter() - start))
    # CPU time of all threads (the rasterizer's included) varies less with other load than wall time does.
    cpu_ms.append(1000.0 * (time.process_time() - start_cpu) / len(verts_TxVx3))
  return {"fps_best": round(max(rates), 1), "fps_median": round(float(np.median(rates)), 1),
          "fps_all": [round(r, 1) for r in rates], "cpu_ms_per_frame_min": round(min(cpu_ms), 3)}


def driver_floor(verts_TxVx3, faces_Fx3, cameras, samples: int, repeats: int) -> dict:
  """ms per frame of clear + draw + resolve + read-back of one 256 px frame, the geometry uploaded once."""
  rend = renderer.default_renderer()
  ctx = rend.ctx
  with ctx:
    targets = rend._get_targets(256, 256, samples, False)  # pylint: disable=protected-access
    fbo = targets.multisampled if targets.multisampled is not None else targets.resolved
    program = rend._program(False, False)  # pylint: disable=protected-access
    colors = np.full((verts_TxVx3.shape[1], 3), 180, np.uint8)
    buffers = [ctx.buffer(faces_Fx3.astype(np.int32).tobytes()), ctx.buffer(verts_TxVx3[0].tobytes()),
               ctx.buffer(colors.tobytes())]
    vao = ctx.vertex_array(program, [(buffers[1], "3f", "in_pos"), (buffers[2], "3f1", "in_color")],
                           index_buffer=buffers[0], index_element_size=4)
    program["u_ambient"].value, program["u_diffuse"].value = 0.35, 0.65
    program["u_light_eye"].value = (0.0, 0.0, 1.0)
    ctx.enable(ctx.DEPTH_TEST)
    views = [(c.view_4x4.T.astype(np.float32).tobytes(), c.projection(1.0).T.astype(np.float32).tobytes())
             for c in cameras]
    per_frame = []
    for _ in range(repeats + 1):  # the first pass warms up
      start = time.perf_counter()
      for view, proj in views:
        fbo.use()
        fbo.clear(1.0, 1.0, 1.0, 0.0, depth=1.0)
        program["u_view"].write(view)
        program["u_proj"].write(proj)
        vao.render()
        if fbo is not targets.resolved:
          ctx.copy_framebuffer(targets.resolved, fbo)
        targets.resolved.read_into(targets.color_buffer, components=4)
      per_frame.append(1000.0 * (time.perf_counter() - start) / len(views))
    vao.release()
    for buffer in buffers:
      buffer.release()
  best = min(per_frame[1:])
  return {"ms_per_frame_best": round(best, 3), "fps_ceiling": round(1000.0 / best, 1)}


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--frames", type=int, default=240, help="frames per timed render_sequence call")
  parser.add_argument("--repeats", type=int, default=5, help="timed calls per configuration")
  parser.add_argument("--out", default=str(RESULTS), help="where to write the JSON results")
  args = parser.parse_args(argv)

  verts_TxVx3, faces_Fx3 = wobbling_sphere(args.frames)
  cameras = [camera.orbit(360.0 * t / args.frames, 20.0, 2.0) for t in range(args.frames)]
  ctx = renderer.get_context()
  load_before = os.getloadavg()
  results = {}
  for name, options in CONFIGS:
    results[name] = measure(verts_TxVx3, faces_Fx3, cameras, options, args.repeats)
    r = results[name]
    print(f"{name:30s} best {r['fps_best']:7.1f} fps  median {r['fps_median']:7.1f} fps  "
          f"cpu {r['cpu_ms_per_frame_min']:.2f} ms/frame")
  floors = {}
  for name, samples in (("256px msaa4", 4), ("256px no-aa", 0)):
    floors[name] = driver_floor(verts_TxVx3, faces_Fx3, cameras, samples, args.repeats)
    print(f"driver floor {name:18s} {floors[name]['ms_per_frame_best']:.2f} ms/frame "
          f"(ceiling {floors[name]['fps_ceiling']:.1f} fps)")
  load_after = os.getloadavg()
  report = {
      "benchmark": "render_sequence frames/s, 5,120-face icosphere, new vertices every frame, one context",
      "command": "python experiments/bench/render_speed.py " + (
          f"--frames {args.frames} --repeats {args.repeats}"),
      "faces": int(faces_Fx3.shape[0]),
      "vertices": int(verts_TxVx3.shape[1]),
      "frames_per_call": args.frames,
      "results": results,
      "driver_floor": floors,
      "gl_renderer": ctx.info.get("GL_RENDERER"),
      "gl_version": ctx.info.get("GL_VERSION"),
      "cpu_count": os.cpu_count(),
      "load_average_1_5_15_before": [round(x, 2) for x in load_before],
      "load_average_1_5_15_after": [round(x, 2) for x in load_after],
      "note": "other work on the cores lowers every rate; see the load averages",
      "platform": platform.platform(),
      "python": platform.python_version(),
  }
  write_text(args.out, json.dumps(report, indent=2) + "\n")
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
