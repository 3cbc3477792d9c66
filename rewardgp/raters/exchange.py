"""Ratings and comparisons out of a store and into another: CSV or JSON lines, with their outcome features.

:func:`export_ratings` writes every answer of a :class:`~rewardgp.raters.store.RatingStore`
with the outcome features of the rated rollout; :func:`import_ratings` adds such a file's
answers to another store, from which :meth:`~rewardgp.raters.store.RatingStore.training_data`
gives what a reward model is trained on. A file is read whole and checked before anything is
written: every field against its type (without coercion), the store's rating scale and outcome
dimension, and what the store already holds; a refusal names the line and the field.

Fields (CSV columns, JSON lines keys): ``query_id, rollout_id, iteration`` (non-negative
integers), ``kind`` (one of :data:`~rewardgp.raters.feedback.KINDS`), ``value`` (a finite
number; empty in CSV, ``null`` in JSON lines, when the question was skipped), ``rater`` (a
non-empty name), ``time`` (finite Unix seconds), optionally ``acquisition_value`` and
``ratio`` (u(o+) and sigma/sigma_n when the question was nominated; empty or ``null``, or
absent as in files of earlier versions, when it was not), and the outcome: ``outcome_0 ..
outcome_{d-1}`` columns, or an ``outcome`` list of numbers. In CSV a number is written, and
must be read, in plain decimal notation (``-0.25``, ``1e-05``; not ``inf``, ``nan`` or
``true``) and an integer as digits only; JSON values must have the JSON type (``true`` is not
a number, ``1.0`` not an integer, ``null`` not a name). Files are UTF-8, with or without the
byte-order mark that spreadsheet tools write.

Comparisons. A store with comparisons exports them too, in the order asked among the
ratings. In JSON lines a comparison is a record with ``"question": "comparison"`` and the
fields of :class:`~rewardgp.raters.feedback.Comparison`: ``query_id, first_id, second_id,
iteration, kind, answer`` (1 first better, -1 second better, 0 about equal, ``null``
skipped), ``rater, time, acquisition_value, ratio, first_outcome, second_outcome``. In CSV the
file then has three more columns, ``question`` (``rating`` or ``comparison``),
``second_rollout_id`` and ``second_outcome_0 .. second_outcome_{d-1}`` (empty on a rating's
row); on a comparison's row ``rollout_id`` and ``outcome_i`` are the first rollout's and
``value`` is the answer code. A store without comparisons exports exactly as before, and files
without these columns or records (those of earlier versions) import as ratings.

Spreadsheets run a cell that begins with ``=``, ``+``, ``-``, ``@``, a tab or a carriage
return as a formula. So the CSV export writes a text field (``kind``, ``rater``) that begins
with one of these, or with ``'``, behind a leading ``'``, the spreadsheet's own mark for
"text", and the CSV import removes one leading ``'`` from a text field: every name comes back
as it was. Numbers are never prefixed (a spreadsheet reads ``-0.25`` as a number).
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rewardgp.raters.feedback import Comparison, Rating
from rewardgp.raters.store import RatingStore

EXPORT_FORMATS = ("csv", "jsonl")
FIELDS = ("query_id", "rollout_id", "iteration", "kind", "value", "rater", "time")
NOMINATION_FIELDS = ("acquisition_value", "ratio")  # optional on import: nan when absent
COMPARISON_COLUMNS = ("question", "second_rollout_id")  # CSV, with second_outcome_i, when there are comparisons
QUESTION_TYPES = ("rating", "comparison")
_INTEGER_FIELDS = ("query_id", "rollout_id", "iteration")
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")
_TEXT_MARK = "'"
_CSV_INTEGER = re.compile(r"[+-]?[0-9]+", re.ASCII)
_CSV_NUMBER = re.compile(r"[+-]?([0-9]+(\.[0-9]*)?|\.[0-9]+)([eE][+-]?[0-9]+)?", re.ASCII)


def _format_of(path: Path, format: str | None) -> str:
    if format is None:
        format = "csv" if path.suffix.lower() == ".csv" else "jsonl"
    if format not in EXPORT_FORMATS:
        raise ValueError(f"format must be one of {EXPORT_FORMATS}; got {format!r}")
    return format


def _nan_to_none(x: float) -> float | None:
    return None if math.isnan(x) else x


def _csv_number(x: float) -> str:
    """A number as CSV text: empty for ``nan`` (skipped, not nominated)."""
    return "" if math.isnan(x) else repr(x)


def _neutralised(text: str) -> str:
    """A text cell a spreadsheet shows as text: formula-leading (or quote-leading) text behind a ``'``."""
    return _TEXT_MARK + text if text.startswith((*_FORMULA_START, _TEXT_MARK)) else text


