"""The rating store: every outcome, rendering, rating and comparison of a run in one SQLite file.

A person's ratings are the scarcest thing an active-reward-learning run has (Daniel et al.
2014: a few dozen answers train the reward model), so they are written down before the
learner sees them and are never lost when the run stops, however it stops. The store is a
log beside the learner's checkpoint (:mod:`rewardgp.experiment`): the checkpoint holds the
state after the last complete iteration, the store holds every question and answer. A
resumed run loads the checkpoint and re-executes the interrupted iteration; it is
deterministic, so it reaches the same questions again, and :func:`rewardgp.raters.asker.ask`
then answers them from the store instead of asking the rater a second time. The store only
records: asking is :mod:`rewardgp.raters.asker`'s job, export and import
:mod:`rewardgp.raters.exchange`'s.

One file holds it all. The store uses SQLite's rollback journal (``journal_mode=DELETE``,
``synchronous=EXTRA``): every write is one transaction that is in ``ratings.sqlite`` itself,
synced to disk, when the call returns, so an answer the page or the terminal acknowledges
cannot be left behind in a side file. The journal (``ratings.sqlite-journal``) exists only
while a transaction is being written; if a crash leaves one, it belongs to the store: keep it
beside the file, and the next open rolls the unfinished transaction back. To copy a store
that a run is using, call :meth:`RatingStore.backup`, which copies one consistent moment
through SQLite's backup API; a plain file copy is complete only when no write is under way.

Every row carries a SHA-256 checksum of its other columns, written with the row, and the
table definitions one (meta ``schema_checksum``); each time the store is opened they are
checked, with SQLite's ``PRAGMA integrity_check``: a file changed in place is refused with
:class:`StoreCorruptError` naming the rows affected, and an empty, a foreign or a non-SQLite
file with :class:`NotAStoreError`. A new store is built beside its path and linked into place
whole, so a store file is never empty. A store of an earlier schema version (1: no
checksums, WAL journal; 2: no comparisons) is copied beside itself
(``ratings.sqlite.schema-2.bak``) and migrated in place when opened, after its own checksums
verify (:mod:`rewardgp.raters.schema`).

Tables:

- ``meta``: the run's configuration, seed, planned iterations and rating scale (JSON values).
- ``rollouts``: every executed rollout: id, iteration, outcome features, context, parameters
  and the path a render needs (``float64`` blob, for the via-point task the joint angles).
- ``renderings``: the file of each rollout's animation, where one was made for a rater.
- ``queries``: each question: the rollout (of a comparison, the first and the
  ``second_rollout_id``), the iteration, why it was asked (``initial``, ``query``, ``all``), the
  acquisition value and ``sigma/sigma_n`` when it was nominated, when it was asked, and
  whether it is ``open``, ``answered`` or ``skipped``. A rollout is rated at most once, a pair
  compared at most once per iteration (unique indexes).
- ``ratings``: one answer per rating question: the value (``NULL`` when skipped), who gave
  it, when, and the programmed rater's state after it.
- ``comparisons``: one answer per comparison question: 1 (first better), -1 (second better),
  0 (about equal) or ``NULL`` (skipped), who gave it, when, and the rater's state after it
  (:mod:`rewardgp.raters.store_comparisons`).

:meth:`RatingStore.training_data` gives the ``(outcomes, ratings)`` a
:class:`~rewardgp.models.RewardGP` is trained on.
"""

from __future__ import annotations

import json
import math
import os
import sqlite3
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from rewardgp.raters import schema
from rewardgp.raters.feedback import KINDS, Comparison, Query, Rating
from rewardgp.raters.schema import COLUMNS, KEYS, SCHEMA_VERSION, checksum_holds, insert, typed_select
from rewardgp.raters.schema import nan_to_none as _nan_to_none
from rewardgp.raters.schema import none_to_nan as _none_to_nan
from rewardgp.raters.schema import state_bytes as _state_bytes
from rewardgp.raters.schema import state_from_bytes as _state_from_bytes
from rewardgp.raters.store_comparisons import ComparisonTable
from rewardgp.raters.store_errors import NotAStoreError, QueryClosedError, StoreCorruptError, StoreMismatchError
from rewardgp.tasks.base import Rollouts

_SQLITE_HEADER = b"SQLite format 3\x00"


def _floats(t: Tensor) -> str:
    return json.dumps([float(v) for v in t.detach().cpu().double().reshape(-1).tolist()])


def _connect(path: Path) -> sqlite3.Connection:
    conn = sqlite3.connect(path, check_same_thread=False, isolation_level=None, timeout=30.0)
    try:
        mode = conn.execute("PRAGMA journal_mode=DELETE").fetchone()[0]
    except sqlite3.OperationalError as err:
        conn.close()
        raise RuntimeError(
            f"could not switch {path} to the rollback journal ({err}): another process holds it open in WAL "
            "mode (a run of an older rewardgp?); stop it and open the store again"
        ) from err
    except BaseException:
        conn.close()
        raise
    if str(mode).lower() != "delete":
        conn.close()
        raise RuntimeError(f"could not switch {path} to the rollback journal (got {mode!r})")
    conn.execute("PRAGMA synchronous=EXTRA")  # FULL, and the folder synced when the journal is deleted
    conn.execute("PRAGMA foreign_keys=ON")
    return conn


