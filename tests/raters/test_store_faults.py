"""The rating store under faults: separated and copied files, corruption in place, files that are no
store, imports that must be refused, spreadsheet formulas, and a store of the previous schema."""

import csv
import io
import json
import math
import re
import shutil
import sqlite3

import pytest
import torch

from rewardgp.raters.exchange import export_ratings, import_ratings
from rewardgp.raters.schema import SCHEMA_VERSION
from rewardgp.raters.store import NotAStoreError, RatingStore, StoreCorruptError
from rewardgp.tasks.base import Rollouts

RATER = "rater-0123456789-distinctive"
VALUES = (1.0, 2.5, math.nan, 7.0)


def rollouts(n=4, d=3, *, seed=0):
    g = torch.Generator().manual_seed(seed)
    return Rollouts(
        contexts=torch.rand(n, 2, generator=g, dtype=torch.float64),
        parameters=torch.randn(n, 3, generator=g, dtype=torch.float64),
        outcomes=torch.randn(n, d, generator=g, dtype=torch.float64),
        paths=torch.randn(n, 7, 5, generator=g, dtype=torch.float64),
    )


def filled(path, *, d=3, raters=None, values=VALUES, scale=(0, 10)):
    """An open store with one answer per rollout (``raters[i]`` gives answer i, each acknowledged)."""
    store = RatingStore(path)
    store.set_meta("scale", list(scale))
    store.record_rollouts(rollouts(len(values), d), rollout_ids=range(len(values)), iteration=0)
    for i, value in enumerate(values):
        q = store.open_query(i, iteration=0, kind="initial")
        store.answer(q.query_id, value, rater=raters[i] if raters else RATER)
    return store


# ---------------------------------------------------------------------- files separated or copied
def test_an_acknowledged_answer_is_in_the_store_file_itself(tmp_path):
    store = filled(tmp_path / "ratings.sqlite")  # each answer() returned: acknowledged
    expected = store.ratings()
    for side in tmp_path.glob("ratings.sqlite-*"):  # -wal, -shm, -journal: whatever the run keeps beside it
        side.unlink()
    with RatingStore(tmp_path / "ratings.sqlite") as reopened:  # the run's connection is still open
        assert reopened.ratings() == expected and len(expected) == len(VALUES)
    store.close()


def test_a_plain_copy_of_a_live_store_is_complete(tmp_path):
    store = filled(tmp_path / "ratings.sqlite")
    shutil.copyfile(tmp_path / "ratings.sqlite", tmp_path / "copy.sqlite")  # only the main file
    with RatingStore(tmp_path / "copy.sqlite") as copy:
        assert copy.snapshot() == store.snapshot()
    store.close()


def test_backup_of_a_live_store_is_complete(tmp_path):
    store = filled(tmp_path / "ratings.sqlite")
    reader = RatingStore(tmp_path / "ratings.sqlite")  # a second connection holds the file too
    target = store.backup(tmp_path / "backups" / "ratings.sqlite")
    assert target == tmp_path / "backups" / "ratings.sqlite"
    assert [p.name for p in target.parent.iterdir()] == ["ratings.sqlite"]  # no partial file left
    with RatingStore(target) as copy:
        assert copy.snapshot() == store.snapshot()
    with pytest.raises(ValueError, match="must differ from the store's own file"):
        store.backup(tmp_path / "ratings.sqlite")
    reader.close()
    store.close()


# ---------------------------------------------------------------------- corruption in place
def _overwrite(path, find, replace):
    data = path.read_bytes()
    at = data.find(find)
    assert at >= 0 and data.count(find) == 1, "the bytes to overwrite must occur once in the file"
    path.write_bytes(data[:at] + replace + data[at + len(find) :])