def export_ratings(store: RatingStore, path: str | Path, *, format: str | None = None) -> Path:
    """Write every answer in ``store`` (ratings and comparisons) with its outcome features to CSV or JSON lines.

    Columns (CSV) or keys (JSON lines): ``query_id, rollout_id, iteration, kind, value``
    (empty / ``null`` when skipped), ``rater, time, acquisition_value, ratio`` (empty /
    ``null`` when not nominated) and the outcome, as ``outcome_0 .. outcome_{d-1}`` columns or
    an ``outcome`` list; comparisons as the module's docstring says. CSV text fields that a spreadsheet would
    run as a formula are written behind a ``'`` (see the module's docstring).

    Args:
        store: The store to export.
        path: The file to write (UTF-8).
        format: ``"csv"`` or ``"jsonl"``; by default from the suffix (``.csv``, else JSON lines).

    Returns:
        ``path``.
    """
    path = Path(path)
    format = _format_of(path, format)
    rows: list[Rating | Comparison] = sorted([*store.ratings(), *store.comparisons()], key=lambda r: r.query_id)
    pairs = any(isinstance(r, Comparison) for r in rows)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="", encoding="utf-8") as f:
        if format == "jsonl":
            for r in rows:
                if isinstance(r, Comparison):
                    record = {
                        "question": "comparison",
                        "query_id": r.query_id,
                        "first_id": r.first_id,
                        "second_id": r.second_id,
                        "iteration": r.iteration,
                        "kind": r.kind,
                        "answer": _nan_to_none(r.answer),
                        "rater": r.rater,
                        "time": r.time,
                        **{name: _nan_to_none(getattr(r, name)) for name in NOMINATION_FIELDS},
                        "first_outcome": list(r.first_outcome),
                        "second_outcome": list(r.second_outcome),
                    }
                else:
                    record = {
                        "query_id": r.query_id,
                        "rollout_id": r.rollout_id,
                        "iteration": r.iteration,
                        "kind": r.kind,
                        "value": _nan_to_none(r.value),
                        "rater": r.rater,
                        "time": r.time,
                        **{name: _nan_to_none(getattr(r, name)) for name in NOMINATION_FIELDS},
                        "outcome": list(r.outcome),
                    }
                f.write(json.dumps(record) + "\n")
        else:
            d = (len(rows[0].outcome) if isinstance(rows[0], Rating) else len(rows[0].first_outcome)) if rows else 0
            writer = csv.writer(f)
            header = [*FIELDS, *NOMINATION_FIELDS, *(f"outcome_{i}" for i in range(d))]
            if pairs:
                header += [*COMPARISON_COLUMNS, *(f"second_outcome_{i}" for i in range(d))]
            writer.writerow(header)
            for r in rows:
                comparison = isinstance(r, Comparison)
                first, value, outcome = (
                    (r.first_id, r.answer, r.first_outcome) if comparison else (r.rollout_id, r.value, r.outcome)
                )
                row = (
                    [r.query_id, first, r.iteration, _neutralised(r.kind), _csv_number(value)]
                    + [_neutralised(r.rater), repr(r.time)]
                    + [_csv_number(getattr(r, name)) for name in NOMINATION_FIELDS]
                    + [repr(v) for v in outcome]
                )
                if comparison:
                    row += ["comparison", r.second_id, *(repr(v) for v in r.second_outcome)]
                elif pairs:
                    row += ["rating", "", *([""] * d)]
                writer.writerow(row)
    return path


def import_ratings(store: RatingStore, path: str | Path, *, format: str | None = None) -> int:
    """Add the answers of an exported file to ``store``; returns how many were new.

    The whole file is read and checked before anything is written, and written in one
    transaction (:meth:`~rewardgp.raters.store.RatingStore.record_answers`): each answer
    must be on the store's rating scale with an outcome of the store's dimension, a rollout
    already in the store must have the same outcome, and an answer already there the same
    value (it is then not added again).

    Args:
        store: The store to add the answers to.
        path: A file written by :func:`export_ratings` (or in its format).
        format: ``"csv"`` or ``"jsonl"``; by default from the suffix.

    Raises:
        ValueError: Naming the line and the field, if the file is malformed or contradicts
            the store; nothing is changed.
    """
    path = Path(path)
    lines_and_answers = _read(path, _format_of(path, format))
    return store.record_answers(
        [answer for _, answer in lines_and_answers],
        origins=[f"{path}, line {line}" for line, _ in lines_and_answers],
    )


def read_ratings(path: str | Path, *, format: str | None = None) -> list[Rating]:
    """The ratings in a file written by :func:`export_ratings` (CSV or JSON lines); see :func:`read_answers`."""
    return [a for a in read_answers(path, format=format) if isinstance(a, Rating)]


