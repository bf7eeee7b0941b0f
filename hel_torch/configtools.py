"""Typed configs: nested dataclasses loaded from YAML plus ``KEY=VALUE`` command-line overrides.

A field whose type is a dataclass is a section (a YAML mapping); any other field is a leaf of type ``bool``, ``int``,
``float``, ``str``, ``Literal[...]``, a union of these such as ``X | None``, or a ``list[...]`` of one of them (bounds
and choices then apply to each item, ``min_items`` to the list). A float must be finite: NaN or infinity in a config
is always a typo or an overflow, and would only surface as NaN metrics at the end of a run. Everything is validated
once, here, so
the rest of the program can trust the types; each problem is a one-line ConfigError naming its source (a file or
``override``), the dotted field and what is wrong, e.g. ``run.yaml: model.lr must be > 0, got -1.0``::

    @dataclass
    class Config:
        lr: float = field_range(0.1, gt=0, help="learning rate")
        model: Model = field(default_factory=Model)

    cfg = load_config(Config, "run.yaml", ["model.features=compact"])
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import operator
import re
import reprlib
import types
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

import yaml

T = TypeVar("T")
KeyPath = tuple[Any, ...]
# Says which source ("run.yaml", "override") a key path came from, so each message can blame the right one.
Blame = Callable[[KeyPath], str]

_BOUNDS = {"gt": (operator.gt, ">"), "ge": (operator.ge, ">="), "lt": (operator.lt, "<"), "le": (operator.le, "<=")}
_TYPE_NAMES = {bool: "true or false", int: "an integer", float: "a number", str: "a string", type(None): "null"}
# PyYAML follows YAML 1.1, which reads an exponent without a dot ("1e-3") as a string; accept that spelling for
# float fields, since it is the usual way to write a learning rate.
_EXPONENT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")
_MISMATCH = object()
# reprlib keeps huge values short, and repr escapes newlines, so messages stay on one line.
_show = reprlib.repr


class ConfigError(ValueError):
    """A bad config file, key or value; the message is one line naming the source, the field and the problem."""


def field_range(
    default: Any,
    *,
    ge: Any = None,
    gt: Any = None,
    le: Any = None,
    lt: Any = None,
    choices: Iterable[Any] | None = None,
    min_items: int | None = None,
    help: str = "",
) -> Any:
    """A dataclass field with a default, bounds and/or allowed values checked on loading, and a help string.

    ``min_items`` is for list fields: e.g. 1 where an empty list would mean a command that does nothing.
    """
    metadata = {"ge": ge, "gt": gt, "le": le, "lt": lt, "choices": None if choices is None else tuple(choices)}
    metadata["min_items"] = min_items
    metadata["help"] = help
    if isinstance(default, list):  # each instance gets its own copy of a list default
        return dataclasses.field(default_factory=lambda: list(default), metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def from_dict(cls: type[T], data: Mapping[str, Any], *, source: str = "config") -> T:
    """Build the dataclass ``cls`` from plain data such as parsed YAML; missing keys keep their defaults.

    Raises ConfigError, prefixed with ``source`` (a file name, or "override"), for an unknown key, a value of the
    wrong type or out of range, a section that is not a mapping, or a missing key that has no default.
    """
    return _build(cls, data, (), lambda _path: source, None)


def to_dict(obj: Any) -> dict[str, Any]:
    """The config as nested plain dicts, e.g. to save the resolved config of a run; ``from_dict`` reads it back."""
    return dataclasses.asdict(obj)


def to_flat_dict(obj: Any) -> dict[str, Any]:
    """The config as one level of dotted keys, ``{"model.lr": 1.0, ...}``."""
    flat: dict[str, Any] = {}

    def walk(prefix: str, tree: dict) -> None:
        for key, value in tree.items():
            if isinstance(value, dict):
                walk(f"{prefix}{key}.", value)
            else:
                flat[f"{prefix}{key}"] = value

    walk("", to_dict(obj))
    return flat


def parse_overrides(items: Iterable[str]) -> dict[str, Any]:
    """Turn ``["model.lr=0.5", "agent=random"]`` into ``{"model": {"lr": 0.5}, "agent": "random"}``.

    Values are read as YAML, so ``0.5`` is a float, ``true`` a bool, ``null`` None and ``abc`` a string. A later
    item wins over an earlier one that sets the same key or one of its parents.
    """
    tree: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        parts = key.split(".")
        if not sep or not all(parts):
            raise ConfigError(f"override {item!r}: expected KEY=VALUE")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigError(f"override {item!r}: invalid YAML value ({_problem(exc)})") from exc
        node = tree
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                node[part] = {}
            node = node[part]
        node[parts[-1]] = value
    return tree


def load_config(cls: type[T], path: str | Path | None, overrides: Iterable[str] = ()) -> T:
    """Load ``cls`` from a YAML file (None, or an empty file, means all defaults) with ``overrides`` on top.

    Problems with keys or values given in ``overrides`` are reported with the source "override", the others with
    the file name.
    """
    name = "config" if path is None else str(path)
    data = {} if path is None else _read_yaml(path)
    if not isinstance(data, Mapping):
        raise ConfigError(f"{name}: {_not_a_mapping((), data)}")
    over = parse_overrides(overrides)
    return _build(cls, _merge(data, over), (), lambda key_path: "override" if _sets(over, key_path) else name, None)


def _read_yaml(path: str | Path) -> Any:
    try:
        # Bytes, not text, so that YAML's own encoding detection applies rather than the locale's encoding.
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read config {str(path)!r}: {exc.strerror}") from exc
    try:
        data = yaml.safe_load(raw)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = str(path) if mark is None else f"{path}:{mark.line + 1}"
        raise ConfigError(f"{where}: invalid YAML ({_problem(exc)})") from exc
    return {} if data is None else data


def _problem(exc: yaml.YAMLError) -> str:
    # PyYAML's full message spans several lines; its "problem" part alone is the readable summary.
    return " ".join(str(getattr(exc, "problem", None) or exc).split())


def _merge(base: Mapping[Any, Any], over: Mapping[Any, Any]) -> dict[Any, Any]:
    merged = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            value = _merge(merged[key], value)
        merged[key] = value
    return merged


def _sets(tree: Any, key_path: KeyPath) -> bool:
    """Whether the nested dict ``tree`` has a value at ``key_path``."""
    for key in key_path:
        if not isinstance(tree, Mapping) or key not in tree:
            return False
        tree = tree[key]
    return True


def _build(cls: type[T], data: Any, path: KeyPath, blame: Blame, base: T | None) -> T:
    """Check ``data`` against ``cls``; ``base`` (an instance, or None for the class defaults) fills absent keys."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{blame(path)}: {_not_a_mapping(path, data)}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    values = {}
    for key, value in data.items():
        where = (*path, key)
        if key not in fields:
            guess = difflib.get_close_matches(str(key), fields, n=1)
            hint = f" (did you mean '{_dotted((*path, guess[0]))}'?)" if guess else ""
            raise ConfigError(f"{blame(where)}: unknown key {_quote(_dotted(where))}{hint}")
        field_type = hints[key]
        if isinstance(field_type, type) and dataclasses.is_dataclass(field_type):
            # A partial section keeps the other values of its default (e.g. from a default_factory), not the
            # class defaults of the section's type.
            section_base = _default(fields[key]) if base is None else getattr(base, key)
            values[key] = _build(field_type, value, where, blame, section_base)
        else:
            values[key] = _check(field_type, value, fields[key].metadata, where, blame)
    if base is not None:
        return dataclasses.replace(base, **values)
    for key, f in fields.items():
        if key not in values and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{blame((*path, key))}: missing required key '{_dotted((*path, key))}'")
    return cls(**values)


