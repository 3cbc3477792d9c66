"""The rating store: every outcome, rendering and rating of a run in one SQLite file.

A person's ratings are the scarcest thing an active-reward-learning run has (Daniel et al.
2014: a few dozen answers train the reward model), so they are written down before the
learner sees them and are never lost when the run stops, however it stops. The store is a
write-ahead log beside the learner's checkpoint (:mod:`rewardgp.experiment`): the checkpoint
holds the state after the last complete iteration, the store holds every question and answer.
A resumed run loads the checkpoint and re-executes the interrupted iteration; it is
deterministic, so it reaches the same questions again, and :meth:`RatingStore.ask` then
answers them from the store instead of asking the rater a second time (with the rater's own
state as it was after the answer, so a programmed rater's noise stream goes on unchanged).

Tables (standard library ``sqlite3``, WAL journal, ``synchronous=FULL``):

- ``meta``: the run's configuration, seed, planned iterations and rating scale (JSON values).
- ``rollouts``: every executed rollout: id, iteration, outcome features, context, parameters
  and the path a render needs (``float64`` blob, for the via-point task the joint angles).
- ``renderings``: the file of each rollout's animation, where one was made for a rater.
- ``queries``: each question: the rollout, the iteration, why it was asked (``initial``,
  ``query``, ``all``), the acquisition value and ``sigma/sigma_n`` when it was nominated, when
  it was asked, and whether it is ``open``, ``answered`` or ``skipped``. A rollout is asked at
  most once (``UNIQUE``).
- ``ratings``: one answer per query: the value (``NULL`` when skipped), who gave it, when,
  and the programmed rater's state after it.

Ratings export to CSV or JSON lines (:meth:`RatingStore.export_ratings`) with their outcome
features, and import into another store (:meth:`RatingStore.import_ratings`), from which
:meth:`RatingStore.training_data` gives the ``(outcomes, ratings)`` a
:class:`~rewardgp.models.RewardGP` is trained on.
"""

from __future__ import annotations

import csv
import io
import json
import math
import sqlite3
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from rewardgp.tasks.base import Rollouts

