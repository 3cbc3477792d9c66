"""The rating store's tables, its rows' checksums, and the migrations from earlier schemas.

:class:`~rewardgp.raters.store.RatingStore` reads and writes through these. Every row carries
a SHA-256 checksum of its other columns (:func:`checksum`), written with the row
(:func:`insert`); the table definitions carry one in meta ``schema_checksum``
(:func:`schema_digest`).

Versions:

1. No checksums, WAL journal.
2. A checksum on every row and on the table definitions; a rollout is asked about once.
3. (This one.) Comparison questions: ``queries.second_rollout_id`` (``NULL`` for a rating
   question) and the ``comparisons`` table of their answers. A rollout is still rated at most
   once; a pair is asked at most once per iteration.

:func:`migrate` brings a store of version 1 or 2 to this one in place, inside the caller's
transaction (all or nothing), after verifying every checksum the old version has.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import operator
import sqlite3
import struct
from collections.abc import Iterable, Sequence
from typing import Any

import torch

SCHEMA_VERSION = 3

SCHEMA = """
CREATE TABLE meta (
    key TEXT PRIMARY KEY,
    value TEXT NOT NULL,
    checksum TEXT
);
CREATE TABLE rollouts (
    rollout_id INTEGER PRIMARY KEY,
    iteration INTEGER NOT NULL,
    outcome TEXT NOT NULL,
    context TEXT,
    parameters TEXT,
    path BLOB,
    path_shape TEXT,
    checksum TEXT
);
CREATE TABLE renderings (
    rollout_id INTEGER PRIMARY KEY REFERENCES rollouts(rollout_id),
    file TEXT NOT NULL,
    media_type TEXT NOT NULL,
    created REAL NOT NULL,
    checksum TEXT
);
CREATE TABLE queries (
    query_id INTEGER PRIMARY KEY AUTOINCREMENT,
    rollout_id INTEGER NOT NULL REFERENCES rollouts(rollout_id),
    iteration INTEGER NOT NULL,
    kind TEXT NOT NULL,
    acquisition_value REAL,
    ratio REAL,
    asked REAL NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('open', 'answered', 'skipped')),
    checksum TEXT,
    second_rollout_id INTEGER REFERENCES rollouts(rollout_id)
        CHECK (second_rollout_id IS NULL OR second_rollout_id != rollout_id)
);
CREATE UNIQUE INDEX queries_one_rating ON queries(rollout_id) WHERE second_rollout_id IS NULL;
CREATE UNIQUE INDEX queries_one_pair ON queries(iteration, rollout_id, second_rollout_id)
    WHERE second_rollout_id IS NOT NULL;
