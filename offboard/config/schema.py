"""Validation of TOML configuration files: one error type, one declarative field spec.

Every config in the project (mission profiles, controller gains, vehicle presets) is
read the same way, in the spirit of PX4 parameters: each key is declared once with its
kind, default, range, unit and a line of documentation, and a bad file is rejected with
a message that names the file, the dotted key and what was allowed::

    aggressive_circle.toml: trajectory.radius_m = -3 is out of range (0.5 .. 500 m)
    aggressive_circle.toml: unknown key 'trajectory.raduis_m' (did you mean 'radius_m'?
        allowed: center_m, radius_m, ...)
    aggressive_circle.toml: missing required key 'trajectory.type'
    aggressive_circle.toml: sensors.delay_s must be a number, got 'abc'

Usage::

    FIELDS = (
        Field("radius_m", float, min=0.5, max=500.0, unit="m", doc="circle radius"),
        Field("direction", str, default="ccw", choices=("ccw", "cw")),
    )
    doc = load_toml(path)
    values = read_table(doc["trajectory"], FIELDS, where="trajectory", file=str(path))

``read_table`` checks one table and returns a plain dict with defaults filled in;
turning that dict into a frozen dataclass, and checks that involve several keys, are the
caller's job (raise ``ConfigError`` with ``dotted(where, key)`` for those too).
"""

from __future__ import annotations

import copy
import difflib
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

__all__ = [
    "REQUIRED",
    "VEC3",
    "ConfigError",
    "Field",
    "dotted",
    "load_toml",
    "read_table",
]


class ConfigError(ValueError):
    """A configuration file is missing, malformed or holds a disallowed value.

    ``str(error)`` is ``"<file>: <message>"``; ``file``, ``key`` (the dotted key, or
    ``None`` when the problem is the file as a whole) and ``message`` are kept as
    attributes for callers that format their own reports.
    """

    def __init__(self, file: str, message: str, key: str | None = None) -> None:
        super().__init__(f"{file}: {message}")
        self.file = file
        self.key = key
        self.message = message


class _Required:
    """Sentinel type of ``REQUIRED``: the key has no default and must be present."""

    def __repr__(self) -> str:
        return "REQUIRED"


REQUIRED: Final = _Required()

VEC3: Final = "vec3"
"""Field kind: a list (or tuple) of exactly three finite numbers, returned as
``tuple[float, float, float]``; ``min``/``max`` then bound each component."""

_KINDS: Final = (float, int, bool, str, list, dict, VEC3)
_KIND_NAMES: Final = {
    float: "a number",
    int: "an integer",
    bool: "true or false",
    str: "a string",
    list: "a list",
    dict: "a table",
    VEC3: "a list of 3 numbers",
}


@dataclass(frozen=True)
class Field:
    """Declaration of one key of a config table.

    kind: ``float`` (int accepted, bool and non-finite values rejected), ``int`` (bool
        rejected), ``bool``, ``str``, ``list`` (list or tuple, returned as a tuple;
        validate the items yourself), ``dict`` (a sub-table, returned as a dict) or
        ``VEC3``.
    default: the value used when the key is absent, or ``REQUIRED``.
    min, max: inclusive bounds for numbers and for each ``VEC3`` component.
    unit: printed after the range in messages and docs, e.g. ``"m/s"``.
    choices: the allowed values (for ``str`` fields, typically).
    doc: one line for generated documentation (``offboard.config.schema_doc``).
    item: for a ``list``, the declaration of each item: documentation shows its kind,
        unit and range; ``read_table`` leaves the items to the caller, who checks them
        against it.
    """

    key: str
    kind: Any = float
    default: Any = REQUIRED
    min: float | None = None
    max: float | None = None
    unit: str = ""
    choices: Sequence[Any] | None = None
    doc: str = ""
    item: Field | None = None

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise TypeError(f"Field {self.key!r}: unsupported kind {self.kind!r}")
        if self.item is not None and self.kind is not list:
            raise TypeError(f"Field {self.key!r}: only a list has an item declaration")

    @property
    def required(self) -> bool:
        """True when the key has no default."""
        return self.default is REQUIRED

    def allowed(self) -> str:
        """Human-readable allowed range, e.g. ``"0.5 .. 500 m"`` or ``">= 0 s"``."""
        unit = f" {self.unit}" if self.unit else ""
        if self.min is not None and self.max is not None:
            return f"{self.min:g} .. {self.max:g}{unit}"
        if self.min is not None:
            return f">= {self.min:g}{unit}"
        if self.max is not None:
            return f"<= {self.max:g}{unit}"
        return "any value"


