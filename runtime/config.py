"""Loading TOML files into frozen, typed pydantic models.

One explicit file plus explicit overrides; no environment variables, no home-directory files.
A bad file fails with a ConfigError that names the file, the field and the reason.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from runtime.errors import ConfigError

M = TypeVar("M", bound=BaseModel)


class Frozen(BaseModel):
    """Base of every config model: immutable, unknown keys rejected (a typo is an error)."""

    model_config = ConfigDict(frozen=True, extra="forbid")


def format_validation_error(source: str, err: ValidationError) -> str:
    lines = [f"{source}: {err.error_count()} invalid field(s)"]
    for item in err.errors():
        where = ".".join(str(p) for p in item["loc"]) or "<root>"
        lines.append(f"  {where}: {item['msg']} (got {item.get('input')!r})")
    return "\n".join(lines)


def read_toml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc


def validate(model: type[M], data: Mapping[str, Any], source: str) -> M:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(source, exc)) from exc


def apply_overrides(data: dict[str, Any], overrides: Mapping[str, Any], source: str) -> None:
    """Set each dotted key of `overrides` in `data` (missing tables are created)."""
    for dotted, value in overrides.items():
        node = data
        *parents, leaf = dotted.split(".")
        for depth, key in enumerate(parents):
            node = node.setdefault(key, {})
            if not isinstance(node, dict):
                table = ".".join(parents[: depth + 1])
                raise ConfigError(f"{source}: cannot set {dotted}: {table} is a value, not a table")
        node[leaf] = value


def parse_assignments(items: Sequence[str], option: str = "--set") -> dict[str, Any]:
    """`KEY=VALUE` strings (a command line's overrides) as dotted keys and values. VALUE is read as
    a TOML value (0.25, true, [1, 2], "text"); what is not one is taken as a bare string, so that
    `model=dynamic` needs no shell quoting."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key or any(not part for part in key.split(".")):
            raise ConfigError(f"{option} {item!r}: expected KEY=VALUE (e.g. predictor.atp.n_l=12)")
        try:
            out[key] = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = text.strip()
    return out


def load(model: type[M], path: str | Path, overrides: Mapping[str, Any] | None = None) -> M:
    """Read a TOML file into `model`; `overrides` (dotted keys) replace values before validation."""
    data = read_toml(path)
    apply_overrides(data, overrides or {}, str(path))
    return validate(model, data, str(path))
