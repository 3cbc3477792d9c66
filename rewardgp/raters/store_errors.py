"""What a rating store raises when a file, a run or an answer does not agree with it."""

from __future__ import annotations

from typing import Any


class StoreMismatchError(ValueError):
    """The store does not agree with the run that opened it (another run, or a diverged one)."""


class StoreCorruptError(ValueError):
    """The store's file was changed in place: rows fail their checksum, or SQLite finds it damaged.

    Attributes:
        rows: For each table with rows that fail their checksum, their keys (empty when SQLite
            itself reports the damage).
    """

    def __init__(self, message: str, *, rows: dict[str, list[Any]] | None = None) -> None:
        super().__init__(message)
        self.rows = rows or {}


class NotAStoreError(ValueError):
    """The file is not a rating store: empty, not an SQLite database, or one without the store's tables."""


class QueryClosedError(ValueError):
    """An answer to a query that is not open: unknown, already answered, or skipped."""
