"""The generic half of the config: plain data <-> frozen dataclasses, YAML, dotted overrides.

Nothing here knows the project's sections (tasrl_jax.config holds the schema): `from_dict` builds any
frozen dataclass from a dict, checking keys and types against its fields; `apply_overrides` sets
'dotted.key=value' strings in a nested dict; `read_yaml` reads a mapping. Every error is a
`ConfigError` naming the dotted key, the bad value and what is allowed.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
import types
import typing
from pathlib import Path
from typing import Any, Iterable

import yaml


class ConfigError(ValueError):
    """A config key or value that cannot be used. `key` is the dotted key ("task.lr")."""

    def __init__(self, key: str, message: str):
        self.key = key
        self.detail = message
        super().__init__(f"config key {key!r}: {message}" if key else message)


# --- value checks for the dataclasses' __post_init__ --------------------------------------------
def _check_positive(key: str, value, allow_zero: bool = False):
    if not (value > 0 or (allow_zero and value == 0)):
        bound = ">= 0" if allow_zero else "> 0"
        raise ConfigError(key, f"must be {bound}, got {value!r}")


def _check_range(key: str, value, low, high, low_open=False, high_open=False):
    ok_low = value > low if low_open else value >= low
    ok_high = value < high if high_open else value <= high
    if not (ok_low and ok_high):
        interval = f"{'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"
        raise ConfigError(key, f"must lie in {interval}, got {value!r}")


def _check_choice(key: str, value, allowed: Iterable[str]):
    allowed = tuple(allowed)
    if value not in allowed:
        raise ConfigError(key, f"must be one of {', '.join(map(repr, allowed))}, got {value!r}")


# --- building from plain data ---------------------------------------------------------------------
def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp)).replace("typing.", "")


def _convert(key: str, value: Any, tp) -> Any:
    """`value` as field type `tp`, or a ConfigError naming `key`."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(tp)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _convert(key, value, option)
            except ConfigError as error:
                errors.append(error.detail)
        raise ConfigError(key, " / ".join(errors) + (" (or null)" if type(None) in options else ""))
    if dataclasses.is_dataclass(tp):
        if dataclasses.is_dataclass(value) and isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(key, f"must be a mapping of {tp.__name__} fields, got {value!r}")
        return from_dict(tp, value, prefix=key)
    if origin is tuple:
        item_type = typing.get_args(tp)[0]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, f"must be a list of {_type_name(item_type)}, got {value!r}")
        return tuple(_convert(key, item, item_type) for item in value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, f"must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(key, f"must be a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"must be a string, got {value!r}")
        return value
    raise TypeError(f"config field {key!r} has unsupported type {tp!r}")


def from_dict(cls, data: dict, prefix: str = ""):
    """An instance of the frozen dataclass `cls` from a plain dict; unspecified fields keep defaults.

    Nested sections start from the *default instance* of that field, so `{"adversary": {"lr": 1e-3}}`
    keeps the adversary's own defaults (hidden 512, objective cost) for every other key.
    """
    hints = typing.get_type_hints(cls)
    fields = {field.name: field for field in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        name = f"{prefix}.{unknown[0]}" if prefix else unknown[0]
        allowed = ", ".join(fields)
        raise ConfigError(name, f"unknown key; allowed keys{' of ' + prefix if prefix else ''}: {allowed}")
    values = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else name
        tp = hints[name]
        field = fields[name]
        if dataclasses.is_dataclass(tp) and isinstance(value, dict):
            default = field.default if field.default is not dataclasses.MISSING else tp()
            values[name] = _merge(default, value, key)
        else:
            values[name] = _convert(key, value, tp)
    try:
        return cls(**values)
    except ConfigError as error:
        raise ConfigError(f"{prefix}.{error.key}" if prefix else error.key, error.detail) from None


def _merge(base, updates: dict, prefix: str):
    """`base` (a dataclass instance) with the fields in `updates` replaced, validated."""
    merged = dict(config_to_dict(base))
    for name, value in updates.items():
        merged[name] = value
    return from_dict(type(base), merged, prefix=prefix)


def config_to_dict(config) -> dict:
    """A config as plain JSON-able data (tuples become lists)."""

    def plain(value):
        if dataclasses.is_dataclass(value):
            return {field.name: plain(getattr(value, field.name)) for field in dataclasses.fields(value)}
        if isinstance(value, tuple):
            return [plain(item) for item in value]
        return value

    return plain(config)


# --- YAML, overrides ---------------------------------------------------------------------------------
class _Loader(yaml.SafeLoader):
    """SafeLoader that reads 1e-4 as a float (YAML 1.2; PyYAML's 1.1 rules would give a string)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+][0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def parse_value(text: str) -> Any:
    """A command-line value as YAML ('1e-4' -> 0.0001, '[64, 64]' -> [64, 64], 'relu' -> 'relu')."""
    return yaml.load(text, Loader=_Loader)


def parse_override(text: str) -> tuple[list[str], Any]:
    """'task.lr=1e-4' -> (['task', 'lr'], 0.0001)."""
    if "=" not in text:
        raise ConfigError("", f"override {text!r} must look like key=value (e.g. task.lr=1e-4)")
    key, value = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(key, f"override {text!r} has an empty key part")
    return key.split("."), parse_value(value)


def apply_overrides(data: dict, overrides: Iterable[str]) -> dict:
    """A copy of the nested dict `data` with each 'dotted.key=value' set (not validated yet)."""
    data = copy.deepcopy(data)
    for text in overrides:
        path, value = parse_override(text)
        node = data
        for part in path[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(".".join(path), f"{part!r} is a value, not a section")
            node = child
        node[path[-1]] = value
    return data


def read_yaml(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no config file at {path}")
    try:
        with open(path, encoding="utf-8") as handle:
            data = yaml.load(handle, Loader=_Loader)
    except (yaml.YAMLError, UnicodeDecodeError) as error:
        raise ConfigError("", f"{path} is not valid YAML: {error}") from None
    if data is None:
        raise ConfigError("", f"{path} is empty: a config file holds a mapping of keys (see configs/nav1.yaml)")
    if not isinstance(data, dict):
        raise ConfigError("", f"{path} must hold a mapping at the top level, got {type(data).__name__}")
    return data