def read_comparisons(path: str | Path, *, format: str | None = None) -> list[Comparison]:
    """The comparisons in a file written by :func:`export_ratings`; see :func:`read_answers`."""
    return [a for a in read_answers(path, format=format) if isinstance(a, Comparison)]


def read_answers(path: str | Path, *, format: str | None = None) -> list[Rating | Comparison]:
    """The answers in a file written by :func:`export_ratings` (CSV or JSON lines), in its order.

    Raises:
        ValueError: Naming the line and the field, if a record lacks a field, has a value
            of the wrong type or out of range, or an outcome of another length than the
            first record's.
    """
    path = Path(path)
    return [answer for _, answer in _read(path, _format_of(path, format))]


def _read(path: Path, format: str) -> list[tuple[int, Rating | Comparison]]:
    """``(line, answer)`` of every record in the file, each checked on its own and against the first."""
    text = _text(path)
    raw = _jsonl_records(path, text) if format == "jsonl" else _csv_records(path, text)
    out: list[tuple[int, Rating | Comparison]] = []
    d = None
    for line, fields in raw:
        answer = Comparison(**fields) if "first_id" in fields else Rating(**fields)
        try:
            answer.validate()
        except ValueError as err:
            raise ValueError(f"{path}, line {line}, {err}") from err
        n = len(answer.outcome) if isinstance(answer, Rating) else len(answer.first_outcome)
        if d is not None and n != d[1]:
            name = "outcome" if isinstance(answer, Rating) else "first_outcome"
            raise ValueError(f"{path}, line {line}, field {name!r}: {n} features, but line {d[0]} has {d[1]}")
        d = d or (line, n)
        out.append((line, answer))
    return out


def _text(path: Path) -> str:
    data = path.read_bytes()
    try:
        return data.decode("utf-8-sig")  # the byte-order mark spreadsheet tools write is dropped
    except UnicodeDecodeError as err:
        line = data.count(b"\n", 0, err.start) + 1
        bad = data[err.start : err.start + 1]
        raise ValueError(f"{path}, line {line}: not UTF-8 text (byte {bad!r} at offset {err.start})") from err


# ---------------------------------------------------------------------- JSON lines
def _jsonl_records(path: Path, text: str) -> list[tuple[int, dict[str, Any]]]:
    def refuse_constant(name: str) -> None:
        raise ValueError(f"{name} is not a JSON number")

    records = []
    for line, source in enumerate(text.split("\n"), 1):  # not splitlines: U+2028 may sit in a JSON string
        if not source.strip():
            continue
        try:
            obj = json.loads(source, parse_constant=refuse_constant)
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}, line {line}: not JSON ({err.msg})") from err
        except ValueError as err:
            raise ValueError(f"{path}, line {line}: not JSON ({err})") from err
        if not isinstance(obj, dict):
            raise ValueError(f"{path}, line {line}: a record must be a JSON object; got {type(obj).__name__}")
        records.append((line, _jsonl_fields(path, line, obj)))
    return records


def _jsonl_fields(path: Path, line: int, obj: dict[str, Any]) -> dict[str, Any]:
    def field(name: str, check: Callable[[Any], bool], expected: str) -> Any:
        if name not in obj:
            raise ValueError(f"{path}, line {line}, field {name!r}: missing")
        value = obj[name]
        if not check(value):
            raise ValueError(f"{path}, line {line}, field {name!r}: must be {expected}; got {value!r}")
        return value

    def numbers(name: str) -> tuple[float, ...]:
        value = field(name, lambda v: isinstance(v, list) and all(map(_is_json_number, v)), "a list of numbers")
        return tuple(_to_float(v) for v in value)

    question = obj.get("question", "rating")
    if question not in QUESTION_TYPES:
        raise ValueError(f"{path}, line {line}, field 'question': must be one of {QUESTION_TYPES}; got {question!r}")
    comparison = question == "comparison"
    integers = ("query_id", "first_id", "second_id", "iteration") if comparison else _INTEGER_FIELDS
    fields: dict[str, Any] = {name: field(name, _is_json_integer, "an integer") for name in integers}
    fields["kind"] = field("kind", _is_str, "text")
    name = "answer" if comparison else "value"
    value = field(name, lambda v: v is None or _is_json_number(v), "a number or null (skipped)")
    fields[name] = math.nan if value is None else _to_float(value)
    fields["rater"] = field("rater", _is_str, "text")
    fields["time"] = _to_float(field("time", _is_json_number, "a number"))
    for name in NOMINATION_FIELDS:
        if name in obj:
            value = field(name, lambda v: v is None or _is_json_number(v), "a number or null (not nominated)")
            fields[name] = math.nan if value is None else _to_float(value)
    for name in ("first_outcome", "second_outcome") if comparison else ("outcome",):
        fields[name] = numbers(name)
    return fields


