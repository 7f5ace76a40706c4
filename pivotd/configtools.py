"""Build frozen dataclasses from YAML mappings, with errors that name the key path and reason.

Used by the daemon config, the scene file and every driver's settings, so that all of them
report mistakes the same way: ``robot.limits.upper.tilt: 75.0 deg is above the maximum 61.0 deg``.

Field metadata understood (``dataclasses.field(metadata=...)``):
  ``min`` / ``max``: inclusive numeric bounds (applied to every element of a tuple/list);
  ``choices``: allowed values; ``doc``: one line for generated docs.
  ``require_all_keys``: a nested dataclass value must name every one of its fields even where
  they have defaults in code (joint limits: a forgotten axis must not silently become 0).
Supported field types: bool, int, float, str, Literal[...], Optional[X], tuple[X, ...],
tuple[X, Y, Z] (fixed length), list[X], dict[str, X], nested dataclasses, and ``Any``.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

from pivotd.errors import ConfigError

T = TypeVar("T")


def _join(path: str, key: object) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else str(key)


def _describe(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


#: unit of a value by its key's suffix (the naming convention: docstrings and keys give units)
_UNIT_SUFFIXES = (("_mm_s2", "mm/s^2"), ("_deg_s2", "deg/s^2"), ("_mm_s", "mm/s"),
                  ("_deg_s", "deg/s"), ("_um_per_min", "um/min"), ("_mm", "mm"),
                  ("_deg", "deg"), ("_um", "um"), ("_px", "px"), ("_ms", "ms"), ("_us", "us"),
                  ("_s", "s"), ("_percent", "%"), ("_dn", "DN"))
#: joint axes (robot.limits.lower.tilt, robot.home.z): mm for the linear, deg for the rotary
_AXIS_UNITS = {"x": "mm", "y": "mm", "z": "mm", "azimuth": "deg", "tilt": "deg"}


def unit_of(path: str) -> str:
    """The unit of the value at ``path`` from its key's name ("" when the name gives none):
    ``tools.1.tip_radius_mm`` -> mm, ``robot.limits.upper.tilt`` -> deg."""
    key = re.sub(r"\[\d+\]$", "", path).rsplit(".", 1)[-1].lower()
    for suffix, unit in _UNIT_SUFFIXES:
        if key.endswith(suffix):
            return unit
    return _AXIS_UNITS.get(key, "")


def _with_unit(value: Any, path: str) -> str:
    unit = unit_of(path)
    return f"{value} {unit}" if unit else f"{value}"


def unknown_key(path: str, known: Iterable[str]) -> str:
    """The message for an unknown key at ``path``: the nearest known key when one is close
    (a typo), then every key known there."""
    names = sorted(str(k) for k in known)
    key = path.rsplit(".", 1)[-1]
    close = difflib.get_close_matches(key, names, n=1, cutoff=0.6)
    hint = f", did you mean {close[0]!r}?" if close else ""
    return f"{path}: unknown key{hint} (known here: {', '.join(names)})"


def _check_bounds(value: Any, meta: Mapping[str, Any], path: str) -> None:
    if isinstance(value, (tuple, list)):
        for i, v in enumerate(value):
            _check_bounds(v, meta, _join(path, i))
        return
    if "choices" in meta and value not in meta["choices"]:
        raise ConfigError(f"{path}: {_describe(value)} is not one of {list(meta['choices'])}")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if "min" in meta and value < meta["min"]:
            raise ConfigError(f"{path}: {_with_unit(value, path)} is below the minimum "
                              f"{_with_unit(meta['min'], path)}")
        if "max" in meta and value > meta["max"]:
            raise ConfigError(f"{path}: {_with_unit(value, path)} is above the maximum "
                              f"{_with_unit(meta['max'], path)}")


def convert(tp: Any, value: Any, path: str) -> Any:
    """Convert ``value`` to type ``tp`` or raise ConfigError naming ``path``."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return convert(arg, value, path)
            except ConfigError as exc:
                errors.append(str(exc))
        if len(errors) == 1:
            raise ConfigError(errors[0])
        raise ConfigError(f"{path}: {_describe(value)} fits none of the allowed types")
    if origin is Literal:
        allowed = get_args(tp)
        if value not in allowed:
            raise ConfigError(f"{path}: {_describe(value)} is not one of {list(allowed)}")
        return value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return from_mapping(tp, value, path)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {_describe(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{path}: expected an integer, got {_describe(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {_describe(value)}")
        f = float(value)
        if f != f or f in (float("inf"), float("-inf")):
            raise ConfigError(f"{path}: expected a finite number, got {value}")
        return f
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {_describe(value)}")
        return value
    if tp is Path:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a path string, got {_describe(value)}")
        return Path(value)
    if origin in (tuple, list):
        args = get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {_describe(value)}")
        if origin is tuple and args and (len(args) != 2 or args[1] is not Ellipsis):
            if len(value) != len(args):
                raise ConfigError(f"{path}: expected {len(args)} values, got {len(value)}")
            pairs = enumerate(zip(args, value, strict=True))
            return tuple(convert(a, v, _join(path, i)) for i, (a, v) in pairs)
        item = args[0] if args else Any
        items = [convert(item, v, _join(path, i)) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        key_tp, val_tp = get_args(tp) or (Any, Any)
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path}: expected a mapping, got {_describe(value)}")
        return {
            convert(key_tp, k, path): convert(val_tp, v, _join(path, str(k)))
            for k, v in value.items()
        }
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    raise ConfigError(f"{path}: cannot read a value of type {tp}")


def from_mapping(cls: type[T], data: Any, path: str = "") -> T:
    """Build dataclass ``cls`` from ``data``; unknown keys and bad values raise ConfigError."""
    if data is None:
        data = {}
    if dataclasses.is_dataclass(data) and isinstance(data, cls):
        return data
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path or '(top level)'}: expected a mapping, got {_describe(data)}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise ConfigError(unknown_key(_join(path, unknown[0]), fields))
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        key_path = _join(path, name)
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{key_path}: required key is missing")
            continue
        raw = data[name]
        if f.metadata.get("require_all_keys") and isinstance(raw, Mapping):
            nested = hints[name]
            names = [g.name for g in dataclasses.fields(nested) if g.init]
            missing = [n for n in names if n not in raw]
            # an unknown key (a typo) is the better message: let convert() report it first
            if missing and all(k in names for k in raw):
                raise ConfigError(f"{_join(key_path, missing[0])}: required key is missing")
        value = convert(hints[name], raw, key_path)
        _check_bounds(value, f.metadata, key_path)
        kwargs[name] = value
    try:
        obj = cls(**kwargs)
    except (ValueError, TypeError) as exc:
        # a message that starts with a key of the dataclass ("lower.x: ...") continues the path
        msg = str(exc)
        if path and re.match(r"[A-Za-z_][\w.\[\]]*: ", msg):
            raise ConfigError(f"{path}.{msg}") from exc
        raise ConfigError(f"{path or '(top level)'}: {msg}") from exc
    validate = getattr(obj, "validate", None)
    if callable(validate):
        try:
            validate()
        except ConfigError as exc:
            msg = str(exc)
            prefixed = f"{path}.{msg}" if path and not msg.startswith(path) else msg
            raise ConfigError(prefixed) from exc
    return obj


def _scalar_key(node: Any) -> Any:
    """A mapping key node as YAML constructs it (``01``, ``0x1`` and ``1`` are all 1), or None
    for a complex key (not used in our files; not compared)."""
    import yaml

    if not isinstance(node, yaml.ScalarNode):
        return None
    try:
        return yaml.SafeLoader("").construct_object(node, deep=True)
    except yaml.YAMLError:
        return None


def _duplicate_key(node: Any, path: str = "") -> tuple[str, int, int] | None:
    """The first key given twice in one mapping of the composed YAML: (key path, line of the
    repeat, line of the first), 1-based; None when every key is unique.

    PyYAML keeps the last of two equal keys silently (a second ``1:`` under ``tools:`` would
    replace the first without a word); the YAML spec says keys are unique, so we refuse it.
    Merge keys (``<<``) are not compared: overriding a merged key is what they are for.
    """
    import yaml

    if isinstance(node, yaml.MappingNode):
        seen: dict[Any, int] = {}
        for key_node, value_node in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = _scalar_key(key_node)
            name = key_node.value if isinstance(key_node, yaml.ScalarNode) else "?"
            sub = _join(path, str(name))
            if key is not None:
                if key in seen:
                    return sub, key_node.start_mark.line + 1, seen[key]
                seen[key] = key_node.start_mark.line + 1
            found = _duplicate_key(value_node, sub)
            if found:
                return found
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            found = _duplicate_key(item, _join(path, i))
            if found:
                return found
    return None


def load_yaml(path: str | Path) -> Any:
    """Read a YAML file; unreadable or malformed files raise ConfigError naming the file."""
    import yaml

    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror or exc})") from exc
    try:
        duplicate = _duplicate_key(yaml.compose(text, Loader=yaml.SafeLoader))
        if duplicate is not None:
            key, line, first = duplicate
            raise ConfigError(f"{key}: given twice in {p} (lines {first} and {line}); "
                              "the second would silently replace the first: keep one")
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: {yaml_error_text(exc)}") from exc


def yaml_error_text(exc: Any) -> str:
    """``line N: not valid YAML (problem; context at line M)`` for a YAML error, N the line
    that holds the mistake: when the parser only noticed it at the start of a later line (a
    missing ``:`` or quote), the line where the unfinished construct began, not the next."""
    mark = getattr(exc, "problem_mark", None)
    context = getattr(exc, "context_mark", None)
    problem = getattr(exc, "problem", None) or str(exc)
    if mark is None:
        return f"not valid YAML ({problem})"
    line = mark.line + 1
    if context is not None and mark.column == 0 and context.line < mark.line:
        line = context.line + 1
    note = ""
    if context is not None and getattr(exc, "context", None) and context.line + 1 != line:
        note = f"; {exc.context} at line {context.line + 1}"
    return f"line {line}: not valid YAML ({problem}{note})"


def set_key(data: dict[str, Any], dotted: str, raw_value: str) -> None:
    """Apply a ``--set key.path=value`` override; the value is parsed as YAML."""
    import yaml

    keys = dotted.split(".")
    node: Any = data
    walked: list[str] = []
    for k in keys[:-1]:
        walked.append(k)
        child = node.get(k)
        if child is None:
            # a section turned off (``http: null``) or absent: a key set inside it turns it
            # on with that key (the later --set wins, as everywhere)
            child = node[k] = {}
        elif not isinstance(child, dict):
            raise ConfigError(f"--set {dotted}: {'.'.join(walked)} is {child!r}, not a "
                              "mapping")
        node = child
    try:
        node[keys[-1]] = yaml.safe_load(raw_value)
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set {dotted}: value is not valid YAML ({exc})") from exc


def field_docs(cls: type) -> typing.Iterator[tuple[str, str]]:
    """(key, doc) pairs of a dataclass, recursively, for generated documentation."""
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        yield f.name, str(f.metadata.get("doc", ""))
        if dataclasses.is_dataclass(tp) and isinstance(tp, type):
            for k, d in field_docs(tp):
                yield f"{f.name}.{k}", d