@pytest.mark.parametrize(
    ("table", "key"),
    [("ratings", 3), ("ratings", "not utf-8"), ("rollouts", 2), ("meta", "scale")],
)
def test_a_row_changed_in_place_is_reported_with_its_id(tmp_path, table, key):
    path = tmp_path / "ratings.sqlite"
    filled(path, raters=[f"{RATER}-{i}" for i in range(len(VALUES))]).close()
    if table == "ratings" and key == 3:  # another rater's name of the same length: valid text
        _overwrite(path, f"{RATER}-2".encode(), f"{RATER}-9".encode())
    elif table == "ratings":  # bytes that are no UTF-8 text: reported, not a decoding crash
        _overwrite(path, f"{RATER}-1".encode(), b"\xff" * len(f"{RATER}-1"))
        key = 2
    elif table == "rollouts":  # the case: the stored path a render would use
        blob = rollouts().paths[2].contiguous().numpy().tobytes()
        _overwrite(path, blob[96:128], bytes(32))
    else:  # the run's rating scale
        _overwrite(path, b"[0, 10]", b"[0, 99]")
    with pytest.raises(StoreCorruptError, match=f"{table} {'key' if table == 'meta' else '[a-z]+_id'} {key}") as err:
        RatingStore(path)
    assert err.value.rows == {table: [key]} and str(path) in str(err.value)


def test_garbage_over_rows_in_the_middle_of_the_file_is_reported(tmp_path):
    path = tmp_path / "ratings.sqlite"
    batch = rollouts(40, seed=1)
    with filled(path) as store:
        store.record_rollouts(batch, rollout_ids=range(10, 50), iteration=1)
    data = bytearray(path.read_bytes())
    at = data.find(batch.paths[20].contiguous().numpy().tobytes())  # the case: over stored paths
    assert 0 < at < len(data) - 3072
    noise = torch.randint(0, 256, (3072,), generator=torch.Generator().manual_seed(0), dtype=torch.uint8)
    data[at : at + 3072] = bytes(noise.tolist())
    path.write_bytes(bytes(data))
    with pytest.raises(StoreCorruptError, match=re.escape(str(path))):
        RatingStore(path)


def _foreign_database(path):
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE notes (text TEXT)")
    conn.commit()
    conn.close()


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: p.write_bytes(b""), r"an empty file \(0 bytes\), not a rating store"),
        (lambda p: p.write_bytes(b"no database here\n" * 300), "not a rating store: not an SQLite database"),
        (_foreign_database, r"not a rating store: an SQLite database without the store's tables \(it has \['notes'\]"),
    ],
    ids=["empty", "garbage", "foreign"],
)
def test_a_file_that_is_no_store_is_reported_as_what_it_is_and_left_alone(tmp_path, make, message):
    path = tmp_path / "ratings.sqlite"
    make(path)
    before = path.read_bytes()
    with pytest.raises(NotAStoreError, match=message):
        RatingStore(path)
    assert path.read_bytes() == before


# ---------------------------------------------------------------------- imports that must be refused
def _exported(tmp_path, fmt, *, d=3):
    with filled(tmp_path / f"source{d}.sqlite", d=d) as source:
        return export_ratings(source, tmp_path / f"source{d}.{fmt}").read_text()


def _jsonl_set(key, raw):
    """Line 2's ``key`` set to the JSON text ``raw``."""

    def change(text):
        lines = text.splitlines()
        lines[1] = json.dumps({**json.loads(lines[1]), key: "@RAW@"}).replace('"@RAW@"', raw)
        return "\n".join(lines) + "\n"

    return change


def _csv_change(column, new=None):
    """Line 3's (the second record's) ``column`` set to ``new``, or the column dropped when ``new`` is None."""

    def change(text):
        rows = list(csv.reader(io.StringIO(text, newline="")))
        at = rows[0].index(column)
        if new is None:
            rows = [row[:at] + row[at + 1 :] for row in rows]
        else:
            rows[2][at] = new
        out = io.StringIO(newline="")
        csv.writer(out).writerows(rows)
        return out.getvalue()

    return change