def _create(path: Path) -> None:
    """Create an empty store at ``path`` whole or not at all: built beside it, then linked into place."""
    partial = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.new")
    partial.unlink(missing_ok=True)
    conn = _connect(partial)
    try:
        conn.execute("BEGIN IMMEDIATE")
        schema.create(conn)
        conn.execute("COMMIT")
    finally:
        conn.close()
    try:
        os.link(partial, path)  # fails if another process created the store meanwhile: theirs is kept
    except FileExistsError:
        pass
    except OSError:  # a file system without hard links
        if not path.exists():
            os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)


def _check_file(path: Path) -> None:
    """Refuse, by what it is, a file that cannot be a store (before SQLite would make it one)."""
    if path.is_dir():
        raise NotAStoreError(f"{path} is a folder, not a rating store")
    with path.open("rb") as f:
        head = f.read(len(_SQLITE_HEADER))
    if not head:
        raise NotAStoreError(
            f"{path} is an empty file (0 bytes), not a rating store: it was truncated or replaced; "
            "restore it from a copy, or move it away to start a new store"
        )
    if head != _SQLITE_HEADER:
        raise NotAStoreError(
            f"{path} is not a rating store: not an SQLite database (it begins {head!r}; if it was one, its first "
            "bytes were overwritten: restore it from a copy)"
        )