def dotted(where: str, key: str) -> str:
    """The dotted key ``where.key`` (just ``key`` at the top level, ``where == ""``)."""
    return f"{where}.{key}" if where else key


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file into a dict.

    Raises ConfigError naming the file when it is missing or unreadable, and naming the
    file, line and column on a syntax error.
    """
    file = str(path)
    try:
        with open(path, "rb") as stream:
            return tomllib.load(stream)
    except FileNotFoundError:
        raise ConfigError(file, "file not found") from None
    except OSError as exc:
        raise ConfigError(file, f"cannot read file: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        # The message ends with "(at line L, column C)".
        raise ConfigError(file, f"TOML syntax error: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(file, f"not UTF-8 text: {exc}") from None


def read_table(
    table: Mapping[str, Any], fields: Sequence[Field], where: str, file: str
) -> dict[str, Any]:
    """Validate ``table`` against ``fields`` and return ``{key: value}`` for every field.

    ``where`` is the table's dotted path (``"trajectory"``, ``"wind.gust[0]"``, or ``""``
    for the top level) and ``file`` the file name, both used in error messages. Unknown
    keys, missing required keys, wrong kinds, out-of-range values and values outside
    ``choices`` raise ConfigError. Absent optional keys get (a copy of) their default.
    """
    if not isinstance(table, Mapping):
        raise ConfigError(file, f"{where or 'file'} must be a table, got {table!r}", where)
    by_key = {field.key: field for field in fields}
    for key in table:
        if key not in by_key:
            raise ConfigError(file, _unknown_key_message(where, key, by_key), dotted(where, key))
    values: dict[str, Any] = {}
    for field in fields:
        key = dotted(where, field.key)
        if field.key in table:
            values[field.key] = _check_value(table[field.key], field, key, file)
        elif field.required:
            raise ConfigError(file, f"missing required key '{key}'", key)
        else:
            values[field.key] = copy.deepcopy(field.default)
    return values


def _unknown_key_message(where: str, key: str, by_key: Mapping[str, Field]) -> str:
    close = difflib.get_close_matches(key, list(by_key), n=1)
    hint = f"did you mean '{close[0]}'? " if close else ""
    return f"unknown key '{dotted(where, key)}' ({hint}allowed: {', '.join(by_key) or 'none'})"


def _check_value(value: Any, field: Field, key: str, file: str) -> Any:
    if field.kind is VEC3:
        if not (
            isinstance(value, list | tuple) and len(value) == 3 and all(map(_is_number, value))
        ):
            raise ConfigError(file, f"{key} must be {_KIND_NAMES[VEC3]}, got {value!r}", key)
        checked = tuple(float(component) for component in value)
        if not all(map(math.isfinite, checked)):
            raise ConfigError(file, f"{key} must be finite, got {value!r}", key)
        for component in checked:
            _check_range(component, value, field, key, file)
        return checked
    if not _is_kind(value, field.kind):
        raise ConfigError(file, f"{key} must be {_KIND_NAMES[field.kind]}, got {value!r}", key)
    if field.kind is float:
        if not math.isfinite(value):
            raise ConfigError(file, f"{key} must be a finite number, got {value!r}", key)
        value = float(value)
    if field.kind in (float, int):
        _check_range(value, value, field, key, file)
    if field.choices is not None and value not in field.choices:
        allowed = ", ".join(repr(choice) for choice in field.choices)
        raise ConfigError(file, f"{key} = {value!r} is not one of {allowed}", key)
    if field.kind is list:
        return tuple(value)
    return value


def _check_range(number: float, shown: Any, field: Field, key: str, file: str) -> None:
    if (field.min is not None and number < field.min) or (
        field.max is not None and number > field.max
    ):
        what = "has a component" if field.kind is VEC3 else "is"
        message = f"{key} = {_show(shown)} {what} out of range ({field.allowed()})"
        raise ConfigError(file, message, key)


def _show(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    return repr(value) if isinstance(value, str) else str(value)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _is_kind(value: Any, kind: Any) -> bool:
    if kind is float:
        return _is_number(value)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind is dict:
        return isinstance(value, Mapping)
    if kind is list:
        return isinstance(value, list | tuple)
    return isinstance(value, kind)
