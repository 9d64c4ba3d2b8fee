"""Keyset (cursor) pagination with a sort field: stable under inserts, no OFFSET scans."""

from __future__ import annotations

import base64
import datetime as dt
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Select, and_, or_
from sqlalchemy.orm import Session

from service.api.errors import ApiError


@dataclass(frozen=True)
class SortKey:
    """A sortable field: its SQL expression and how to read the same value off a row (for the cursor)."""

    expr: Any
    value: Callable[[Any], Any]


def column_key(column: Any) -> SortKey:
    return SortKey(column, lambda row, name=column.key: getattr(row, name))


def parse_sort(sort: str, columns: Mapping[str, SortKey]) -> tuple[str, SortKey, bool]:
    """'-created_at' -> (name, column, descending)."""
    descending = sort.startswith("-")
    name = sort.lstrip("-+")
    if name not in columns:
        raise ApiError(
            422,
            "Invalid Request",
            f"sort: {sort!r} is not accepted; use one of {sorted(columns)} (prefix '-' for descending)",
        )
    return name, columns[name], descending


def _encode(name: str, value: Any, ident: int) -> str:
    if isinstance(value, dt.datetime):
        value = {"dt": value.isoformat()}
    raw = json.dumps([name, value, ident]).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def _decode(cursor: str, name: str) -> tuple[Any, int]:
    try:
        padded = cursor + "=" * (-len(cursor) % 4)
        field, value, ident = json.loads(base64.urlsafe_b64decode(padded))
    except (ValueError, TypeError) as exc:
        raise ApiError(
            422,
            "Invalid Request",
            "cursor: not a cursor this API issued; pass the `next_cursor` of the previous page unchanged",
        ) from exc
    if field != name:
        raise ApiError(
            422,
            "Invalid Request",
            f"cursor: it was issued for sort {field!r}, not {name!r}; keep the same sort while paging",
        )
    if isinstance(value, dict) and "dt" in value:
        value = dt.datetime.fromisoformat(value["dt"])
    return value, int(ident)


def paginate(
    session: Session,
    stmt: Select[Any],
    *,
    sort: str,
    columns: Mapping[str, SortKey],
    id_column: Any,
    cursor: str | None,
    limit: int,
) -> tuple[list[Any], str | None]:
    """Rows of `stmt` (one ORM entity per row) ordered by `sort` then id, after `cursor`."""
    name, key, descending = parse_sort(sort, columns)
    column = key.expr
    if cursor is not None:
        value, ident = _decode(cursor, name)
        if descending:
            stmt = stmt.where(or_(column < value, and_(column == value, id_column < ident)))
        else:
            stmt = stmt.where(or_(column > value, and_(column == value, id_column > ident)))
    order = (column.desc(), id_column.desc()) if descending else (column.asc(), id_column.asc())
    rows = list(session.scalars(stmt.order_by(*order).limit(limit + 1)))
    more = len(rows) > limit
    rows = rows[:limit]
    if not more or not rows:
        return rows, None
    last = rows[-1]
    return rows, _encode(name, key.value(last), last.id)
