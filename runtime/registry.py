"""Names -> implementations, imported lazily (python-can style): an unused method costs nothing."""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from runtime.errors import ConfigError


def resolve(family: str, table: Mapping[str, str], name: str) -> Any:
    """Import and return the object that `table[name]` ("module:attr") points to."""
    try:
        target = table[name]
    except KeyError:
        raise ConfigError(f"unknown {family} {name!r}; known: {', '.join(sorted(table))}") from None
    module_name, attr = target.split(":")
    return getattr(importlib.import_module(module_name), attr)
