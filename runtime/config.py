"""Loading TOML files into frozen, typed pydantic models.

One explicit file plus explicit overrides; no environment variables, no home-directory files.
A bad file fails with a ConfigError that names the file, the field and the reason.

Validation is strict, as TOML's values are typed: `true` is not 1.0, "yes" is not a bool, 1.0 is
not an int (an int is a float, and an array a tuple). NaN and infinity, which TOML can spell, are
refused in every field: a timeout of `inf` would disable the stop it sets.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from runtime.errors import ConfigError

M = TypeVar("M", bound=BaseModel)


class Frozen(BaseModel):
    """Base of every config model: immutable, unknown keys rejected (a typo is an error), only
    finite numbers."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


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
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from exc


def _plain(value: Any) -> Any:
    # numpy scalars from a tuning grid's overrides; anything else (a TOML date) is no config value
    if hasattr(value, "item"):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not a config value")


def _where_unplain(value: Any, at: str = "") -> str | None:
    """The dotted key of the first value JSON cannot carry (a TOML date or time), or None."""
    if isinstance(value, Mapping):
        for key, item in value.items():
            found = _where_unplain(item, f"{at}.{key}" if at else str(key))
            if found is not None:
                return found
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value):
            found = _where_unplain(item, f"{at}[{i}]")
            if found is not None:
                return found
    elif not isinstance(value, str | int | float | bool | type(None)) and not hasattr(value, "item"):
        return at
    return None


def validate(model: type[M], data: Mapping[str, Any], source: str) -> M:
    # Through JSON so that strict mode judges the file's own types (an array is a tuple there,
    # while in Python mode strict refuses a list for a tuple field).
    try:
        text = json.dumps(data, default=_plain)
    except (TypeError, ValueError) as exc:
        where = _where_unplain(data)
        raise ConfigError(f"{source}: {where}: {exc}" if where else f"{source}: {exc}") from None
    try:
        return model.model_validate_json(text, strict=True)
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


@contextmanager
def naming_overrides(path: Path, overrides: Mapping[str, Any] | None, loader_key: str) -> Iterator[None]:
    """Around loading `path` with command-line `overrides`: refuse one of `loader_key` (the loader
    sets it), and add the overrides applied to a ConfigError raised inside, since the file may be
    fine and an override the culprit."""
    if overrides and loader_key in overrides:
        raise ConfigError(f"{path}: {loader_key}: set by the loader, not overridable")
    try:
        yield
    except ConfigError as exc:
        if not overrides:
            raise
        raise ConfigError(f"{exc}\n  (overridden: {', '.join(sorted(overrides))})") from exc