CREATE TABLE ratings (
    rating_id INTEGER PRIMARY KEY AUTOINCREMENT,
    query_id INTEGER NOT NULL UNIQUE REFERENCES queries(query_id),
    rollout_id INTEGER NOT NULL,
    value REAL,
    rater TEXT NOT NULL,
    time REAL NOT NULL,
    rater_state BLOB,
    checksum TEXT
);
CREATE TABLE comparisons (
    comparison_id INTEGER PRIMARY KEY AUTOINCREMENT,
    query_id INTEGER NOT NULL UNIQUE REFERENCES queries(query_id),
    first_id INTEGER NOT NULL,
    second_id INTEGER NOT NULL,
    answer REAL CHECK (answer IS NULL OR answer IN (1.0, -1.0, 0.0)),
    rater TEXT NOT NULL,
    time REAL NOT NULL,
    rater_state BLOB,
    checksum TEXT
);
"""

_QUERIES_2 = (
    ("query_id", "integer"),
    ("rollout_id", "integer"),
    ("iteration", "integer"),
    ("kind", "text"),
    ("acquisition_value", "real"),
    ("ratio", "real"),
    ("asked", "real"),
    ("status", "text"),
)
_ANSWER = (("rater", "text"), ("time", "real"), ("rater_state", "blob"))
_COLUMNS_2: dict[str, tuple[tuple[str, str], ...]] = {
    "meta": (("key", "text"), ("value", "text")),
    "rollouts": (
        ("rollout_id", "integer"),
        ("iteration", "integer"),
        ("outcome", "text"),
        ("context", "text"),
        ("parameters", "text"),
        ("path", "blob"),
        ("path_shape", "text"),
    ),
    "renderings": (("rollout_id", "integer"), ("file", "text"), ("media_type", "text"), ("created", "real")),
    "queries": _QUERIES_2,
    "ratings": (
        ("rating_id", "integer"),
        ("query_id", "integer"),
        ("rollout_id", "integer"),
        ("value", "real"),
        *_ANSWER,
    ),
}
#: Each table's columns (without the checksum) in their declared order, with the storage class
#: SQLite keeps a non-NULL value in; the checksum covers exactly these.
COLUMNS: dict[str, tuple[tuple[str, str], ...]] = {
    **_COLUMNS_2,
    "queries": (*_QUERIES_2, ("second_rollout_id", "integer")),
    "comparisons": (
        ("comparison_id", "integer"),
        ("query_id", "integer"),
        ("first_id", "integer"),
        ("second_id", "integer"),
        ("answer", "real"),
        *_ANSWER,
    ),
}
#: Each table's key, named in reports of rows that fail their checksum.
KEYS = {
    "meta": "key",
    "rollouts": "rollout_id",
    "renderings": "rollout_id",
    "queries": "query_id",
    "ratings": "rating_id",
    "comparisons": "comparison_id",
}
#: The tables a store of any version has (``comparisons`` came with version 3).
TABLES_OF_EVERY_VERSION = ("meta", "rollouts", "renderings", "queries", "ratings")
_GENERATED = {"queries": "query_id", "ratings": "rating_id", "comparisons": "comparison_id"}  # AUTOINCREMENT


# ---------------------------------------------------------------------- values
def nan_to_none(x: float | None) -> float | None:
    """A REAL column's value: ``NULL`` for ``nan`` (skipped, not nominated)."""
    return None if x is None or math.isnan(float(x)) else float(x)


def none_to_nan(x: float | None) -> float:
    """A REAL column's value read back: ``nan`` for ``NULL``."""
    return math.nan if x is None else float(x)


def state_bytes(state: Any) -> bytes:
    """A rater's ``state_dict()`` as a blob (``torch.save``: tensors and plain values)."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    return buffer.getvalue()


def state_from_bytes(data: bytes) -> Any:
    """The state a :func:`state_bytes` blob holds, loaded without running code (``weights_only``)."""
    return torch.load(io.BytesIO(data), weights_only=True)


# ---------------------------------------------------------------------- checksums
def checksum(table: str, cells: Iterable[tuple[str, Any]]) -> str:
    """SHA-256 (hex) of a row: its table and each column's storage class and value, length-prefixed.

    ``cells`` are ``(storage class, value)`` pairs in the table's column order, as SQLite's
    ``typeof()`` names them; text may come as ``str`` or as its UTF-8 bytes.
    """
    digest = hashlib.sha256(table.encode())
    for storage, value in cells:
        if storage == "null":
            data = b""
        elif storage == "integer":
            data = str(int(value)).encode()
        elif storage == "real":
            data = struct.pack("<d", float(value) + 0.0)  # SQLite keeps -0.0 as 0.0
        elif storage == "text":
            data = value if isinstance(value, bytes) else str(value).encode()
        else:
            data = bytes(value)
        digest.update(storage[0].encode() + len(data).to_bytes(8, "little") + data)
    return digest.hexdigest()


def normalised(table: str, row: dict[str, Any]) -> list[Any]:
    """The row's values in column order, as SQLite will return them (``nan`` -> ``NULL``)."""
    values = []
    for column, storage in COLUMNS[table]:
        value = row.get(column)
        if value is None or (isinstance(value, float) and math.isnan(value)):
            value = None
        elif storage == "integer":
            value = operator.index(value)
        elif storage == "real":
            value = float(value)
        elif storage == "text":
            if not isinstance(value, str):
                raise TypeError(f"{table}.{column} takes text; got {type(value).__name__}")
        else:
            value = bytes(value)
        values.append(value)
    return values