def _default(f: dataclasses.Field[Any]) -> Any:
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None if f.default is dataclasses.MISSING else f.default


def _check(field_type: Any, value: Any, metadata: Mapping[str, Any], path: KeyPath, blame: Blame) -> Any:
    converted = _coerce(field_type, value)
    if converted is _MISMATCH:
        raise ConfigError(f"{blame(path)}: {_dotted(path)} must be {_describe(field_type)}, got {_show(value)}")
    if converted is None:
        return None
    min_items = metadata.get("min_items")
    if isinstance(converted, list) and min_items is not None and len(converted) < min_items:
        raise ConfigError(f"{blame(path)}: {_dotted(path)} must have at least {min_items} item(s), got {_show(value)}")
    for index, item in enumerate(converted if isinstance(converted, list) else [converted]):
        where = _dotted(path) + (f"[{index}]" if isinstance(converted, list) else "")
        if isinstance(item, float) and not math.isfinite(item):
            raise ConfigError(f"{blame(path)}: {where} must be a finite number, got {item}")
        for name, (within, symbol) in _BOUNDS.items():
            bound = metadata.get(name)
            if bound is not None and not within(item, bound):
                raise ConfigError(f"{blame(path)}: {where} must be {symbol} {bound}, got {_show(item)}")
        choices = metadata.get("choices")
        if choices is not None and item not in choices:
            allowed = ", ".join(map(repr, choices))
            raise ConfigError(f"{blame(path)}: {where} must be one of {allowed}, got {_show(item)}")
    return converted


def _coerce(field_type: Any, value: Any) -> Any:
    """``value`` as ``field_type``, or _MISMATCH."""
    if get_origin(field_type) in (Union, types.UnionType):
        for arm in get_args(field_type):
            converted = _coerce(arm, value)
            if converted is not _MISMATCH:
                return converted
        return _MISMATCH
    if get_origin(field_type) is list:
        if not isinstance(value, list):
            return _MISMATCH
        (item_type,) = get_args(field_type)
        items = [_coerce(item_type, item) for item in value]
        return _MISMATCH if any(item is _MISMATCH for item in items) else items
    if get_origin(field_type) is Literal:
        # Compare types too, since 1 == True in Python and Literal[1] must not accept true.
        allowed = get_args(field_type)
        return value if any(type(value) is type(a) and value == a for a in allowed) else _MISMATCH
    if field_type is float:
        if isinstance(value, str) and _EXPONENT.fullmatch(value):
            return float(value)
        return float(value) if type(value) in (int, float) else _MISMATCH
    if field_type in _TYPE_NAMES:
        # The exact type, because bool is a subclass of int: an int field must refuse true, a bool field 1.
        return value if type(value) is field_type else _MISMATCH
    raise TypeError(f"unsupported config field type {field_type!r}")


def _describe(field_type: Any) -> str:
    if get_origin(field_type) is list:
        return f"a list of items each {_describe(get_args(field_type)[0])}"
    if get_origin(field_type) in (Union, types.UnionType):
        return " or ".join(_describe(arm) for arm in get_args(field_type))
    if get_origin(field_type) is Literal:
        return "one of " + ", ".join(map(repr, get_args(field_type)))
    return _TYPE_NAMES[field_type]


def _not_a_mapping(path: KeyPath, value: Any) -> str:
    return f"{_dotted(path) or 'the top level'} must be a mapping, got {_show(value)}"


def _quote(text: str) -> str:
    """``'text'``, escaped as repr does if it holds a newline or another unprintable character (a key typed by
    mistake may), so that the message stays on one line."""
    return f"'{text}'" if text.isprintable() else repr(text)


def _dotted(path: KeyPath) -> str:
    return ".".join(map(str, path))
