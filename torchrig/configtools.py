"""Typed configuration machinery: nested dataclasses from YAML, ``key=value`` overrides, range checks.

Unknown keys and wrongly typed values are errors that name the key, the file, the expected type
and the value found. Each component's config dataclass (``fit`` in :mod:`torchrig.fit.ssds_config`,
``controller`` in :mod:`torchrig.controller`, ``refine`` in :mod:`torchrig.refine`, the rest in
:mod:`torchrig.config`) has a ``validate(key)`` that checks its ranges with :func:`check_fields` /
:func:`check_device` and names each field as ``<key>.<field>``. This module imports no torch at import time.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import yaml

from torchrig.errors import TorchrigError
from torchrig.safepath import read_text

__all__ = [
    "ConfigError",
    "from_dict",
    "to_dict",
    "apply_overrides",
    "load_yaml",
    "parse_yaml",
    "MAX_CONFIG_BYTES",
    "check_fields",
    "check_device",
    "is_number",
    "is_int",
]


class ConfigError(TorchrigError, ValueError):
    """A config file or override is invalid; the message names the key and the problem."""


#: largest config file read (a config is a few KiB)
MAX_CONFIG_BYTES = 1 << 20


class _NoAliasLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` (no tags that build objects) that also refuses aliases (``*name``): an alias repeats a
    whole subtree, so a few hundred bytes of nested aliases expand to gigabytes (a "billion laughs")."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            mark = self.peek_event().start_mark
            raise yaml.composer.ComposerError(None, None, "YAML aliases (*name) are not allowed in a config", mark)
        return super().compose_node(parent, index)


def parse_yaml(text: str, where: str | Path, error: type[TorchrigError] = ConfigError) -> Any:
    """``text`` parsed as YAML data (no object tags, no aliases); one-line ``error`` naming ``where`` if it is not."""
    try:
        return yaml.load(text, Loader=_NoAliasLoader)  # noqa: S506 - a SafeLoader subclass
    except RecursionError:
        raise error(f"{where}: invalid YAML: nested too deeply") from None
    except yaml.YAMLError as e:
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        mark = getattr(e, "problem_mark", None)
        at = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        raise error(f"{where}: invalid YAML: {problem}{at}") from None


def is_number(x: Any, lo: float = -math.inf, hi: float = math.inf, lo_open: bool = False) -> bool:
    """``x`` is a finite real number (not a bool) in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``)."""
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        return False
    return (x > lo if lo_open else x >= lo) and x <= hi


def is_int(x: Any, lo: float = -math.inf, hi: float = math.inf) -> bool:
    """``x`` is an integer (not a bool) in ``[lo, hi]``."""
    return isinstance(x, int) and not isinstance(x, bool) and lo <= x <= hi


def check_fields(key: str, obj: Any, checks: Iterable[tuple[str, bool, str]]) -> None:
    """Raise :class:`ConfigError` ``"<key>.<field> must be <expected>, got <value>"`` for the first failed check.

    Args:
        key: the section's name in the config (e.g. ``"refine"``), or the class name when used standalone.
        obj: the config dataclass (the value is read from it for the message).
        checks: ``(field, ok, expected)`` triples, e.g. ``("lr", is_number(self.lr, 0, lo_open=True), "> 0")``.
    """
    for name, ok, expected in checks:
        if not ok:
            raise ConfigError(f"{key}.{name} must be {expected}, got {getattr(obj, name)!r}")


def check_device(key: str, value: Any) -> None:
    """``value`` names a usable torch device: ``"cpu"``, or ``"cuda"`` / ``"cuda:<index>"`` with that GPU present."""
    import torch  # lazy: reading a config (and `torchrig --help`, which imports this module) needs no torch

    want = "'cpu', 'cuda' or 'cuda:<index>'"
    try:
        dev = torch.device(value) if isinstance(value, str) else None
    except (RuntimeError, ValueError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"{key} must be {want}, got {value!r}")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"{key} is {value!r} but no CUDA GPU is available (torch.cuda.is_available() is False)")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"{key} is {value!r} but only {torch.cuda.device_count()} CUDA GPU(s) are visible")


def _type_name(tp: Any) -> str:
    if get_origin(tp) is Literal:
        return " | ".join(repr(a) for a in get_args(tp))
    if get_origin(tp) in (Union, types.UnionType):
        return " | ".join(_type_name(a) for a in get_args(tp))
    if tp is type(None):
        return "null"
    return getattr(tp, "__name__", str(tp))


def _coerce(tp: Any, value: Any, key: str, where: str) -> Any:
    """Check ``value`` against the annotation ``tp`` (converting int->float, str numbers for floats)."""
    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        errors = []
        # try non-str alternatives first so "0.5" becomes a float in `float | str`
        for alt in sorted(get_args(tp), key=lambda a: a is str):
            try:
                return _coerce(alt, value, key, where)
            except ConfigError as e:
                errors.append(e)
        raise ConfigError(f"{where}: '{key}' expects {_type_name(tp)}, got {value!r}")
    if origin is Literal:
        if value in get_args(tp):
            return value
        raise ConfigError(f"{where}: '{key}' must be one of {_type_name(tp)}, got {value!r}")
    if tp is type(None):
        if value is None:
            return None
        raise ConfigError(f"{where}: '{key}' expects null, got {value!r}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: '{key}' is a section and expects a mapping, got {value!r}")
        return from_dict(tp, value, where=where, prefix=key)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: '{key}' expects a list, got {value!r}")
        (item,) = get_args(tp)[:1] or (Any,)
        return [_coerce(item, v, f"{key}[{i}]", where) for i, v in enumerate(value)]
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: '{key}' expects true or false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: '{key}' expects an integer, got {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"{where}: '{key}' expects a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: '{key}' expects a string, got {value!r}")
    raise ConfigError(f"{where}: '{key}': unsupported annotation {tp!r}")


def from_dict(cls: type, data: dict, where: str = "config", prefix: str = "") -> Any:
    """Build dataclass ``cls`` from a mapping, rejecting unknown keys and wrong types.

    The root object's ``validate()`` (if any) is called once at the end; it is responsible for its
    sections (``TrainConfig.validate`` calls every section's), so nothing is validated twice.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: '{prefix or '<root>'}' expects a mapping, got {data!r}")
    hints = get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for key, value in data.items():
        full = f"{prefix}.{key}" if prefix else str(key)
        if key not in names:
            raise ConfigError(f"{where}: unknown key '{full}'; valid keys here: {', '.join(names)}")
        kwargs[key] = _coerce(hints[key], value, full, where)
    try:
        obj = cls(**kwargs)
    except TypeError as e:  # a required field is missing
        raise ConfigError(f"{where}: section '{prefix or '<root>'}': {e}") from None
    validate = getattr(obj, "validate", None)
    if not prefix and callable(validate):
        try:
            validate()
        except ValueError as e:
            raise ConfigError(f"{where}: {e}") from None
    return obj


def to_dict(obj: Any) -> Any:
    """Plain (YAML-able) nested dict of a dataclass config."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def apply_overrides(data: dict, overrides: typing.Sequence[str], cls: type) -> dict:
    """Apply ``section.key=value`` overrides (values parsed as YAML) to a raw config mapping.

    Keys are checked against the schema ``cls`` before anything is set, so a typo is an error
    naming the key rather than a silently ignored setting.
    """
    data = dict(data)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected key=value (e.g. fit.max_helpers=2)")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        # walk the schema to validate the path
        tp: Any = cls
        for i, part in enumerate(parts):
            if not dataclasses.is_dataclass(tp):
                raise ConfigError(f"override {key!r}: '{'.'.join(parts[:i])}' is not a section")
            hints = get_type_hints(tp)
            if part not in hints:
                valid = ", ".join(f.name for f in dataclasses.fields(tp))
                raise ConfigError(
                    f"override: unknown key '{key}'; valid keys at '{'.'.join(parts[:i]) or '<root>'}': {valid}"
                )
            tp = hints[part]
        value = parse_yaml(raw, f"override {item!r}") if raw.strip() else None
        node = data
        for part in parts[:-1]:
            child = node.get(part)
            child = dict(child) if isinstance(child, dict) else {}
            node[part] = child
            node = child
        node[parts[-1]] = value
    return data


def load_yaml(path: str | Path) -> dict:
    """Read a YAML mapping, with a clear error for a missing file or bad syntax."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    data = parse_yaml(read_text(path, ConfigError, MAX_CONFIG_BYTES, follow=True), path) or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data
