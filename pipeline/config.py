"""The configs of the pipeline's catalog sections, read by the library's one strict loader.

`load_config` and `config_dict` are `shapeflow_model`'s (see shapeflow_model/config.py): unknown keys
refused, types checked, the class's own checks, one `ConfigError` naming where. `load_section` reads a
catalog section with them (or with the class's `from_section`, for one that composes several configs).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, TypeVar

from shapeflow_model import config_dict, load_config

__all__ = ["config_dict", "load_config", "load_section"]

C = TypeVar("C")


def load_section(cls: type[C], data: Mapping[str, Any] | None, where: str) -> C:
    """A catalog section's config: `cls.from_section(data, where)` for a class that composes several
    configs in one flat section, else `load_config`."""
    custom = getattr(cls, "from_section", None)
    return custom(data or {}, where) if custom else load_config(cls, data, where)
