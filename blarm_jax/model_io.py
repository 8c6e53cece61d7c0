"""Trained models on disk: the bundled-model format and loading from a training workdir.

A model bundle is a folder with
  config.json      {"system": <SystemConfig fields>, "training": <the run's whole config>, "step": N, ...}
  params.msgpack   the system's parameters (flax.serialization, float32)
It is what `python -m blarm_jax.infer --checkpoint` reads; a training workdir (with `config.json` and orbax
`checkpoints/`) is accepted as well and its latest checkpoint is used.

A damaged or hostile bundle gets one error line: config.json is read within the JSON limits of
`blarm_jax.io.limits`, and params.msgpack is read only when its size is about what the config's parameters need
(float32, plus the serialization's small overhead), so neither file can make the loader allocate more than that.
"""

from __future__ import annotations

import json
import os
from typing import Any

import flax.serialization
import jax
import numpy as np

from blarm_jax.data import pipeline
from blarm_jax.errors import UserError
from blarm_jax.io import atomic, limits
from blarm_jax.render.camera import DEFAULT_AZIMUTH_BAND, DEFAULT_ELEVATION_BAND
from blarm_jax.system import SystemConfig, build_system
from blarm_jax.typed_config import ConfigError, from_config, to_dict

BUNDLED_MODEL = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets", "demo_model")


def save_bundle(out_dir: str, system_config: dict, params: Any, *, training_config: dict | None = None,
                step: int | None = None, extra: dict | None = None) -> None:
  os.makedirs(out_dir, exist_ok=True)
  params = jax.tree.map(lambda x: np.asarray(x, np.float32), jax.device_get(params))
  atomic.write_bytes(os.path.join(out_dir, "params.msgpack"), flax.serialization.msgpack_serialize(params))
  meta = {"system": system_config, "training": training_config, "step": step, **(extra or {})}
  atomic.write_text(os.path.join(out_dir, "config.json"), json.dumps(meta, indent=1))


# The camera band of `data.prepare`'s default renders, in degrees: what a model without a recorded band saw.
DEFAULT_VIEWS = {"azimuth_deg": DEFAULT_AZIMUTH_BAND, "elevation_deg": DEFAULT_ELEVATION_BAND}


def training_views(meta: dict) -> dict[str, tuple[float, float]]:
  """The band of camera azimuths and elevations (degrees) of a model's training renders.

  Read from the bundle's `views` entry ({"azimuth_deg": [min, max], "elevation_deg": [min, max]}); a bundle
  without one (or with a malformed one) gets `DEFAULT_VIEWS`. The demo and the benchmark render their inputs
  from this band, as the training data was rendered.
  """
  views = dict(DEFAULT_VIEWS)
  recorded = meta.get("views") if isinstance(meta, dict) else None
  if isinstance(recorded, dict):
    for key in views:
      band = recorded.get(key)
      if (isinstance(band, (list, tuple)) and len(band) == 2
          and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in band) and band[0] <= band[1]):
        views[key] = (float(band[0]), float(band[1]))
  return views


def views_of_dataset(data_dir: str) -> dict[str, tuple[float, float]] | None:
  """The camera band recorded in a prepared dataset's manifest, or None when there is no readable manifest.

  Of several folders separated by commas (one training set): the smallest band that holds all of theirs."""
  bands = []
  for folder in pipeline.data_dirs(data_dir):
    try:
      config = limits.read_json_file(os.path.join(folder, "manifest.json"), "manifest")["config"]
      # A manifest written before the azimuth band existed was rendered from all azimuths.
      bands.append({"azimuth_deg": (float(config.get("azimuth_min", DEFAULT_AZIMUTH_BAND[0])),
                                    float(config.get("azimuth_max", DEFAULT_AZIMUTH_BAND[1]))),
                    "elevation_deg": (float(config["elevation_min"]), float(config["elevation_max"]))})
    except (UserError, KeyError, TypeError, ValueError):
      return None
  if not bands:
    return None
  return {key: (min(b[key][0] for b in bands), max(b[key][1] for b in bands)) for key in bands[0]}


def _with_defaults(defaults: Any, saved: Any) -> Any:
  """Saved values over the current defaults: a model saved before a field existed still loads (at its default)."""
  if isinstance(defaults, dict) and isinstance(saved, dict):
    return {k: _with_defaults(defaults[k], saved[k]) if k in saved else v for k, v in defaults.items()} | {
        k: v for k, v in saved.items() if k not in defaults}
  return saved


def _system_config(meta: dict, path: str) -> SystemConfig:
  try:
    return from_config(SystemConfig, _with_defaults(to_dict(SystemConfig()), meta["system"]), prefix="system")
  except (KeyError, ConfigError) as e:
    raise UserError(f"not a usable model config ({e})", path) from None