SCHEMA_VERSION = 1
KINDS = ("initial", "query", "all", "imported")
EXPORT_FORMATS = ("csv", "jsonl")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (
    key TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS rollouts (
    rollout_id INTEGER PRIMARY KEY,
    iteration INTEGER NOT NULL,
    outcome TEXT NOT NULL,
    context TEXT,
    parameters TEXT,
    path BLOB,
    path_shape TEXT
);
CREATE TABLE IF NOT EXISTS renderings (
    rollout_id INTEGER PRIMARY KEY REFERENCES rollouts(rollout_id),
    file TEXT NOT NULL,
    media_type TEXT NOT NULL,
    created REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS queries (
    query_id INTEGER PRIMARY KEY AUTOINCREMENT,
    rollout_id INTEGER NOT NULL UNIQUE REFERENCES rollouts(rollout_id),
    iteration INTEGER NOT NULL,
    kind TEXT NOT NULL,
    acquisition_value REAL,
    ratio REAL,
    asked REAL NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('open', 'answered', 'skipped'))
);
CREATE TABLE IF NOT EXISTS ratings (
    rating_id INTEGER PRIMARY KEY AUTOINCREMENT,
    query_id INTEGER NOT NULL UNIQUE REFERENCES queries(query_id),
    rollout_id INTEGER NOT NULL,
    value REAL,
    rater TEXT NOT NULL,
    time REAL NOT NULL,
    rater_state BLOB
);
"""


class StoreMismatchError(ValueError):
    """The store does not agree with the run that opened it (another run, or a diverged one)."""


class QueryClosedError(ValueError):
    """An answer to a query that is not open: unknown, already answered, or skipped."""


@dataclass(frozen=True)
class StoredQuery:
    """One question as the store keeps it.

    Attributes:
        query_id: The store's id of the question (increasing in the order asked).
        rollout_id: The rollout asked about.
        iteration: The learner's iteration when it was asked.
        kind: ``"initial"``, ``"query"``, ``"all"`` (or ``"imported"``).
        number: Its position among all questions of the run, from 1.
        status: ``"open"``, ``"answered"`` or ``"skipped"``.
        asked: When it was first asked (Unix seconds).
        acquisition_value: u(o+) when nominated (``nan`` for initial and ``all`` questions).
        ratio: sigma(o+)/sigma_n when nominated (``nan`` likewise).
    """

    query_id: int
    rollout_id: int
    iteration: int
    kind: str
    number: int
    status: str
    asked: float
    acquisition_value: float = math.nan
    ratio: float = math.nan


@dataclass(frozen=True)
class StoredRating:
    """One answer with what it answered.

    Attributes:
        query_id: The question answered.
        rollout_id: The rated rollout.
        iteration: The iteration the question was asked in.
        kind: Why it was asked (see :class:`StoredQuery`).
        value: The rating, ``nan`` when the rater skipped it.
        rater: Who answered (``"web"``, ``"terminal"``, a programmed rater's class name...).
        time: When the answer was committed (Unix seconds).
        outcome: ``d`` outcome features of the rated rollout.
    """

    query_id: int
    rollout_id: int
    iteration: int
    kind: str
    value: float
    rater: str
    time: float
    outcome: tuple[float, ...]


def _nan_to_none(x: float | None) -> float | None:
    return None if x is None or math.isnan(float(x)) else float(x)


def _none_to_nan(x: float | None) -> float:
    return math.nan if x is None else float(x)


def _floats(t: Tensor) -> str:
    return json.dumps([float(v) for v in t.detach().cpu().double().reshape(-1).tolist()])


def _state_bytes(state: Any) -> bytes:
    buffer = io.BytesIO()
    torch.save(state, buffer)
    return buffer.getvalue()


def _state_from_bytes(data: bytes) -> Any:
    return torch.load(io.BytesIO(data), weights_only=True)


def rater_name(rater: Any) -> str:
    """The name a rater's answers are recorded under: its ``name`` or its class name."""
    return str(getattr(rater, "name", type(rater).__name__))


class RatingStore:
    """The SQLite file of one run's outcomes, renderings, questions and ratings.

    Thread-safe (one connection behind a lock), so that a web rater's request handlers can
    commit answers while the learner waits in :meth:`ask`. Every write is one transaction,
    durable when the call returns (WAL journal, ``synchronous=FULL``): a process killed at any
    moment leaves each write either done or not begun.

    Args:
        path: The database file (created with its folder if missing), conventionally
            ``RUN_DIR/ratings.sqlite``.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self._conn = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None, timeout=30.0)
        self._conn.row_factory = sqlite3.Row
        mode = self._conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if str(mode).lower() != "wal":
            raise RuntimeError(f"could not switch {self.path} to the WAL journal (got {mode!r})")
        self._conn.execute("PRAGMA synchronous=FULL")
        self._conn.execute("PRAGMA foreign_keys=ON")
        with self._transaction():
            for statement in _SCHEMA.split(";"):
                if statement.strip():
                    self._conn.execute(statement)
            row = self._conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
            if row is None:
                self._conn.execute(
                    "INSERT INTO meta (key, value) VALUES ('schema_version', ?)", (json.dumps(SCHEMA_VERSION),)
                )
            elif json.loads(row[0]) != SCHEMA_VERSION:
                raise StoreMismatchError(
                    f"{self.path} has schema version {json.loads(row[0])}; this rewardgp reads version {SCHEMA_VERSION}"
                )

    # ------------------------------------------------------------------ plumbing
    def __repr__(self) -> str:
        return f"RatingStore({str(self.path)!r})"

    def __enter__(self) -> RatingStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the connection (the file stays; WAL contents are checkpointed into it)."""
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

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

    # ------------------------------------------------------------------ meta
    def get_meta(self, key: str, default: Any = None) -> Any:
        """The JSON value stored under ``key``, or ``default``."""
        rows = self._read("SELECT value FROM meta WHERE key = ?", (key,))
        return json.loads(rows[0][0]) if rows else default

    def set_meta(self, key: str, value: Any) -> None:
        """Store a JSON-serialisable ``value`` under ``key`` (replacing any previous one)."""
        text = json.dumps(value, sort_keys=True)
        with self._transaction() as c:
            c.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (key, text))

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
                (
                    rid,
                    int(iteration),
                    _floats(rollouts.outcomes[j]),
                    _floats(rollouts.contexts[j]),
                    _floats(rollouts.parameters[j]),
                    blob,
                    path,
                )
            )
        with self._transaction() as c:
            for row in rows:
                old = c.execute("SELECT iteration, outcome FROM rollouts WHERE rollout_id = ?", (row[0],)).fetchone()
                if old is None:
                    c.execute(
                        "INSERT INTO rollouts (rollout_id, iteration, outcome, context, parameters, path, path_shape)"
                        " VALUES (?, ?, ?, ?, ?, ?, ?)",
                        row,
                    )
                    continue
                same = old[0] == row[1] and torch.allclose(
                    torch.tensor(json.loads(old[1]), dtype=torch.float64),
                    torch.tensor(json.loads(row[2]), dtype=torch.float64),
                    rtol=1e-9,
                    atol=1e-12,
                )
                if not same:
                    raise StoreMismatchError(
                        f"rollout {row[0]} is recorded in {self.path} with iteration {old[0]} and outcome {old[1]}; "
                        f"the run now has iteration {row[1]} and outcome {row[2]}: the run does not reproduce "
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
            c.execute(
                "INSERT OR REPLACE INTO renderings (rollout_id, file, media_type, created) VALUES (?, ?, ?, ?)",
                (int(rollout_id), str(file), media_type, time.time()),
            )

    def rendering(self, rollout_id: int) -> tuple[Path, str] | None:
        """``(file, media_type)`` of a rollout's recorded animation, or ``None``."""
        rows = self._read("SELECT file, media_type FROM renderings WHERE rollout_id = ?", (int(rollout_id),))
        return (Path(rows[0][0]), rows[0][1]) if rows else None

    # ------------------------------------------------------------------ queries
    def _query_from_row(self, row: sqlite3.Row) -> StoredQuery:
        number = self._read("SELECT COUNT(*) FROM queries WHERE query_id <= ?", (row["query_id"],))[0][0]
        return StoredQuery(
            query_id=row["query_id"],
            rollout_id=row["rollout_id"],
            iteration=row["iteration"],
            kind=row["kind"],
            number=int(number),
            status=row["status"],
            asked=row["asked"],
            acquisition_value=_none_to_nan(row["acquisition_value"]),
            ratio=_none_to_nan(row["ratio"]),
        )

    def open_query(
        self,
        rollout_id: int,
        *,
        iteration: int,
        kind: str,
        acquisition_value: float = math.nan,
        ratio: float = math.nan,
    ) -> StoredQuery:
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
            row = c.execute("SELECT * FROM queries WHERE rollout_id = ?", (int(rollout_id),)).fetchone()
            if row is None:
                c.execute(
                    "INSERT INTO queries (rollout_id, iteration, kind, acquisition_value, ratio, asked, status)"
                    " VALUES (?, ?, ?, ?, ?, ?, 'open')",
                    (
                        int(rollout_id),
                        int(iteration),
                        kind,
                        _nan_to_none(acquisition_value),
                        _nan_to_none(ratio),
                        time.time(),
                    ),
                )
                row = c.execute("SELECT * FROM queries WHERE rollout_id = ?", (int(rollout_id),)).fetchone()
            elif row["iteration"] != int(iteration) or row["kind"] != kind:
                raise StoreMismatchError(
                    f"rollout {rollout_id} was asked about in iteration {row['iteration']} ({row['kind']!r}); "
                    f"the run now asks in iteration {iteration} ({kind!r}): the run diverged from its store"
                )
        return self._query_from_row(row)

    def query(self, query_id: int) -> StoredQuery | None:
        """The question ``query_id``, or ``None`` if there is none."""
        rows = self._read("SELECT * FROM queries WHERE query_id = ?", (int(query_id),))
        return self._query_from_row(rows[0]) if rows else None

    def queries(self, *, status: str | None = None) -> list[StoredQuery]:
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
    ) -> StoredRating:
        """Commit the answer to an open question (``nan`` = skipped); durable on return.

        Raises:
            QueryClosedError: If the question is unknown or already answered or skipped
                (a replayed answer); nothing is changed.
            ValueError: If ``value`` is not a number (``nan`` is allowed: skipped) or lies
                outside the run's rating scale (meta ``scale``); nothing is changed.
        """
        return self.answer_many([(query_id, value)], rater=rater, rater_state=rater_state)[0]

    def answer_many(
        self, answers: Sequence[tuple[int, float]], *, rater: str, rater_state: Any = None
    ) -> list[StoredRating]:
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
        state = None if rater_state is None else _state_bytes(rater_state)
        now = time.time()
        with self._transaction() as c:
            for query_id, value in checked:
                row = c.execute("SELECT rollout_id, status FROM queries WHERE query_id = ?", (query_id,)).fetchone()
                if row is None:
                    raise QueryClosedError(f"there is no question {query_id}")
                if row["status"] != "open":
                    raise QueryClosedError(f"question {query_id} is closed (already {row['status']}); nothing changed")
                skipped = math.isnan(value)
                c.execute(
                    "UPDATE queries SET status = ? WHERE query_id = ?",
                    ("skipped" if skipped else "answered", query_id),
                )
                c.execute(
                    "INSERT INTO ratings (query_id, rollout_id, value, rater, time, rater_state)"
                    " VALUES (?, ?, ?, ?, ?, ?)",
                    (query_id, row["rollout_id"], None if skipped else value, rater, now, state),
                )
        return [self.rating(q) for q, _ in checked]

    _RATING_SQL = (
        "SELECT r.query_id, r.rollout_id, q.iteration, q.kind, r.value, r.rater, r.time, o.outcome"
        " FROM ratings r JOIN queries q ON q.query_id = r.query_id JOIN rollouts o ON o.rollout_id = r.rollout_id"
    )

    @staticmethod
    def _rating_from_row(row: sqlite3.Row) -> StoredRating:
        return StoredRating(
            query_id=row[0],
            rollout_id=row[1],
            iteration=row[2],
            kind=row[3],
            value=_none_to_nan(row[4]),
            rater=row[5],
            time=row[6],
            outcome=tuple(json.loads(row[7])),
        )

    def rating(self, query_id: int) -> StoredRating | None:
        """The answer to ``query_id``, or ``None`` while it is open (or unknown)."""
        rows = self._read(self._RATING_SQL + " WHERE r.query_id = ?", (int(query_id),))
        return self._rating_from_row(rows[0]) if rows else None

    def ratings(self) -> list[StoredRating]:
        """Every answer, in the order the questions were asked (skipped ones with ``nan``)."""
        return [self._rating_from_row(r) for r in self._read(self._RATING_SQL + " ORDER BY r.query_id")]

    def rater_state(self, query_id: int) -> Any:
        """The rater state recorded with the answer to ``query_id`` (``None`` if none)."""
        rows = self._read("SELECT rater_state FROM ratings WHERE query_id = ?", (int(query_id),))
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

    # ------------------------------------------------------------------ the learner's side
    def ask(
        self,
        rater: Any,
        rollouts: Rollouts,
        *,
        rollout_ids: Tensor | Sequence[int],
        iteration: int,
        kind: str,
        acquisition_value: float = math.nan,
        ratio: float = math.nan,
    ) -> Tensor:
        """Ask ``rater`` about ``rollouts`` through the store; every answer is committed first.

        Questions answered before (a resumed run re-executing its interrupted iteration) are
        answered from the store and not asked again; a programmed rater's state is then set to
        what it was after that answer. A :class:`~rewardgp.raters.human.HumanRater` is asked
        one question at a time, each committed before the next (it may commit its answer
        itself, as the web rater does before it tells the page "saved"); any other rater
        rates the open ones in one batch, committed in one transaction with its state.

        Args:
            rater: ``rate(rollouts) -> n ratings`` (``nan`` = skipped), or a ``HumanRater``.
            rollouts: ``n`` rollouts (already recorded with :meth:`record_rollouts`).
            rollout_ids: Their ``n`` ids.
            iteration: The learner's iteration.
            kind: ``"initial"``, ``"query"`` or ``"all"``.
            acquisition_value: u(o+) of a nominated query (one rollout), else ``nan``.
            ratio: sigma(o+)/sigma_n of a nominated query, else ``nan``.

        Returns:
            ``n`` ratings as committed (float64, ``nan`` = skipped), read back from the store.
        """
        from rewardgp.raters.human import HumanRater, Question

        ids = [int(i) for i in torch.as_tensor(rollout_ids).reshape(-1).tolist()]
        if len(ids) != len(rollouts):
            raise ValueError(f"rollout_ids must have length {len(rollouts)} like rollouts; got {len(ids)}")

        def put(rid: int) -> StoredQuery:
            return self.open_query(
                rid, iteration=iteration, kind=kind, acquisition_value=acquisition_value, ratio=ratio
            )

        name = rater_name(rater)
        if isinstance(rater, HumanRater):
            scale = [rater.scale.low, rater.scale.high]
            known = self.get_meta("scale")
            if known is None:
                self.set_meta("scale", scale)
            elif known != scale:
                raise StoreMismatchError(
                    f"{self.path} holds ratings on the scale {known[0]:g} .. {known[1]:g}; "
                    f"the rater asks on {scale[0]:g} .. {scale[1]:g}"
                )
            questions = []
            for j, rid in enumerate(ids):  # a question is put (opened) only when it is shown
                q = put(rid)
                questions.append(q)
                if q.status != "open":
                    continue
                expected, at_most = self.expected_queries()
                question = Question(
                    query_id=q.query_id,
                    rollout_id=q.rollout_id,
                    iteration=q.iteration,
                    kind=q.kind,
                    number=q.number,
                    expected=expected,
                    at_most=at_most,
                )
                value = rater.ask(rollouts[j], question, store=self)
                if self.query(q.query_id).status == "open":
                    self.answer(q.query_id, value, rater=name)
        else:
            questions = [put(rid) for rid in ids]
            todo = [j for j, q in enumerate(questions) if q.status == "open"]
            if todo:
                values = torch.as_tensor(rater.rate(rollouts[todo])).reshape(-1)
                if values.shape[0] != len(todo):
                    raise ValueError(f"the rater returned {values.shape[0]} ratings for {len(todo)} rollouts")
                state = rater.state_dict() if hasattr(rater, "state_dict") else None
                self.answer_many(
                    [(questions[j].query_id, float(values[k])) for k, j in enumerate(todo)],
                    rater=name,
                    rater_state=state,
                )
            else:  # all answered before: the rater goes on from its state after them
                state = self.rater_state(questions[-1].query_id)
                if state is not None and hasattr(rater, "load_state_dict"):
                    rater.load_state_dict(state)
        return torch.tensor([self.rating(q.query_id).value for q in questions], dtype=torch.float64)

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

    # ------------------------------------------------------------------ export and import
    def export_ratings(self, path: str | Path, *, format: str | None = None) -> Path:
        """Write every answer with its outcome features to CSV or JSON lines.

        Columns (CSV) or keys (JSON lines): ``query_id, rollout_id, iteration, kind, value``
        (empty / ``null`` when skipped), ``rater, time`` and the outcome, as ``outcome_0 ..
        outcome_{d-1}`` columns or an ``outcome`` list.

        Args:
            path: The file to write.
            format: ``"csv"`` or ``"jsonl"``; by default from the suffix (``.csv``, else JSON lines).
        """
        path = Path(path)
        format = _format_of(path, format)
        rows = self.ratings()
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w", newline="") as f:
            if format == "jsonl":
                for r in rows:
                    record = {
                        "query_id": r.query_id,
                        "rollout_id": r.rollout_id,
                        "iteration": r.iteration,
                        "kind": r.kind,
                        "value": None if math.isnan(r.value) else r.value,
                        "rater": r.rater,
                        "time": r.time,
                        "outcome": list(r.outcome),
                    }
                    f.write(json.dumps(record) + "\n")
            else:
                d = len(rows[0].outcome) if rows else 0
                writer = csv.writer(f)
                writer.writerow(
                    ["query_id", "rollout_id", "iteration", "kind", "value", "rater", "time"]
                    + [f"outcome_{i}" for i in range(d)]
                )
                for r in rows:
                    writer.writerow(
                        [r.query_id, r.rollout_id, r.iteration, r.kind, "" if math.isnan(r.value) else repr(r.value)]
                        + [r.rater, repr(r.time)]
                        + [repr(v) for v in r.outcome]
                    )
        return path

    def import_ratings(self, path: str | Path, *, format: str | None = None) -> int:
        """Add the answers of an exported file to this store; returns how many were new.

        The whole file is read and checked before anything is written, and written in one
        transaction. A rollout already in the store must have the same outcome, and a
        rating already there the same value (then it is not added again).

        Raises:
            ValueError: If the file is malformed or contradicts the store; nothing is changed.
        """
        records = read_ratings(path, format=format)
        added = 0
        with self._transaction() as c:
            for r in records:
                old = c.execute("SELECT outcome FROM rollouts WHERE rollout_id = ?", (r.rollout_id,)).fetchone()
                if old is None:
                    c.execute(
                        "INSERT INTO rollouts (rollout_id, iteration, outcome) VALUES (?, ?, ?)",
                        (r.rollout_id, r.iteration, json.dumps(list(r.outcome))),
                    )
                elif tuple(json.loads(old[0])) != r.outcome:
                    raise ValueError(f"{path}: rollout {r.rollout_id} has another outcome in the store {self.path}")
                q = c.execute(
                    "SELECT q.query_id, q.status, r.value FROM queries q LEFT JOIN ratings r ON r.query_id = q.query_id"
                    " WHERE q.rollout_id = ?",
                    (r.rollout_id,),
                ).fetchone()
                if q is not None:
                    same = q["status"] != "open" and (
                        (q["value"] is None and math.isnan(r.value)) or q["value"] == r.value
                    )
                    if not same:
                        raise ValueError(
                            f"{path}: rollout {r.rollout_id} is rated {r.value} in the file but "
                            f"{'open' if q['status'] == 'open' else q['value']} in the store {self.path}"
                        )
                    continue
                skipped = math.isnan(r.value)
                cur = c.execute(
                    "INSERT INTO queries (rollout_id, iteration, kind, asked, status) VALUES (?, ?, ?, ?, ?)",
                    (r.rollout_id, r.iteration, r.kind, r.time, "skipped" if skipped else "answered"),
                )
                c.execute(
                    "INSERT INTO ratings (query_id, rollout_id, value, rater, time) VALUES (?, ?, ?, ?, ?)",
                    (cur.lastrowid, r.rollout_id, None if skipped else r.value, r.rater, r.time),
                )
                added += 1
        return added

    # ------------------------------------------------------------------ for tests and tools
    def snapshot(self) -> dict[str, list[tuple]]:
        """Every table's rows (without timestamps' precision loss): to check that nothing changed."""
        out = {}
        for table in ("meta", "rollouts", "renderings", "queries", "ratings"):
            out[table] = [tuple(r) for r in self._read(f"SELECT * FROM {table} ORDER BY rowid")]
        return out


