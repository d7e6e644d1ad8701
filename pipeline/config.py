"""The one strict loader of configs: frozen dataclasses built from plain mappings (YAML, JSON, CLI).

`load_config(cls, data, where)` refuses unknown keys (listing the valid ones), checks every value against
the field's type hint (an int is accepted for a float and becomes one, so that equal configs compare and
hash equal; a list becomes a tuple), then lets the class check its own ranges. Every mistake raises one
error, `ConfigError`, that names `where` (e.g. "data_catalog.yaml: catalog 'demo'.assets") and the key.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from pipeline.errors import ConfigError

C = TypeVar("C")

_KIND_WORDS = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


def _coerce(value: Any, hint: Any, name: str) -> Any:
    """`value` checked against type hint `hint` (coerced where lossless); ConfigError naming `name`."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any or isinstance(hint, typing.TypeVar):
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        for option in options:
            try:
                return _coerce(value, option, name)
            except ConfigError:
                continue
        words = " or ".join(_KIND_WORDS.get(a, getattr(a, "__name__", str(a))) for a in options)
        raise ConfigError(f"{name} must be {words}{' or null' if type(None) in args else ''}, got {value!r}")
    if hint in _KIND_WORDS:
        ok = isinstance(value, hint) and (hint is bool or not isinstance(value, bool))
        if hint is float and isinstance(value, int) and not isinstance(value, bool):
            return float(value)
        if not ok:
            raise ConfigError(f"{name} must be {_KIND_WORDS[hint]}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{name} must be a list, got {value!r}")
        item = args[0] if args else Any
        return tuple(_coerce(v, item, f"{name}[{k}]") for k, v in enumerate(value))
    if origin is dict or hint is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{name} must be a mapping, got {value!r}")
        return dict(value)
    return value


def load_config(cls: type[C], data: Mapping[str, Any] | None, where: str | None = None) -> C:
    """An instance of the frozen dataclass `cls` from `data` (None: the defaults). See the module doc."""
    where = where or cls.__name__
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(map(str, data)) - set(names))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; valid keys are {names}")
    hints = typing.get_type_hints(cls)
    try:
        kwargs = {key: _coerce(value, hints.get(key, Any), key) for key, value in data.items()}
        return cls(**kwargs)
    except ConfigError as exc:
        message = str(exc)
        raise ConfigError(message if message.startswith(where) else f"{where}: {message}") from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def config_dict(config: Any) -> dict[str, Any]:
    """The JSON form of a config dataclass (tuples as lists): what `load_config` reads back."""
    return {
        f.name: list(v) if isinstance(v := getattr(config, f.name), tuple) else v
        for f in dataclasses.fields(config)
        if f.init
    }


def load_section(cls: type[C], data: Mapping[str, Any] | None, where: str) -> C:
    """A catalog section's config: `cls.from_section(data, where)` for a class that composes several
    configs in one flat section, else `load_config`."""
    custom = getattr(cls, "from_section", None)
    return custom(data or {}, where) if custom else load_config(cls, data, where)
