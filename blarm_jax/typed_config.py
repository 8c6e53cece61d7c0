"""ConfigDict -> frozen dataclasses, checked field by field before any compute.

Experiment files are ml_collections configs (easy to override on the command line); everything below the entry
point sees typed, frozen dataclasses. `from_config` fails with the dotted field name on a missing field, an unknown
field or a value of the wrong type, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Mapping, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
  """A config that does not match its schema; the message names the field."""


def _check_value(name: str, value: Any, annotation: Any) -> Any:
  origin = typing.get_origin(annotation)
  args = typing.get_args(annotation)
  if annotation is Any:
    return value
  if origin in (typing.Union, types.UnionType):
    if value is None and type(None) in args:
      return None
    errors = []
    for arg in args:
      if arg is type(None):
        continue
      try:
        return _check_value(name, value, arg)
      except ConfigError as e:
        errors.append(str(e))
    raise ConfigError(errors[0] if errors else f"config field '{name}' must not be None")
  if origin is typing.Literal:
    if value not in args:
      raise ConfigError(f"config field '{name}' must be one of {list(args)}, got {value!r}")
    return value
  if dataclasses.is_dataclass(annotation):
    return from_config(annotation, value, prefix=name)
  if origin in (tuple, list):
    if not isinstance(value, (tuple, list)):
      raise ConfigError(f"config field '{name}' must be a {origin.__name__}, got {type(value).__name__}")
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
      items = [_check_value(f"{name}[{i}]", v, args[0]) for i, v in enumerate(value)]
    elif origin is tuple and args:
      if len(args) != len(value):
        raise ConfigError(f"config field '{name}' must have {len(args)} entries, got {len(value)}")
      items = [_check_value(f"{name}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args))]
    else:
      items = list(value)
    return tuple(items) if origin is tuple else items
  if annotation is float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
      raise ConfigError(f"config field '{name}' must be a float, got {type(value).__name__} {value!r}")
    return float(value)
  if annotation is int:
    if isinstance(value, bool) or not isinstance(value, int):
      raise ConfigError(f"config field '{name}' must be an int, got {type(value).__name__} {value!r}")
    return value
  if annotation in (bool, str):
    if not isinstance(value, annotation):
      raise ConfigError(f"config field '{name}' must be a {annotation.__name__}, got {type(value).__name__} {value!r}")
    return value
  return value


def from_config(cls: type[T], config: Mapping[str, Any], prefix: str = "") -> T:
  """Builds dataclass `cls` from a ConfigDict (or mapping); every field must be present with the right type."""
  if not isinstance(config, Mapping) and not hasattr(config, "keys"):
    raise ConfigError(f"config field '{prefix or cls.__name__}' must be a section, got {type(config).__name__}")
  hints = typing.get_type_hints(cls)
  fields = {f.name for f in dataclasses.fields(cls) if f.init}
  given = set(config.keys())
  dotted = (lambda k: f"{prefix}.{k}") if prefix else (lambda k: k)
  missing = sorted(fields - given)
  if missing:
    raise ConfigError(f"config field '{dotted(missing[0])}' is missing")
  unknown = sorted(given - fields)
  if unknown:
    raise ConfigError(f"config field '{dotted(unknown[0])}' is not a field of {cls.__name__}")
  kwargs = {k: _check_value(dotted(k), config[k], hints[k]) for k in fields}
  obj = cls(**kwargs)
  validate = getattr(obj, "validate", None)
  if callable(validate):
    try:
      validate()
    except ConfigError:
      raise
    except ValueError as e:
      raise ConfigError(f"{prefix + ': ' if prefix else ''}{e}") from None
  return obj


def to_dict(obj: Any) -> Any:
  """A dataclass tree -> plain dicts, lists and scalars (for a ConfigDict or JSON)."""
  if dataclasses.is_dataclass(obj):
    return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
  if isinstance(obj, (tuple, list)):
    return [to_dict(v) for v in obj]
  return obj
