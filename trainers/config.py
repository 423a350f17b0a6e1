"""Configuration of experiments: frozen dataclasses, JSON round trip and command-line overrides.

Every run folder gets a ``config.json`` written with :func:`to_dict`, and
:func:`from_dict` reads it back into the same dataclass, so a run can be repeated from its folder.
Overrides use dotted paths, as on the command line: ``--set controller.eta=0.05``.

Unknown keys, wrong types, NaN and infinite numbers and malformed overrides raise
:class:`ConfigError`, naming the key. A float field accepts ``inf`` only if it is annotated
:data:`FloatOrInf` (e.g. a limit whose "no limit" is ``inf``). Tuple fields are checked item by
item against their annotation (``tuple[float, ...]``; a fixed ``tuple[str, float]`` also checks
the length). :func:`check` applies the same checks to a configuration built in Python.
"""
from __future__ import annotations

import dataclasses
import json
import math
import typing
from pathlib import Path
from typing import Annotated, Any, Mapping, TypeVar

T = TypeVar("T")

#: marker of a float field for which ``inf`` is a meaning (e.g. "no limit"); NaN is never accepted
INF_ALLOWED = "inf allowed"
#: the annotation of such a field
FloatOrInf = Annotated[float, INF_ALLOWED]


class ConfigError(ValueError):
    """A configuration file or override is malformed; the message names the key."""


def to_dict(cfg: Any) -> dict:
    """Return a JSON-ready dictionary of a (nested) configuration dataclass."""
    if not dataclasses.is_dataclass(cfg):
        raise ConfigError(f"expected a configuration dataclass, got {type(cfg).__name__}")
    out = {}
    for field in dataclasses.fields(cfg):
        value = getattr(cfg, field.name)
        if dataclasses.is_dataclass(value):
            value = to_dict(value)
        elif isinstance(value, tuple):
            value = list(value)
        out[field.name] = value
    return out


def _coerce(value: Any, annotation: Any, path: str) -> Any:
    """Check ``value`` against a field annotation and convert lists to tuples, ints to floats."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is Annotated:
        if args[0] is float and INF_ALLOWED in args[1:]:
            return _number(value, path, allow_inf=True)
        return _coerce(value, args[0], path)
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path}: expected an object (mapping), got {value!r}")
        return from_dict(annotation, value, _path=path)
    if origin is typing.Union or (origin is not None and str(origin) == "<class 'types.UnionType'>"):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, path)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{path}: invalid value {value!r}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{path}: expected one of {list(args)}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        if args and args[-1] is not Ellipsis:       # fixed length, one type per place
            if len(value) != len(args):
                raise ConfigError(f"{path}: expected {len(args)} items, got {value!r}")
            return tuple(_coerce(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item_type = args[0] if args else Any
        return tuple(_coerce(v, item_type, f"{path}[{i}]") for i, v in enumerate(value))
    if annotation is float:
        return _number(value, path, allow_inf=False)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    return value


def _number(value: Any, path: str, *, allow_inf: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{path}: expected a number, got {value!r}")
    value = float(value)
    if math.isnan(value) or (math.isinf(value) and not allow_inf):
        raise ConfigError(f"{path}: expected a finite number, got {value!r}")
    return value


def from_dict(cls: type[T], data: Mapping[str, Any], _path: str = "") -> T:
    """Build the dataclass ``cls`` from a mapping, checking names and types.

    Missing keys keep their defaults; unknown keys raise :class:`ConfigError`.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{_path or 'config'}: expected an object (mapping), got {data!r}")
    hints = typing.get_type_hints(cls, include_extras=True)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        where = f"{_path}." if _path else ""
        from .validation import nearest

        raise ConfigError(f"unknown configuration key {where}{unknown[0]!s}; nearest: "
                          f"{where}{nearest(unknown[0], names)}; known keys: {', '.join(sorted(names))}")
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(value, hints[name], f"{_path}.{name}" if _path else name)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{_path or cls.__name__}: {exc}") from exc


def check(cfg: T) -> T:
    """Check a configuration built in Python as :func:`from_dict` checks a file: every field's type
    (tuple items included), no NaN or infinite number (unless :data:`FloatOrInf`), the
    dataclasses' own checks. Returns the configuration rebuilt from its dictionary.

    Raises
    ------
    ConfigError
        The first bad field, by its dotted key.
    """
    return from_dict(type(cfg), to_dict(cfg))


def load_json(cls: type[T], path: str | Path) -> T:
    """Read a configuration of type ``cls`` from a JSON file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise ConfigError(f"configuration file not found: {path}") from exc
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON ({exc})") from exc
    return from_dict(cls, data)


def save_json(cfg: Any, path: str | Path) -> None:
    """Write a configuration dataclass as indented JSON."""
    Path(path).write_text(json.dumps(to_dict(cfg), indent=2, sort_keys=True) + "\n")


def apply_overrides(cfg: T, overrides: list[str] | tuple[str, ...]) -> T:
    """Return ``cfg`` with dotted ``key=value`` overrides applied (values parsed as JSON, else str).

    >>> from dataclasses import dataclass
    >>> @dataclass(frozen=True)
    ... class C:
    ...     eta: float = 0.1
    >>> apply_overrides(C(), ["eta=0.5"]).eta
    0.5
    """
    data = to_dict(cfg)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected KEY=VALUE, e.g. controller.eta=0.05")
        key, raw = item.split("=", 1)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        parts = key.strip().split(".")
        node = data
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                sections = sorted(k for k, v in node.items() if isinstance(v, dict))
                raise ConfigError(f"override {item!r}: {part!r} is not a configuration section; "
                                  f"sections: {', '.join(sections) or 'none'}")
            node = node[part]
        if parts[-1] not in node:
            from .validation import nearest

            near = ".".join(parts[:-1] + [nearest(parts[-1], node) or ""])
            raise ConfigError(f"override {item!r}: unknown key {key!r}; nearest: {near}; known: {', '.join(sorted(node))}")
        node[parts[-1]] = value
    return from_dict(type(cfg), data)


def markdown_table(cfg: Any) -> str:
    """The configuration as a two-column markdown table (dotted keys), for TensorBoard text."""
    rows = []

    def walk(d: Mapping[str, Any], prefix: str) -> None:
        for k in sorted(d):
            v = d[k]
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            else:
                rows.append(f"| `{prefix}{k}` | `{json.dumps(v)}` |")

    walk(to_dict(cfg), "")
    return "| key | value |\n|---|---|\n" + "\n".join(rows)