def _is_json_integer(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_json_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _is_str(v: object) -> bool:
    return isinstance(v, str)


def _to_float(v: float) -> float:
    try:
        return float(v)
    except OverflowError:  # an integer beyond float's range: refused as not finite
        return math.inf if v > 0 else -math.inf


# ---------------------------------------------------------------------- CSV
def _csv_records(path: Path, text: str) -> list[tuple[int, dict[str, Any]]]:
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(reader, None)
        if header is None:
            return []
        columns = _csv_columns(path, header)
        records, line = [], reader.line_num + 1
        for row in reader:
            start, line = line, reader.line_num + 1  # a quoted field may span lines: report the first
            if not row:
                continue
            if len(row) != len(header):
                raise ValueError(f"{path}, line {start}: {len(row)} fields, but the header has {len(header)}")
            records.append((start, _csv_fields(path, start, row, columns)))
    except csv.Error as err:
        raise ValueError(f"{path}, line {reader.line_num}: not CSV ({err})") from err
    return records


def _csv_columns(path: Path, header: list[str]) -> dict[str, int]:
    """Where each field is: ``{name: index}`` with the outcome as ``outcome_0 .. outcome_{d-1}``."""
    columns: dict[str, int] = {}
    for i, name in enumerate(header):
        if name in columns:
            raise ValueError(f"{path}, line 1, field {name!r}: the header names it twice")
        columns[name] = i
    for name in FIELDS:
        if name not in columns:
            raise ValueError(f"{path}, line 1, field {name!r}: the header has no such column")
    outcome = [name for name in columns if name.startswith("outcome_")]
    expected = [f"outcome_{i}" for i in range(len(outcome))]
    if not outcome or sorted(outcome) != sorted(expected):
        raise ValueError(
            f"{path}, line 1, field 'outcome': the outcome columns must be outcome_0 .. outcome_{{d-1}}, d >= 1; "
            f"got {outcome}"
        )
    second = [name for name in columns if name.startswith("second_outcome_")]
    pairs = [name for name in COMPARISON_COLUMNS if name in columns]
    if (second or pairs) and (
        len(pairs) != len(COMPARISON_COLUMNS) or sorted(second) != sorted(f"second_{n}" for n in expected)
    ):
        raise ValueError(
            f"{path}, line 1, field 'second_outcome': a file with comparisons has the columns question, "
            f"second_rollout_id and second_outcome_0 .. second_outcome_{len(outcome) - 1}; got {pairs + second}"
        )
    return columns


def _csv_fields(path: Path, line: int, row: list[str], columns: dict[str, int]) -> dict[str, Any]:
    def number(name: str, *, empty: float | None = None) -> float:
        text = row[columns[name]]
        if text == "" and empty is not None:
            return empty
        if not _CSV_NUMBER.fullmatch(text):
            raise ValueError(f"{path}, line {line}, field {name!r}: must be a number in decimal notation; got {text!r}")
        return float(text)

    def integer(name: str) -> int:
        text = row[columns[name]]
        if not _CSV_INTEGER.fullmatch(text):
            raise ValueError(f"{path}, line {line}, field {name!r}: must be an integer; got {text!r}")
        return int(text)

    def text(name: str) -> str:
        value = row[columns[name]]
        return value[1:] if value.startswith(_TEXT_MARK) else value  # the export's mark (module docstring)

    d = sum(name.startswith("outcome_") for name in columns)
    question = text("question") if "question" in columns else "rating"
    if question not in QUESTION_TYPES:
        raise ValueError(f"{path}, line {line}, field 'question': must be one of {QUESTION_TYPES}; got {question!r}")
    fields = {
        **{name: integer(name) for name in _INTEGER_FIELDS},
        "kind": text("kind"),
        "value": number("value", empty=math.nan),
        "rater": text("rater"),
        "time": number("time"),
        **{name: number(name, empty=math.nan) for name in NOMINATION_FIELDS if name in columns},
        "outcome": tuple(number(f"outcome_{i}") for i in range(d)),
    }
    if question == "rating":
        for name in ("second_rollout_id", *(f"second_outcome_{i}" for i in range(d))):
            if name in columns and row[columns[name]] != "":
                raise ValueError(
                    f"{path}, line {line}, field {name!r}: must be empty on a rating's row; got {row[columns[name]]!r}"
                )
        return fields
    return {
        "query_id": fields["query_id"],
        "first_id": fields.pop("rollout_id"),
        "second_id": integer("second_rollout_id"),
        "iteration": fields["iteration"],
        "kind": fields["kind"],
        "answer": fields["value"],
        "rater": fields["rater"],
        "time": fields["time"],
        **{name: fields[name] for name in NOMINATION_FIELDS if name in fields},
        "first_outcome": fields["outcome"],
        "second_outcome": tuple(number(f"second_outcome_{i}") for i in range(d)),
    }