BAD_IMPORTS = {
    "value off the scale": ("jsonl", _jsonl_set("value", "1e308"), 2, "value"),
    "2-d outcomes into a 3-d store": ("jsonl", None, 1, "outcome"),
    "no value column": ("csv", _csv_change("value"), 1, "value"),
    "value true": ("jsonl", _jsonl_set("value", "true"), 2, "value"),
    "value 'true' in CSV": ("csv", _csv_change("value", "true"), 3, "value"),
    "rollout id 1.9": ("jsonl", _jsonl_set("rollout_id", "1.9"), 2, "rollout_id"),
    "rollout id '1.9' in CSV": ("csv", _csv_change("rollout_id", "1.9"), 3, "rollout_id"),
    'outcome "12"': ("jsonl", _jsonl_set("outcome", '"12"'), 2, "outcome"),
    "rater null": ("jsonl", _jsonl_set("rater", "null"), 2, "rater"),
    "iteration -7": ("jsonl", _jsonl_set("iteration", "-7"), 2, "iteration"),
    "iteration -7 in CSV": ("csv", _csv_change("iteration", "-7"), 3, "iteration"),
    "time inf": ("jsonl", _jsonl_set("time", "1e999"), 2, "time"),
    "time 'inf' in CSV": ("csv", _csv_change("time", "inf"), 3, "time"),
    'ratio "high"': ("jsonl", _jsonl_set("ratio", '"high"'), 2, "ratio"),
    "acquisition value 'x' in CSV": ("csv", _csv_change("acquisition_value", "x"), 3, "acquisition_value"),
}


@pytest.mark.parametrize("case", list(BAD_IMPORTS))
def test_a_bad_import_is_refused_naming_line_and_field_and_nothing_changes(tmp_path, case):
    fmt, change, line, field = BAD_IMPORTS[case]
    text = _exported(tmp_path, fmt, d=2) if change is None else change(_exported(tmp_path, fmt))
    (tmp_path / f"in.{fmt}").write_text(text)
    with RatingStore(tmp_path / "target.sqlite") as target:
        target.set_meta("scale", [0, 10])
        target.record_rollouts(rollouts(2, 3, seed=9), rollout_ids=[100, 101], iteration=0)
        before = target.snapshot()
        with pytest.raises(ValueError, match=f"in.{fmt}, line {line}, field '{field}': "):
            import_ratings(target, tmp_path / f"in.{fmt}")
        assert target.snapshot() == before  # the file's valid lines before the bad one are not written either


@pytest.mark.parametrize("fmt", ["csv", "jsonl"])
def test_a_file_with_a_byte_order_mark_imports(tmp_path, fmt):
    with filled(tmp_path / "source.sqlite") as source:
        file = export_ratings(source, tmp_path / f"r.{fmt}")
        file.write_bytes(b"\xef\xbb\xbf" + file.read_bytes())  # what a spreadsheet tool saves as "UTF-8"
        with RatingStore(tmp_path / "again.sqlite") as again:
            assert import_ratings(again, file) == len(VALUES)
            assert again.ratings() == source.ratings()