def row_checksum(table: str, values: Sequence[Any]) -> str:
    """The checksum of a row given as :func:`normalised` values."""
    cells = (("null" if v is None else storage, v) for v, (_, storage) in zip(values, COLUMNS[table], strict=True))
    return checksum(table, cells)


def typed_select(table: str, *, lead: str | None = None, columns: dict[str, Any] | None = None) -> str:
    """``SELECT key, checksum, typeof(c1), c1, ...``: what a checksum is verified from."""
    typed = ", ".join(f"typeof({column}), {column}" for column, _ in (columns or COLUMNS)[table])
    return f"SELECT {lead or KEYS[table]}, checksum, {typed} FROM {table}"


def typed_cells(row: Sequence[Any]) -> list[tuple[str, Any]]:
    """The ``(storage class, value)`` pairs of a row read with :func:`typed_select`."""
    return [(t.decode() if isinstance(t, bytes) else t, v) for t, v in zip(row[2::2], row[3::2], strict=True)]


def checksum_holds(table: str, row: Sequence[Any]) -> bool:
    """Whether a row read with :func:`typed_select` matches its stored checksum."""
    stored = row[1].decode(errors="replace") if isinstance(row[1], bytes) else row[1]
    return stored == checksum(table, typed_cells(row))


def insert(c: sqlite3.Connection, table: str, row: dict[str, Any], *, replace: bool = False) -> int:
    """Insert (or replace) one row with its checksum; returns its rowid."""
    verb = "INSERT OR REPLACE" if replace else "INSERT"
    columns = [column for column, _ in COLUMNS[table]]
    values = normalised(table, row)
    generated = _GENERATED.get(table)
    if generated is not None and row.get(generated) is None:  # the id is known only once inserted
        keep = [j for j, column in enumerate(columns) if column != generated]
        cur = c.execute(
            f"{verb} INTO {table} ({', '.join(columns[j] for j in keep)}) VALUES ({', '.join('?' * len(keep))})",
            [values[j] for j in keep],
        )
        values[columns.index(generated)] = cur.lastrowid
        c.execute(f"UPDATE {table} SET checksum = ? WHERE rowid = ?", (row_checksum(table, values), cur.lastrowid))
        return int(cur.lastrowid)
    cur = c.execute(
        f"{verb} INTO {table} ({', '.join(columns)}, checksum) VALUES ({', '.join('?' * (len(columns) + 1))})",
        [*values, row_checksum(table, values)],
    )
    return int(cur.lastrowid)


def bad_rows(c: sqlite3.Connection, *, columns: dict[str, Any] | None = None) -> dict[str, list[Any]]:
    """For each table with rows that fail their checksum, their keys (one pass over each table)."""
    bad: dict[str, list[Any]] = {}
    for table in columns or COLUMNS:
        for row in c.execute(typed_select(table, columns=columns)):
            if not checksum_holds(table, row):
                key = row[0].decode(errors="replace") if isinstance(row[0], bytes) else row[0]
                bad.setdefault(table, []).append(key)
    return bad


def schema_digest(c: sqlite3.Connection) -> str:
    """SHA-256 of the store's table and index definitions (``sqlite_master``), kept in meta ``schema_checksum``."""
    rows = c.execute("SELECT type, name, tbl_name, sql FROM sqlite_master ORDER BY type, name").fetchall()
    return checksum("sqlite_master", (("null" if v is None else "text", v) for row in rows for v in row))


def create(c: sqlite3.Connection) -> None:
    """The tables of an empty store, with its schema version and checksum (in the caller's transaction)."""
    for statement in SCHEMA.split(";"):
        if statement.strip():
            c.execute(statement)
    insert(c, "meta", {"key": "schema_version", "value": json.dumps(SCHEMA_VERSION)})
    insert(c, "meta", {"key": "schema_checksum", "value": json.dumps(schema_digest(c))})


