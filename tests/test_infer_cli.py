"""`python -m blarm_jax.infer` as a user runs it: bad inputs give one error line and exit status 2, and leave
nothing behind; `--help` explains every option."""

from __future__ import annotations

import os

import json

import av
import cv2
import numpy as np
import pytest

import infer_testing as it
from blarm_jax.io import video as video_io


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
  root = tmp_path_factory.mktemp("cli")
  verts, faces = it.box_mesh()
  files = {"root": root, "bundle": it.make_tiny_bundle(str(root / "bundle")),
           "mesh": it.write_obj(str(root / "box.obj"), verts, faces), "video": str(root / "v.mp4")}
  video_io.write_mp4(files["video"], it.synthetic_frames(3, 32, 32), 24.0)
  # A video file whose stream has no frames: the container header only.
  files["zero_video"] = str(root / "zero.mp4")
  with av.open(files["zero_video"], mode="w", format="mp4") as container:
    stream = container.add_stream("libx264", rate=24)
    stream.width = stream.height = 32
    stream.pix_fmt = "yuv420p"
    container.start_encoding()
  files["text_video"] = str(root / "notes.mp4")
  with open(files["text_video"], "w") as f:
    f.write("not a video\n" * 20)
  files["no_faces"] = str(root / "points.ply")
  with open(files["no_faces"], "w") as f:
    f.write("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            "end_header\n0 0 0\n1 0 0\n0 1 0\n")
  # The fit's inputs: a noise video (no plain background), masks of the wrong count, clean plates (one of the
  # wrong size), a malformed camera file.
  rng = np.random.default_rng(0)
  files["noise_video"] = str(root / "noise.mp4")
  video_io.write_mp4(files["noise_video"], rng.integers(0, 256, (3, 32, 32, 3), dtype=np.uint8), 24.0)
  files["masks"] = str(root / "masks")
  os.makedirs(files["masks"])
  for k in range(2):
    cv2.imwrite(os.path.join(files["masks"], f"m{k}.png"), np.full((32, 32), 255, np.uint8))
  files["plate"], files["small_plate"] = str(root / "plate.png"), str(root / "plate16.png")
  cv2.imwrite(files["plate"], np.full((32, 32, 3), 128, np.uint8))
  cv2.imwrite(files["small_plate"], np.full((16, 16, 3), 128, np.uint8))
  files["bad_camera"] = str(root / "camera.json")
  with open(files["bad_camera"], "w") as f:
    json.dump({"fov_y_deg": 40, "width": 32, "height": 32, "world_to_camera": [[1, 0, 0], [0, 1, 0]]}, f)
  files["nan_mesh"] = str(root / "nan.obj")
  with open(files["nan_mesh"], "w") as f:
    f.write("v 0 0 0\nv 1 0 nan\nv 0 1 0\nv 1 1 1\nf 1 2 3\nf 2 3 4\n")
  return files


def _args(inputs, out, fit=False, **overrides):
  values = {"mesh": inputs["mesh"], "video": inputs["video"], "out": out, "checkpoint": inputs["bundle"],
            "formats": "npz"}
  values.update(overrides)
  args = [] if fit else ["--no-fit"]
  for key, value in values.items():
    args += [f"--{key}", value]
  return args


CASES = {
    "missing mesh": dict(mesh="{root}/nowhere.obj"),
    "missing video": dict(video="{root}/nowhere.mp4"),
    "not a video": dict(video="{text_video}"),
    "zero frames": dict(video="{zero_video}"),
    "no faces": dict(mesh="{no_faces}"),
    "NaN vertices": dict(mesh="{nan_mesh}"),
}
EXPECTED = {"missing mesh": ("nowhere.obj", "no such file"), "missing video": ("nowhere.mp4", "no such file"),
            "not a video": ("notes.mp4", "not a readable video"), "zero frames": ("zero.mp4", "no frames"),
            "no faces": ("points.ply", "no faces"), "NaN vertices": ("nan.obj", "NaN")}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_gives_one_error_line_and_leaves_nothing(inputs, case, tmp_path):
  out = tmp_path / "out"
  overrides = {k: v.format(**{n: str(p) for n, p in inputs.items()}) for k, v in CASES[case].items()}
  result = it.run_cli(*_args(inputs, str(out), **overrides))
  assert result.returncode == 2, result.stderr
  lines = result.stderr.strip().splitlines()
  assert len(lines) == 1, result.stderr
  name, problem = EXPECTED[case]
  assert lines[0].startswith("error: ") and name in lines[0] and problem in lines[0], lines[0]
  assert os.listdir(tmp_path) == []  # neither the output folder nor a temporary sibling


FIT_CASES = {
    "camera file": (dict(camera="{bad_camera}"), ("camera.json", "world_to_camera must be a finite 4x4")),
    "no findable object": (dict(video="{noise_video}"), ("noise.mp4", "frame 0: the background is not plain")),
    "mask count": (dict(**{"mask-dir": "{masks}"}), ("masks", "2 masks for 3 video frames")),
    "background size": (dict(background="{small_plate}"), ("plate16.png", "the background is 16x16, the "
                                                                          "video's frames 32x32")),
    "background of another scene": (dict(video="{noise_video}", background="{plate}"),
                                    ("noise.mp4", "of its border matches --background")),
    "background and masks": (dict(background="{plate}", **{"mask-dir": "{masks}"}),
                             ("plate.png", "--background and --mask-dir both given")),
    "background is the video": (dict(background="{video}"), ("v.mp4", "--background is the video itself")),
    "field of view": (dict(fov="200"), ("--fov", "must lie in [1, 170] degrees, got 200.0")),
    "field of view and camera": (dict(fov="50", camera="{bad_camera}"), ("camera.json", "--fov and --camera both")),
    # A machine of 1 GB (the fit's own process takes more): refused before the model runs.
    "too little memory": (dict(), ("v.mp4", "fitting at least 1 frame at 32x32 needs about 1.4 GB, more than the "
                                           "1.0 GB")),
}
ENV = {"too little memory": {"BLARM_JAX_FIT_MEMORY_GB": "1"}}


@pytest.mark.parametrize("case", sorted(FIT_CASES))
def test_bad_fit_input_gives_one_error_line_and_leaves_nothing(inputs, case, tmp_path):
  out = tmp_path / "out"
  overrides, (name, problem) = FIT_CASES[case]
  overrides = {k: v.format(**{n: str(p) for n, p in inputs.items()}) for k, v in overrides.items()}
  result = it.run_cli(*_args(inputs, str(out), fit=True, **overrides), env=ENV.get(case))
  assert result.returncode == 2, result.stderr
  lines = result.stderr.strip().splitlines()
  errors = [line for line in lines if line.startswith("error: ")]
  assert len(errors) == 1 and lines[-1] == errors[0], result.stderr
  assert name in errors[0] and problem in errors[0], errors[0]
  assert os.listdir(tmp_path) == []


def test_existing_output_folder_is_kept_without_overwrite(inputs, tmp_path):
  out = tmp_path / "out"
  out.mkdir()
  (out / "mine.txt").write_text("precious")
  result = it.run_cli(*_args(inputs, str(out)))
  assert result.returncode == 2
  lines = result.stderr.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith("error: ") and str(out) in lines[0] and "--overwrite" in lines[0]
  assert os.listdir(tmp_path) == ["out"] and os.listdir(out) == ["mine.txt"]
  assert (out / "mine.txt").read_text() == "precious"


def test_unknown_format_is_a_user_error(inputs, tmp_path):
  result = it.run_cli(*_args(inputs, str(tmp_path / "out"), formats="npz,fbx"))
  assert result.returncode == 2 and "fbx" in result.stderr and len(result.stderr.strip().splitlines()) == 1
  assert os.listdir(tmp_path) == []


def test_help_explains_every_option():
  result = it.run_cli("--help")
  assert result.returncode == 0
  for option in ("--mesh", "--video", "--out", "--checkpoint", "--formats", "--fps", "--start", "--end",
                 "--overwrite", "--mask-dir", "--no-fit", "--fit-steps", "--camera", "--fov", "--rig"):
    assert option in result.stdout
  for fmt in ("skinned", "morph", "frames", "npz", "preview"):
    assert fmt in result.stdout