def _format_of(path: Path, format: str | None) -> str:
    if format is None:
        format = "csv" if path.suffix.lower() == ".csv" else "jsonl"
    if format not in EXPORT_FORMATS:
        raise ValueError(f"format must be one of {EXPORT_FORMATS}; got {format!r}")
    return format


def read_ratings(path: str | Path, *, format: str | None = None) -> list[StoredRating]:
    """The answers in a file written by :meth:`RatingStore.export_ratings` (CSV or JSON lines).

    Raises:
        ValueError: Naming the line, if a record lacks a field, has a non-number where a
            number belongs, an unknown ``kind``, or outcomes of differing lengths.
    """
    path = Path(path)
    format = _format_of(path, format)
    records: list[StoredRating] = []
    with path.open(newline="") as f:
        if format == "jsonl":
            raw = []
            for line_no, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    obj = json.loads(line)
                except json.JSONDecodeError as err:
                    raise ValueError(f"{path}, line {line_no}: not JSON ({err.msg})") from err
                raw.append((line_no, obj))
        else:
            reader = csv.DictReader(f)
            raw = []
            for line_no, row in enumerate(reader, 2):
                columns = sorted((k for k in row if k and k.startswith("outcome_")), key=lambda k: int(k[8:]))
                obj = dict(row)
                obj["outcome"] = [row[k] for k in columns]
                obj["value"] = None if row.get("value") in ("", None) else row["value"]
                raw.append((line_no, obj))
    for line_no, obj in raw:
        try:
            value = obj["value"]
            value = math.nan if value is None else float(value)
            if math.isinf(value):
                raise ValueError("value must be finite or empty (skipped)")
            kind = str(obj["kind"])
            if kind not in KINDS:
                raise ValueError(f"kind must be one of {KINDS}; got {kind!r}")
            outcome = tuple(float(v) for v in obj["outcome"])
            if not outcome or not all(math.isfinite(v) for v in outcome):
                raise ValueError("outcome must be finite numbers")
            records.append(
                StoredRating(
                    query_id=int(obj["query_id"]),
                    rollout_id=int(obj["rollout_id"]),
                    iteration=int(obj["iteration"]),
                    kind=kind,
                    value=value,
                    rater=str(obj["rater"]),
                    time=float(obj["time"]),
                    outcome=outcome,
                )
            )
        except (KeyError, TypeError, ValueError) as err:
            what = f"missing field {err}" if isinstance(err, KeyError) else str(err)
            raise ValueError(f"{path}, line {line_no}: {what}") from err
    if len({len(r.outcome) for r in records}) > 1:
        raise ValueError(f"{path}: the outcomes have differing lengths {sorted({len(r.outcome) for r in records})}")
    return records