# ---------------------------------------------------------------------- migrations
class MigrationError(ValueError):
    """An old store fails its own checks (checksums) and is not migrated."""

    def __init__(self, message: str, *, rows: dict[str, list[Any]] | None = None) -> None:
        super().__init__(message)
        self.rows = rows or {}


def migrate(c: sqlite3.Connection, version: int) -> None:
    """Bring a store of schema ``version`` (1 or 2) to :data:`SCHEMA_VERSION`, in the caller's transaction.

    Needs foreign-key enforcement off (``PRAGMA foreign_keys`` cannot change inside a
    transaction: the caller turns it off before), since ``queries`` is rebuilt under its
    answers; the references are checked (``PRAGMA foreign_key_check``) before it returns.

    Raises:
        MigrationError: If a version-2 store's rows or table definitions fail their checksums
            (it was changed in place; nothing is migrated).
    """
    if version == 1:
        _from_1(c)
    _from_2(c)
    broken = c.execute("PRAGMA foreign_key_check").fetchall()
    if broken:
        raise MigrationError(f"its references do not hold after migrating ({len(broken)} rows)")


def _from_1(c: sqlite3.Connection) -> None:
    """Schema 1 -> 2: a checksum column on every table, computed for the rows already there."""
    for table in _COLUMNS_2:
        c.execute(f"ALTER TABLE {table} ADD COLUMN checksum TEXT")
    c.execute("UPDATE meta SET value = '2' WHERE key = 'schema_version'")
    c.execute("INSERT INTO meta (key, value) VALUES ('schema_checksum', ?)", (json.dumps(schema_digest(c)),))
    for table in _COLUMNS_2:
        for row in c.execute(typed_select(table, lead="rowid", columns=_COLUMNS_2)).fetchall():
            c.execute(f"UPDATE {table} SET checksum = ? WHERE rowid = ?", (checksum(table, typed_cells(row)), row[0]))


def _from_2(c: sqlite3.Connection) -> None:
    """Schema 2 -> 3: ``queries`` rebuilt with ``second_rollout_id``, the ``comparisons`` table added.

    Every schema-2 checksum is verified first; then the rows of ``queries`` (all rating
    questions) are copied with their ids, the AUTOINCREMENT sequence kept, and their
    checksums recomputed over the new column.
    """
    recorded = c.execute("SELECT value FROM meta WHERE key = 'schema_checksum'").fetchone()
    digest = json.dumps(schema_digest(c))
    if recorded is None or (recorded[0].decode() if isinstance(recorded[0], bytes) else recorded[0]) != digest:
        raise MigrationError("its table definitions (sqlite_master) were changed in place")
    bad = bad_rows(c, columns=_COLUMNS_2)
    if bad:
        raise MigrationError("rows no longer match their checksum", rows=bad)
    sequence = c.execute("SELECT seq FROM sqlite_sequence WHERE name = 'queries'").fetchone()
    statements = [s for s in SCHEMA.split(";") if s.strip()]
    new_queries = next(s for s in statements if "CREATE TABLE queries" in s).replace(
        "CREATE TABLE queries", "CREATE TABLE queries_3"
    )
    old = ", ".join(column for column, _ in _QUERIES_2)
    c.execute(new_queries)
    c.execute(f"INSERT INTO queries_3 ({old}) SELECT {old} FROM queries ORDER BY query_id")
    c.execute("DROP TABLE queries")
    c.execute("ALTER TABLE queries_3 RENAME TO queries")
    if sequence is not None:
        c.execute("UPDATE sqlite_sequence SET seq = MAX(seq, ?) WHERE name = 'queries'", (sequence[0],))
    for statement in statements:
        if "CREATE UNIQUE INDEX queries_" in statement or "CREATE TABLE comparisons" in statement:
            c.execute(statement)
    for row in c.execute(typed_select("queries", lead="rowid")).fetchall():
        c.execute("UPDATE queries SET checksum = ? WHERE rowid = ?", (checksum("queries", typed_cells(row)), row[0]))
    for key, value in (("schema_version", SCHEMA_VERSION), ("schema_checksum", schema_digest(c))):
        insert(c, "meta", {"key": key, "value": json.dumps(value)}, replace=True)