# ---------------------------------------------------------------------- spreadsheet formulas
def test_formula_leading_text_is_exported_neutralised_and_imports_as_it_was(tmp_path):
    raters = ["=cmd|' /C calc'!A0", "+1", "-1", "@SUM(A1)", "\tx", "\rx", "'quoted", "plain"]
    values = (-0.5, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0)
    with filled(tmp_path / "source.sqlite", raters=raters, values=values, scale=(-1, 10)) as source:
        file = export_ratings(source, tmp_path / "r.csv")
        with file.open(newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
        assert [row["rater"] for row in rows] == ["'" + name for name in raters[:-1]] + ["plain"]
        assert rows[0]["value"] == "-0.5"  # numbers are not prefixed
        with RatingStore(tmp_path / "again.sqlite") as again:
            import_ratings(again, file)
            assert [r.rater for r in again.ratings()] == raters
            assert again.ratings() == source.ratings()


# ---------------------------------------------------------------------- the previous schema
SCHEMA_1 = """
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


def _live_schema_1_store(path):
    """A store as rewardgp wrote it before (schema 1, WAL journal), its answers still in the -wal file."""
    conn = sqlite3.connect(path, isolation_level=None)
    assert conn.execute("PRAGMA journal_mode=WAL").fetchone()[0] == "wal"
    conn.execute("PRAGMA wal_autocheckpoint=0")  # a live run: nothing checkpointed into the main file yet
    conn.executescript(SCHEMA_1)
    conn.execute("INSERT INTO meta VALUES ('schema_version', '1'), ('scale', '[0, 10]')")
    batch = rollouts(3)
    for i in range(3):
        path_blob = batch.paths[i].contiguous().numpy().tobytes()
        outcome = json.dumps(batch.outcomes[i].tolist())
        conn.execute("INSERT INTO rollouts VALUES (?, 0, ?, '[0.5]', '[1.0]', ?, '[7, 5]')", (i, outcome, path_blob))
    conn.execute("INSERT INTO renderings VALUES (0, 'r0.gif', 'image/gif', 1.5)")
    for i, (status, value) in enumerate([("answered", 6.5), ("skipped", None)]):
        conn.execute("INSERT INTO queries (rollout_id, iteration, kind, acquisition_value, ratio, asked, status)"
                     " VALUES (?, 0, 'query', 0.25, 2.0, 100.0, ?)", (i, status))  # fmt: skip
        conn.execute("INSERT INTO ratings (query_id, rollout_id, value, rater, time, rater_state)"
                     " VALUES (?, ?, ?, 'old', 101.0, NULL)", (i + 1, i, value))  # fmt: skip
    conn.execute(
        "INSERT INTO queries (rollout_id, iteration, kind, asked, status) VALUES (2, 0, 'query', 102.0, 'open')"
    )
    return conn, batch


def test_a_schema_1_store_with_its_wal_opens_migrated(tmp_path):
    conn, batch = _live_schema_1_store(tmp_path / "old.sqlite")
    (tmp_path / "killed").mkdir()
    for name in ("old.sqlite", "old.sqlite-wal"):  # the files a killed schema-1 run leaves
        shutil.copyfile(tmp_path / name, tmp_path / "killed" / name)
    conn.close()
    path = tmp_path / "killed" / "old.sqlite"
    with RatingStore(path) as store:
        assert store.get_meta("schema_version") == SCHEMA_VERSION and store.get_meta("scale") == [0, 10]
        assert store.migrated_from == 1 and store.migration_backup.exists()
        first, skipped = store.ratings()
        assert (first.rollout_id, first.value, first.rater, first.time, first.kind) == (0, 6.5, "old", 101.0, "query")
        assert math.isnan(skipped.value) and store.query(3).status == "open"
        assert torch.equal(store.path_of(1), batch.paths[1]) and store.rendering(0)[1] == "image/gif"
        store.answer(3, 4.0, rater="new")
        migrated = store.snapshot()
    assert not (tmp_path / "killed" / "old.sqlite-wal").exists()  # the journal is a rollback journal now
    raw = sqlite3.connect(path)
    assert raw.execute("PRAGMA journal_mode").fetchone()[0] == "delete"
    assert raw.execute("SELECT COUNT(*) FROM ratings WHERE checksum IS NULL").fetchone()[0] == 0
    raw.close()
    with RatingStore(path) as again:  # its checksums verify
        assert again.snapshot() == migrated


def test_the_main_file_of_a_schema_1_store_without_its_wal_is_no_store(tmp_path):
    conn, _ = _live_schema_1_store(tmp_path / "old.sqlite")
    shutil.copyfile(tmp_path / "old.sqlite", tmp_path / "copy.sqlite")  # the copy: 4 KB, no tables
    conn.close()
    with pytest.raises(NotAStoreError, match="without the store's tables.*-wal"):
        RatingStore(tmp_path / "copy.sqlite")