def _abstract_params(system_cfg: SystemConfig) -> Any:
  """Parameter shapes of the system, from a tiny dummy input (shapes do not depend on the input sizes)."""
  system = build_system(system_cfg)
  t = min(2, system_cfg.model.max_frames)
  s = system_cfg.image_size
  dummy = dict(frames=np.zeros((1, t, s, s, 3), np.uint8), points=np.zeros((1, 16, 3), np.float32),
               normals=np.zeros((1, 16, 3), np.float32))
  if system_cfg.model.use_part_features:
    dummy["part_features"] = np.zeros((1, 16, system_cfg.model.part_feature_dim), np.float32)
  init = lambda: system.init({"params": jax.random.PRNGKey(0), "dropout": jax.random.PRNGKey(1)}, **dummy)
  return jax.eval_shape(init)["params"]


def load_model(path: str | None = None) -> tuple[SystemConfig, Any, dict]:
  """(system config, params, metadata) from a bundle folder or a training workdir (default: the bundled model)."""
  path = BUNDLED_MODEL if path is None else path
  cfg_path = os.path.join(path, "config.json")
  if not os.path.isdir(path):
    raise UserError("no such model folder", path)
  if not os.path.isfile(cfg_path):
    raise UserError("not a model bundle or training workdir (no config.json)", path)
  meta = limits.read_json_file(cfg_path, "model config")
  if not isinstance(meta, dict):
    raise UserError("the model config is not a JSON object", cfg_path)
  params_path = os.path.join(path, "params.msgpack")
  if os.path.isfile(params_path):
    system_cfg = _system_config(meta, cfg_path)
    template = _abstract_params(system_cfg)
    _check_params_size(template, params_path)
    try:
      with open(params_path, "rb") as f:
        state = flax.serialization.msgpack_restore(f.read())
      params = flax.serialization.from_state_dict(template, state)
    except Exception as e:  # a truncated or foreign file
      raise UserError(f"unreadable parameters ({type(e).__name__}: {e})", params_path) from None
    _check_shapes(template, params, params_path)
    return system_cfg, params, meta
  if os.path.isdir(os.path.join(path, "checkpoints")):
    return _load_workdir(path, meta)
  raise UserError("holds neither params.msgpack nor checkpoints/", path)


def _check_params_size(template: Any, path: str) -> None:
  """Refuses a parameter file far larger than the config's parameters (float32) need, before reading it."""
  needed = sum(int(np.prod(leaf.shape)) * 4 for leaf in jax.tree.leaves(template))
  size = os.path.getsize(path)
  # msgpack adds a few dozen bytes per array (its path and header); twice the size plus 1 MiB is ample.
  if size > 2 * needed + (1 << 20):
    raise UserError(f"the file has {size} bytes, the config's parameters need about {needed}", path)


def _check_shapes(template, params, path):
  for (k, a), b in zip(jax.tree_util.tree_flatten_with_path(template)[0], jax.tree.leaves(params)):
    if tuple(a.shape) != tuple(np.shape(b)):
      raise UserError(f"parameter {jax.tree_util.keystr(k)} has shape {np.shape(b)}, the config needs {a.shape}",
                      path)


def _load_workdir(workdir: str, meta: dict) -> tuple[SystemConfig, Any, dict]:
  # A workdir is read with training's own config, state and checkpoint code (and orbax). Imported here, not at the
  # top: `runner` and `eval` import this module and must not depend on `train` (which imports `eval`).
  from blarm_jax.train.checkpoint import Checkpoints
  from blarm_jax.train.config import TrainConfig
  try:
    from blarm_jax.train.defaults import base_config
    train_cfg = from_config(TrainConfig, _with_defaults(base_config().to_dict(), meta))
  except ConfigError as e:
    raise UserError(f"not a usable training config ({e})", os.path.join(workdir, "config.json")) from None
  ckpt = Checkpoints(workdir)
  step = ckpt.latest_step()
  if step is None:
    raise UserError("training workdir has no finished checkpoint", workdir)
  import orbax.checkpoint as ocp
  from blarm_jax.train.state import make_optimizer, new_state
  template = _abstract_params(train_cfg.system)
  optimizer = make_optimizer(train_cfg.optim, train_cfg.steps)
  device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device),
                          jax.eval_shape(lambda p: new_state(p, optimizer, 0), template))
  restored = ckpt.manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
  ckpt.close()
  params = jax.device_get(restored["state"].params)
  return train_cfg.system, params, {"system": meta["system"], "training": meta, "step": step}


def bundle_from_workdir(workdir: str, out_dir: str, extra: dict | None = None) -> None:
  """A bundle of a workdir's latest checkpoint. Its `views` entry (`training_views`) is taken from `extra`, else
  from the manifest of the training data (the config's `data.train_dir`, relative to the current folder)."""
  system_cfg, params, meta = load_model(workdir)
  extra = dict(extra or {})
  if "views" not in extra:
    views = views_of_dataset(((meta.get("training") or {}).get("data") or {}).get("train_dir") or "")
    if views is not None:
      extra["views"] = {k: list(v) for k, v in views.items()}
  save_bundle(out_dir, meta["system"], params, training_config=meta["training"], step=meta["step"], extra=extra)
