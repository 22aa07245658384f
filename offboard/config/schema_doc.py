"""Human-readable documentation rendered from :class:`~offboard.config.schema.Field` tables.

The Field declarations are the one place a key's kind, unit, range, default and meaning
are written; this renders them as Markdown, one table per config table::

    | key | type | unit | allowed | default | meaning |
    |---|---|---|---|---|---|
    | `radius_m` | number | m | 0.5 .. 500 | required | circle radius |

A :class:`Table` is a heading, an optional paragraph (what the fields cannot say: what the
table is for, rules between keys) and its fields. A list field that declares ``item`` shows
the item's kind and range ("list of 3-vectors", "each -10000 .. 10000").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from offboard.config.schema import VEC3, Field

__all__ = ["Table", "allowed_text", "default_text", "field_row", "kind_text", "render_markdown"]

HEADER = "| key | type | unit | allowed | default | meaning |\n|---|---|---|---|---|---|"

_KIND_TEXT = {float: "number", int: "integer", bool: "true / false", str: "string",
              list: "list", dict: "table", VEC3: "3-vector"}


@dataclass(frozen=True)
class Table:
    """One config table as documentation: ``title`` (Markdown, e.g. "``[wind]``"), what
    the fields alone do not say (``note``), and ``fields`` (may be empty: a free-form
    table)."""

    title: str
    fields: Sequence[Field] = ()
    note: str = ""


def kind_text(field: Field) -> str:
    """``"number"``, ``"3-vector"``, ``"list of 3-vectors"`` ..."""
    if field.kind is list and field.item is not None:
        return f"list of {_KIND_TEXT[field.item.kind]}s"
    return _KIND_TEXT[field.kind]


def allowed_text(field: Field) -> str:
    """The allowed values without the unit: ``"0.5 .. 500"``, ``"each -20 .. 20"`` (a
    vector's components, a list's items), ``'"ccw" | "cw"'``, ``"any"``; ``"-"`` for a
    table or a list of tables (each has its own)."""
    if field.kind is list and field.item is not None:
        inner = allowed_text(field.item)
        return inner if inner.startswith("each ") or inner == "any" else f"each {inner}"
    if field.kind in (dict, list):
        return "-"  # a sub-table or a list of them: documented as its own table
    if field.choices is not None:
        return " \\| ".join(_value_text(choice) for choice in field.choices)
    low, high = field.min, field.max
    if low is not None and high is not None:
        text = f"{low:g} .. {high:g}"
    elif low is not None:
        text = f">= {low:g}"
    elif high is not None:
        text = f"<= {high:g}"
    else:
        return "any"
    return f"each {text}" if field.kind is VEC3 else text


def default_text(field: Field) -> str:
    """``"required"``, ``"unset"`` (None: the meaning says what then), or the value as
    it would be written in TOML."""
    if field.required:
        return "required"
    if field.default is None:
        return "unset"
    return _value_text(field.default)


def field_row(field: Field) -> str:
    """One Markdown table row for ``field``."""
    unit = (field.item.unit if field.kind is list and field.item is not None else field.unit)
    cells = (f"`{field.key}`", kind_text(field), unit or "-", allowed_text(field),
             default_text(field), field.doc)
    return "| " + " | ".join(cell.replace("|", "\\|") if i == 5 else cell
                             for i, cell in enumerate(cells)) + " |"


def render_markdown(tables: Sequence[Table], title: str, intro: str = "") -> str:
    """The Markdown document: ``# title``, ``intro``, then each table."""
    parts = [f"# {title}\n"]
    if intro:
        parts.append(intro.strip() + "\n")
    for table in tables:
        parts.append(f"## {table.title}\n")
        if table.note:
            parts.append(table.note.strip() + "\n")
        if table.fields:
            parts.append(HEADER + "\n" + "\n".join(field_row(f) for f in table.fields) + "\n")
    return "\n".join(parts)


def _value_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_value_text(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{}" if not value else str(value)
    return str(value)