class RatingStore(ComparisonTable):
    """The SQLite file of one run's outcomes, renderings, questions and ratings.

    Thread-safe (one connection behind a lock), so that a web rater's request handlers can
    commit answers while the learner waits in :func:`~rewardgp.raters.asker.ask`. Every write
    is one transaction, in the file and durable when the call returns (rollback journal,
    ``synchronous=EXTRA``): a process killed at any moment leaves each write either done or
    not begun, and the file alone holds every finished one.

    Opening checks the whole file: SQLite's integrity check and every row's checksum, in one
    pass over each table. A store of schema version 1 or 2 is backed up beside itself and
    migrated (checksums added, WAL journal given up; the comparison table added), which needs
    it not to be open in another process. Comparisons: :class:`ComparisonTable`'s methods.

    Args:
        path: The database file (created with its folder if missing), conventionally
            ``RUN_DIR/ratings.sqlite``.

    Raises:
        NotAStoreError: If the file is empty, not an SQLite database, or a database without
            the store's tables (e.g. the main file of a schema-1 store copied without its
            ``-wal`` file).
        StoreCorruptError: If rows fail their checksum (naming them) or SQLite finds the file
            damaged.
        StoreMismatchError: If the store has a schema version this rewardgp does not read.

    Attributes:
        migrated_from: The schema version it was migrated from on this opening, or ``None``.
        migration_backup: The copy made before migrating it (on this opening), or ``None``.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self._conn: sqlite3.Connection | None = None
        self.migrated_from: int | None = None
        self.migration_backup: Path | None = None
        if not self.path.exists():
            _create(self.path)
        _check_file(self.path)
        try:
            self._conn = _connect(self.path)
            self._conn.row_factory = sqlite3.Row
            self._open()
        except sqlite3.OperationalError:
            self.close()
            raise  # locked, unreadable: not a statement about the contents
        except sqlite3.DatabaseError as err:
            self.close()
            raise StoreCorruptError(f"{self.path} is damaged: SQLite reports {err}") from err
        except UnicodeDecodeError as err:  # SQLite's message quotes damaged schema text
            self.close()
            raise StoreCorruptError(f"{self.path} is damaged: SQLite reports a malformed schema ({err})") from err
        except BaseException:
            self.close()
            raise

    def _open(self) -> None:
        """Check the schema, migrate an old one, and verify the whole file, in one transaction."""
        assert self._conn is not None
        self._conn.text_factory = bytes  # damaged text must not fail to decode before it is reported
        self._back_up_if_old()
        self._conn.execute("PRAGMA foreign_keys=OFF")  # a migration rebuilds queries under its answers
        try:
            with self._transaction() as c:
                try:  # the transaction holds the file: an error here is about its contents, not a lock
                    problems = [r[0].decode(errors="replace") for r in c.execute("PRAGMA integrity_check(20)")]
                except sqlite3.OperationalError as err:  # e.g. a CHECK constraint whose text was damaged
                    raise StoreCorruptError(f"{self.path} is damaged: SQLite reports {err}") from err
                if problems != ["ok"]:
                    report = "; ".join(p.replace("\n", " ") for p in problems)
                    raise StoreCorruptError(f"{self.path} is damaged: SQLite's integrity check reports {report}")
                tables = {
                    r[0].decode(errors="replace")
                    for r in c.execute("SELECT name FROM sqlite_master WHERE type = 'table'")
                }
                row = (
                    c.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
                    if "meta" in tables
                    else None
                )
                if row is None or not set(schema.TABLES_OF_EVERY_VERSION) <= tables:
                    raise NotAStoreError(
                        f"{self.path} is not a rating store: an SQLite database without the store's tables "
                        f"(it has {sorted(tables) or 'none'}; the main file of a schema-1 store copied without "
                        "its -wal file looks like this)"
                    )
                try:
                    version = json.loads(row[0])
                except ValueError as err:
                    raise StoreCorruptError(
                        f"{self.path} is damaged: its schema version {row[0]!r} is unreadable"
                    ) from err
                if version not in (1, 2, SCHEMA_VERSION):
                    raise StoreMismatchError(
                        f"{self.path} has schema version {version}; this rewardgp reads version {SCHEMA_VERSION} "
                        "(and migrates 1 and 2)"
                    )
                if version != SCHEMA_VERSION:
                    self._migrate(c, version)
                recorded = c.execute("SELECT value FROM meta WHERE key = 'schema_checksum'").fetchone()
                if recorded is None or recorded[0] != json.dumps(schema.schema_digest(c)).encode():
                    raise StoreCorruptError(
                        f"{self.path} is damaged: its table definitions (sqlite_master) were changed in place"
                    )
                self._verify(c)
        finally:
            if self._conn is not None:
                self._conn.text_factory = str
                self._conn.execute("PRAGMA foreign_keys=ON")

    def _back_up_if_old(self) -> None:
        """Copy a store of an earlier schema as it is (``ratings.sqlite.schema-2.bak``) before it is migrated.

        Outside the transaction that migrates it (SQLite's backup cannot read a connection that
        is writing); an earlier backup is never overwritten.
        """
        assert self._conn is not None
        try:
            row = self._conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
            version = json.loads(row[0]) if row is not None else None
        except (sqlite3.DatabaseError, ValueError, UnicodeDecodeError):
            return  # not a store, or a damaged one: the checks in _open say which
        if version not in (1, 2):
            return
        backup = self.path.with_name(f"{self.path.name}.schema-{version}.bak")
        n = 1
        while backup.exists():
            backup = self.path.with_name(f"{self.path.name}.schema-{version}.{n}.bak")
            n += 1
        partial = backup.with_name(f".{backup.name}.partial")
        dest = sqlite3.connect(partial, isolation_level=None)
        try:
            self._conn.backup(dest)
        finally:
            dest.close()
        os.replace(partial, backup)
        self.migration_backup = backup

    def _migrate(self, c: sqlite3.Connection, version: int) -> None:
        """Migrate a store of schema ``version`` in this transaction (:func:`rewardgp.raters.schema.migrate`)."""
        self.migrated_from = version
        try:
            schema.migrate(c, version)
        except schema.MigrationError as err:
            where = "; ".join(f"{t} {KEYS[t]} " + ", ".join(map(str, keys)) for t, keys in err.rows.items())
            raise StoreCorruptError(
                f"{self.path} (schema {version}) is corrupt and was not migrated: {err}{': ' + where if where else ''}. "
                "Restore the store from a copy (RatingStore.backup)",
                rows=err.rows,
            ) from err

    def _verify(self, c: sqlite3.Connection) -> None:
        """Every row's checksum against its columns, one pass over each table."""
        bad = schema.bad_rows(c)
        if bad:
            where = "; ".join(f"{table} {KEYS[table]} " + ", ".join(map(str, keys)) for table, keys in bad.items())
            count = sum(len(keys) for keys in bad.values())
            rows = f"{count} rows no longer match their" if count > 1 else "1 row no longer matches its"
            raise StoreCorruptError(
                f"{self.path} is corrupt: {rows} checksum (changed in place on disk): {where}. "
                "Restore the store from a copy (RatingStore.backup)",
                rows=bad,
            )

    # ------------------------------------------------------------------ plumbing
    def __repr__(self) -> str:
        return f"RatingStore({str(self.path)!r})"

    def __enter__(self) -> RatingStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the connection (the file holds everything; no side file is left)."""
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    def backup(self, path: str | Path) -> Path:
        """Copy the store, as of one moment, to ``path`` while it stays in use (SQLite's backup API).

        The copy is written beside ``path`` and moved into place when complete, so ``path`` is
        never a partial store; writes of this and other processes wait while it is taken.

        Args:
            path: The copy's file (its folder is created; an existing file is replaced).

        Returns:
            ``path``.
        """
        target = Path(path)
        if target.exists() and target.resolve() == self.path.resolve():
            raise ValueError(f"backup path must differ from the store's own file {self.path}; got {target}")
        target.parent.mkdir(parents=True, exist_ok=True)
        partial = target.with_name(f".{target.name}.{os.getpid()}.{threading.get_ident()}.partial")
        partial.unlink(missing_ok=True)
        with self._lock:
            if self._conn is None:
                raise ValueError(f"the store {self.path} is closed")
            dest = sqlite3.connect(partial, isolation_level=None)
            try:
                self._conn.backup(dest)
            finally:
                dest.close()
        os.replace(partial, target)
        return target

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            if self._conn is None:
                raise ValueError(f"the store {self.path} is closed")
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                yield self._conn
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
            self._conn.execute("COMMIT")

    def _read(self, sql: str, args: Sequence[Any] = ()) -> list[sqlite3.Row]:
        with self._lock:
            if self._conn is None:
                raise ValueError(f"the store {self.path} is closed")
            return self._conn.execute(sql, tuple(args)).fetchall()

    def _update(self, c: sqlite3.Connection, table: str, key: Any, changes: dict[str, Any]) -> None:
        """Change some columns of one row, checking its checksum first and writing the new one."""
        row = c.execute(typed_select(table) + f" WHERE {KEYS[table]} = ?", (key,)).fetchone()
        if not checksum_holds(table, row):
            raise StoreCorruptError(
                f"{self.path} is corrupt: {table} {KEYS[table]} {key} no longer matches its checksum",
                rows={table: [key]},
            )
        columns = [column for column, _ in COLUMNS[table]]
        values = schema.normalised(table, {**dict(zip(columns, row[3::2], strict=True)), **changes})
        sets = ", ".join(f"{column} = ?" for column in changes)
        new = [values[columns.index(column)] for column in changes]
        c.execute(
            f"UPDATE {table} SET {sets}, checksum = ? WHERE {KEYS[table]} = ?",
            (*new, schema.row_checksum(table, values), key),
        )

    # ------------------------------------------------------------------ meta
    def get_meta(self, key: str, default: Any = None) -> Any:
        """The JSON value stored under ``key``, or ``default``."""
        rows = self._read("SELECT value FROM meta WHERE key = ?", (key,))
        return json.loads(rows[0][0]) if rows else default

    def set_meta(self, key: str, value: Any) -> None:
        """Store a JSON-serialisable ``value`` under ``key`` (replacing any previous one)."""
        text = json.dumps(value, sort_keys=True)
        with self._transaction() as c:
            insert(c, "meta", {"key": key, "value": text}, replace=True)

    def bind_run(self, *, config: dict[str, Any], seed: int, iterations: int) -> None:
        """Record which run this store belongs to, or check that it is that run.

        Raises:
            StoreMismatchError: If the store was written by a run with another configuration
                or seed (the planned number of iterations may grow).
        """
        config = json.loads(json.dumps(config, sort_keys=True))
        old_config, old_seed = self.get_meta("config"), self.get_meta("seed")
        if old_config is not None and (old_config != config or old_seed != seed):
            raise StoreMismatchError(
                f"{self.path} holds the ratings of a run with another configuration or seed "
                f"(seed {old_seed}); start a new run_dir"
            )
        if old_config is None:
            self.set_meta("config", config)
            self.set_meta("seed", seed)
        self.set_meta("iterations", int(iterations))

    def is_empty(self) -> bool:
        """Whether no rollout and no question has been recorded yet."""
        rows = self._read("SELECT (SELECT COUNT(*) FROM rollouts) + (SELECT COUNT(*) FROM queries)")
        return rows[0][0] == 0

    # ------------------------------------------------------------------ rollouts
    def record_rollouts(self, rollouts: Rollouts, *, rollout_ids: Tensor | Sequence[int], iteration: int) -> None:
        """Record a batch of executed rollouts; a batch recorded before must come out the same.

        Args:
            rollouts: ``n`` rollouts (outcomes ``n x d``, optional paths ``n x T x k``).
            rollout_ids: ``n`` ids, as in the learner's library.
            iteration: The iteration they were executed in.

        Raises:
            StoreMismatchError: If an id is already recorded with another iteration or other
                outcome features (a resumed run that does not reproduce its interrupted
                iteration, or a store of another run).
        """
        ids = [int(i) for i in torch.as_tensor(rollout_ids).reshape(-1).tolist()]
        if len(ids) != len(rollouts):
            raise ValueError(f"rollout_ids must have length {len(rollouts)} like rollouts; got {len(ids)}")
        rows = []
        for j, rid in enumerate(ids):
            path = blob = None
            if rollouts.paths is not None:
                p = rollouts.paths[j].detach().cpu().double().contiguous()
                blob, path = p.numpy().tobytes(), json.dumps(list(p.shape))
            rows.append(
                {
                    "rollout_id": rid,
                    "iteration": int(iteration),
                    "outcome": _floats(rollouts.outcomes[j]),
                    "context": _floats(rollouts.contexts[j]),
                    "parameters": _floats(rollouts.parameters[j]),
                    "path": blob,
                    "path_shape": path,
                }
            )
        with self._transaction() as c:
            for row in rows:
                rid, it, outcome = row["rollout_id"], row["iteration"], row["outcome"]
                old = c.execute("SELECT iteration, outcome FROM rollouts WHERE rollout_id = ?", (rid,)).fetchone()
                if old is None:
                    insert(c, "rollouts", row)
                    continue
                same = old[0] == it and torch.allclose(
                    torch.tensor(json.loads(old[1]), dtype=torch.float64),
                    torch.tensor(json.loads(outcome), dtype=torch.float64),
                    rtol=1e-9,
                    atol=1e-12,
                )
                if not same:
                    raise StoreMismatchError(
                        f"rollout {rid} is recorded in {self.path} with iteration {old[0]} and outcome {old[1]}; "
                        f"the run now has iteration {it} and outcome {outcome}: the run does not reproduce "
                        "what the store holds (another run's store, or a nondeterministic run)"
                    )

    def outcomes(self, rollout_ids: Sequence[int] | None = None) -> Tensor:
        """``n x d`` recorded outcome features (float64), of ``rollout_ids`` or of every rollout by id."""
        if rollout_ids is None:
            rows = self._read("SELECT outcome FROM rollouts ORDER BY rollout_id")
        else:
            rows = []
            for rid in rollout_ids:
                hit = self._read("SELECT outcome FROM rollouts WHERE rollout_id = ?", (int(rid),))
                if not hit:
                    raise ValueError(f"rollout_id {rid} is not in the store {self.path}")
                rows.append(hit[0])
        if not rows:
            return torch.empty(0, 0, dtype=torch.float64)
        return torch.tensor([json.loads(r[0]) for r in rows], dtype=torch.float64)

    def path_of(self, rollout_id: int) -> Tensor | None:
        """The recorded ``T x k`` path of a rollout (what a render needs), or ``None``."""
        rows = self._read("SELECT path, path_shape FROM rollouts WHERE rollout_id = ?", (int(rollout_id),))
        if not rows:
            raise ValueError(f"rollout_id {rollout_id} is not in the store {self.path}")
        blob, shape = rows[0]
        if blob is None:
            return None
        return torch.frombuffer(bytearray(blob), dtype=torch.float64).reshape(json.loads(shape))

    def add_rendering(self, rollout_id: int, file: str | Path, *, media_type: str = "image/gif") -> None:
        """Record where a rollout's animation was written (replacing an earlier one)."""
        with self._transaction() as c:
            row = {"rollout_id": int(rollout_id), "file": str(file), "media_type": media_type, "created": time.time()}
            insert(c, "renderings", row, replace=True)

    def rendering(self, rollout_id: int) -> tuple[Path, str] | None:
        """``(file, media_type)`` of a rollout's recorded animation, or ``None``."""
        rows = self._read("SELECT file, media_type FROM renderings WHERE rollout_id = ?", (int(rollout_id),))
        return (Path(rows[0][0]), rows[0][1]) if rows else None

    # ------------------------------------------------------------------ queries
    def _query_from_row(self, row: sqlite3.Row) -> Query:
        number = self._read("SELECT COUNT(*) FROM queries WHERE query_id <= ?", (row["query_id"],))[0][0]
        return Query(
            query_id=row["query_id"],
            rollout_id=row["rollout_id"],
            iteration=row["iteration"],
            kind=row["kind"],
            number=int(number),
            status=row["status"],
            asked=row["asked"],
            acquisition_value=_none_to_nan(row["acquisition_value"]),
            ratio=_none_to_nan(row["ratio"]),
            second_rollout_id=row["second_rollout_id"],
        )

    def open_query(
        self,
        rollout_id: int,
        *,
        iteration: int,
        kind: str,
        acquisition_value: float = math.nan,
        ratio: float = math.nan,
    ) -> Query:
        """The question about ``rollout_id``: opened now, or the one asked before (a resumed run).

        Raises:
            StoreMismatchError: If the rollout is unknown to the store, or was asked about in
                another iteration or for another reason.
        """
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}; got {kind!r}")
        with self._transaction() as c:
            if c.execute("SELECT 1 FROM rollouts WHERE rollout_id = ?", (int(rollout_id),)).fetchone() is None:
                raise StoreMismatchError(f"rollout {rollout_id} was never recorded in {self.path}; record it first")
            row = c.execute(
                "SELECT * FROM queries WHERE rollout_id = ? AND second_rollout_id IS NULL", (int(rollout_id),)
            ).fetchone()
            if row is None:
                question = {
                    "rollout_id": int(rollout_id),
                    "iteration": int(iteration),
                    "kind": kind,
                    "acquisition_value": _nan_to_none(acquisition_value),
                    "ratio": _nan_to_none(ratio),
                    "asked": time.time(),
                    "status": "open",
                }
                insert(c, "queries", question)
                row = c.execute(
                    "SELECT * FROM queries WHERE rollout_id = ? AND second_rollout_id IS NULL", (int(rollout_id),)
                ).fetchone()
            elif row["iteration"] != int(iteration) or row["kind"] != kind:
                raise StoreMismatchError(
                    f"rollout {rollout_id} was asked about in iteration {row['iteration']} ({row['kind']!r}); "
                    f"the run now asks in iteration {iteration} ({kind!r}): the run diverged from its store"
                )
        return self._query_from_row(row)

    def query(self, query_id: int) -> Query | None:
        """The question ``query_id``, or ``None`` if there is none."""
        rows = self._read("SELECT * FROM queries WHERE query_id = ?", (int(query_id),))
        return self._query_from_row(rows[0]) if rows else None

    def queries(self, *, status: str | None = None) -> list[Query]:
        """Every question in the order asked (only those with ``status`` when given)."""
        if status is None:
            rows = self._read("SELECT * FROM queries ORDER BY query_id")
        else:
            rows = self._read("SELECT * FROM queries WHERE status = ? ORDER BY query_id", (status,))
        return [self._query_from_row(r) for r in rows]

    @property
    def num_queries(self) -> int:
        """Questions asked so far (open, answered and skipped)."""
        return int(self._read("SELECT COUNT(*) FROM queries")[0][0])

    def expected_queries(self) -> tuple[int | None, int | None]:
        """How many questions the learner expects to ask in all: ``(estimate, at_most)``.

        ``at_most`` follows from the run's configuration (``initial_ratings`` plus
        ``max_queries_per_iteration`` per iteration, or every rollout for ``all``); the
        estimate extrapolates the questions per completed iteration so far to the planned
        iterations (``None`` before the first iteration is complete). Both are ``None`` when
        the store does not know the run's configuration.
        """
        config, iterations = self.get_meta("config"), self.get_meta("iterations")
        if config is None or iterations is None:
            return None, None
        if config.get("acquisition") == "all":
            at_most = int(config["rollouts_per_iteration"]) * int(iterations)
        else:
            at_most = int(config["initial_ratings"]) + int(config["max_queries_per_iteration"]) * int(iterations)
        current = self._read("SELECT MAX(iteration) FROM rollouts")[0][0]
        asked = self.num_queries
        if not current:
            return None, at_most
        done = int(self._read("SELECT COUNT(*) FROM queries WHERE iteration < ?", (current,))[0][0])
        estimate = max(asked, round(done / current * int(iterations)))
        return min(estimate, at_most), at_most

    # ------------------------------------------------------------------ answers
    def answer(
        self,
        query_id: int,
        value: float,
        *,
        rater: str,
        rater_state: Any = None,
    ) -> Rating:
        """Commit the answer to an open question (``nan`` = skipped); durable on return.

        Raises:
            QueryClosedError: If the question is unknown or already answered or skipped
                (a replayed answer); nothing is changed.
            ValueError: If ``value`` is not a number (``nan`` is allowed: skipped) or lies
                outside the run's rating scale (meta ``scale``); nothing is changed.
        """
        return self.answer_many([(query_id, value)], rater=rater, rater_state=rater_state)[0]

    def answer_many(self, answers: Sequence[tuple[int, float]], *, rater: str, rater_state: Any = None) -> list[Rating]:
        """Commit several answers in one transaction (all or none); see :meth:`answer`.

        Args:
            answers: ``(query_id, value)`` pairs.
            rater: Who answered.
            rater_state: The rater's ``state_dict()`` after these answers (restored when a
                resumed run replays them), or ``None``.
        """
        checked = []
        scale = self.get_meta("scale")
        for query_id, value in answers:
            if isinstance(value, bool | str | bytes):  # text is parsed where it is typed (RatingScale.parse)
                raise ValueError(f"a rating must be a number; got {value!r} for query {query_id}")
            try:
                value = float(value)
            except (TypeError, ValueError) as err:
                raise ValueError(f"a rating must be a number; got {value!r} for query {query_id}") from err
            if math.isinf(value):
                raise ValueError(f"a rating must be finite (or nan: skipped); got {value} for query {query_id}")
            if scale is not None and not math.isnan(value) and not scale[0] <= value <= scale[1]:
                raise ValueError(
                    f"a rating must lie on the run's scale {scale[0]:g} .. {scale[1]:g}; got {value:g} for query {query_id}"
                )
            checked.append((int(query_id), value))
        self._commit_answers(checked, comparison=False, rater=rater, rater_state=rater_state)
        return [self.rating(q) for q, _ in checked]

    def _commit_answers(
        self, checked: Sequence[tuple[int, float]], *, comparison: bool, rater: str, rater_state: Any
    ) -> None:
        """Commit checked answers (``(query_id, value)``, ``nan`` = skipped) to open questions of one
        kind, ratings or comparisons, in one transaction (all or none): :meth:`answer_many`'s and
        :meth:`answer_comparisons`'s commit.

        Raises:
            QueryClosedError: A question is unknown or not open; nothing is changed.
            ValueError: A question is of the other kind; nothing is changed.
        """
        state = None if rater_state is None else _state_bytes(rater_state)
        now = time.time()
        with self._transaction() as c:
            for query_id, value in checked:
                row = c.execute(
                    "SELECT rollout_id, status, second_rollout_id FROM queries WHERE query_id = ?", (query_id,)
                ).fetchone()
                if row is None:
                    raise QueryClosedError(f"there is no question {query_id}")
                if row["status"] != "open":
                    raise QueryClosedError(f"question {query_id} is closed (already {row['status']}); nothing changed")
                if comparison and row["second_rollout_id"] is None:
                    raise ValueError(
                        f"question {query_id} asks to rate one rollout, not to compare two: answer it with "
                        "answer (a rating); nothing changed"
                    )
                if not comparison and row["second_rollout_id"] is not None:
                    raise ValueError(
                        f"question {query_id} asks to compare two rollouts, not to rate one: answer it with "
                        "answer_comparison (1, -1, 0 or nan); nothing changed"
                    )
                skipped = math.isnan(value)
                self._update(c, "queries", query_id, {"status": "skipped" if skipped else "answered"})
                given = {"rater": rater, "time": now, "rater_state": state}
                if comparison:
                    ids = {"first_id": row["rollout_id"], "second_id": row["second_rollout_id"]}
                    insert(
                        c, "comparisons", {"query_id": query_id, **ids, "answer": None if skipped else value, **given}
                    )
                else:
                    ids = {"rollout_id": row["rollout_id"]}
                    insert(c, "ratings", {"query_id": query_id, **ids, "value": None if skipped else value, **given})

    _RATING_SQL = (
        "SELECT r.query_id, r.rollout_id, q.iteration, q.kind, r.value, r.rater, r.time, o.outcome,"
        " q.acquisition_value, q.ratio"
        " FROM ratings r JOIN queries q ON q.query_id = r.query_id JOIN rollouts o ON o.rollout_id = r.rollout_id"
    )

    @staticmethod
    def _rating_from_row(row: sqlite3.Row) -> Rating:
        return Rating(
            query_id=row[0],
            rollout_id=row[1],
            iteration=row[2],
            kind=row[3],
            value=_none_to_nan(row[4]),
            rater=row[5],
            time=row[6],
            outcome=tuple(json.loads(row[7])),
            acquisition_value=_none_to_nan(row[8]),
            ratio=_none_to_nan(row[9]),
        )

    def rating(self, query_id: int) -> Rating | None:
        """The answer to ``query_id``, or ``None`` while it is open (or unknown)."""
        rows = self._read(self._RATING_SQL + " WHERE r.query_id = ?", (int(query_id),))
        return self._rating_from_row(rows[0]) if rows else None

    def ratings(self) -> list[Rating]:
        """Every answer, in the order the questions were asked (skipped ones with ``nan``)."""
        return [self._rating_from_row(r) for r in self._read(self._RATING_SQL + " ORDER BY r.query_id")]

    def rater_state(self, query_id: int) -> Any:
        """The rater state recorded with the answer to ``query_id``, a rating or a comparison (``None`` if none)."""
        rows = self._read(
            "SELECT rater_state FROM ratings WHERE query_id = ?1 UNION ALL "
            "SELECT rater_state FROM comparisons WHERE query_id = ?1",
            (int(query_id),),
        )
        return None if not rows or rows[0][0] is None else _state_from_bytes(rows[0][0])

    def training_data(self) -> tuple[Tensor, Tensor]:
        """``(outcomes n x d, ratings n)``, float64, of every rated (not skipped) rollout.

        In rollout order, the order of the learner's library
        (:meth:`~rewardgp.acquisition.OutcomeLibrary.rated_data`), so that a reward model
        trained on them is the learner's to the last bit.
        """
        rated = sorted((r for r in self.ratings() if not math.isnan(r.value)), key=lambda r: r.rollout_id)
        if not rated:
            return torch.empty(0, 0, dtype=torch.float64), torch.empty(0, dtype=torch.float64)
        return (
            torch.tensor([r.outcome for r in rated], dtype=torch.float64),
            torch.tensor([r.value for r in rated], dtype=torch.float64),
        )

    def verify_library(self, library: Any, *, iteration: int) -> None:
        """Check a checkpoint's library against the store before a run resumes from it.

        Every rating in ``library`` must be in the store with the same value, and every
        question the store answered before ``iteration`` must be rated (or skipped) there.

        Raises:
            StoreMismatchError: If they disagree (the store belongs to another run, or was
                replaced or truncated).
        """
        stored = {r.rollout_id: r for r in self.ratings()}
        rated = library.rated
        for index in rated.nonzero().reshape(-1).tolist():
            rid = int(library.rollout_ids[index])
            value = float(library.ratings[index])
            hit = stored.get(rid)
            if hit is None or hit.value != value:
                got = "nothing" if hit is None else f"{hit.value}"
                raise StoreMismatchError(
                    f"the checkpoint rates rollout {rid} {value}, the store {self.path} has {got}: "
                    "the store does not belong to this checkpoint"
                )
        every = {int(i) for i in library.rollout_ids.tolist()}
        rated_ids = {int(library.rollout_ids[i]) for i in rated.nonzero().reshape(-1).tolist()}
        for r in stored.values():
            lacking = r.rollout_id not in every or (not math.isnan(r.value) and r.rollout_id not in rated_ids)
            if r.iteration < iteration and lacking:
                raise StoreMismatchError(
                    f"the store {self.path} holds a rating of rollout {r.rollout_id} (iteration {r.iteration}) "
                    "that the checkpoint lacks: the checkpoint does not belong to this store"
                )

    # ------------------------------------------------------------------ answers from elsewhere
    def record_answers(self, answers: Sequence[Rating | Comparison], *, origins: Sequence[str] | None = None) -> int:
        """Record answers given elsewhere (another store's export) with their rollouts' outcomes.

        Ratings and comparisons alike, all or none, in one transaction. A comparison must pass
        :meth:`Comparison.validate` with outcomes of the store's dimension (agreeing with the
        rollouts already there), and the same question (iteration and pair) answered in the
        store the same answer (it is then not added again). Each rating must pass :meth:`Rating.validate`,
        lie on the store's rating scale (meta ``scale``, when it has one) and have an outcome
        of the store's dimension (that of its rollouts, or of the first answer). A rollout
        already in the store must have the same outcome, and an answer already there the same
        value; it is then not added again. A new answer gets a new question id, its question
        the answer's kind, iteration, time, acquisition value and ratio.

        Args:
            answers: The answers (``query_id`` is not kept: the store numbers its questions).
            origins: Where each answer comes from (``"ratings.csv, line 3"``), for the error
                messages; ``"answer i"`` by default.

        Returns:
            How many answers were new.

        Raises:
            ValueError: Naming the answer's origin and the field, if one is invalid or
                contradicts the store; nothing is changed.
        """
        answers = list(answers)
        origins = [f"answer {i}" for i in range(len(answers))] if origins is None else list(origins)
        if len(origins) != len(answers):
            raise ValueError(f"origins must have length {len(answers)} like answers; got {len(origins)}")
        for r, origin in zip(answers, origins, strict=True):
            try:
                r.validate()
            except ValueError as err:
                raise ValueError(f"{origin}, {err}; nothing was changed") from err
        added = 0
        with self._transaction() as c:
            scale = self.get_meta("scale")
            first = c.execute("SELECT outcome FROM rollouts LIMIT 1").fetchone()
            dimension = len(json.loads(first[0])) if first is not None else None
            for r, origin in zip(answers, origins, strict=True):
                if isinstance(r, Comparison):
                    dimension = len(r.first_outcome) if dimension is None else dimension
                    added += self._record_comparison(c, r, origin, dimension)
                    continue
                if scale is not None and not math.isnan(r.value) and not scale[0] <= r.value <= scale[1]:
                    raise ValueError(
                        f"{origin}, field 'value': {r.value!r} lies outside the store's rating scale "
                        f"{scale[0]:g} .. {scale[1]:g}; nothing was changed"
                    )
                dimension = len(r.outcome) if dimension is None else dimension
                if len(r.outcome) != dimension:
                    raise ValueError(
                        f"{origin}, field 'outcome': {len(r.outcome)} features, but the outcomes in {self.path} "
                        f"have {dimension}; nothing was changed"
                    )
                old = c.execute("SELECT outcome FROM rollouts WHERE rollout_id = ?", (r.rollout_id,)).fetchone()
                if old is None:
                    row = {"rollout_id": r.rollout_id, "iteration": r.iteration, "outcome": json.dumps(list(r.outcome))}
                    insert(c, "rollouts", row)
                elif tuple(json.loads(old[0])) != tuple(float(v) for v in r.outcome):
                    raise ValueError(
                        f"{origin}, field 'outcome': rollout {r.rollout_id} has another outcome in the store "
                        f"{self.path}; nothing was changed"
                    )
                q = c.execute(
                    "SELECT q.query_id, q.status, r.value FROM queries q LEFT JOIN ratings r ON r.query_id = q.query_id"
                    " WHERE q.rollout_id = ? AND q.second_rollout_id IS NULL",
                    (r.rollout_id,),
                ).fetchone()
                if q is not None:
                    same = q["status"] != "open" and (
                        (q["value"] is None and math.isnan(r.value)) or q["value"] == r.value
                    )
                    if not same:
                        stored = "open" if q["status"] == "open" else _none_to_nan(q["value"])
                        raise ValueError(
                            f"{origin}, field 'value': rollout {r.rollout_id} is rated {r.value} here but {stored} "
                            f"in the store {self.path}; nothing was changed"
                        )
                    continue
                skipped = math.isnan(r.value)
                question = {
                    "rollout_id": r.rollout_id,
                    "iteration": r.iteration,
                    "kind": r.kind,
                    "acquisition_value": _nan_to_none(r.acquisition_value),
                    "ratio": _nan_to_none(r.ratio),
                    "asked": r.time,
                    "status": "skipped" if skipped else "answered",
                }
                query_id = insert(c, "queries", question)
                answer = {
                    "query_id": query_id,
                    "rollout_id": r.rollout_id,
                    "value": r.value,
                    "rater": r.rater,
                    "time": r.time,
                }
                insert(c, "ratings", answer)
                added += 1
        return added

    # ------------------------------------------------------------------ for tests and tools
    def snapshot(self) -> dict[str, list[tuple]]:
        """Every table's rows (without timestamps' precision loss): to check that nothing changed."""
        out = {}
        for table in COLUMNS:
            out[table] = [tuple(r) for r in self._read(f"SELECT * FROM {table} ORDER BY rowid")]
        return out
