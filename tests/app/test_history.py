"""The telemetry history: bounded, restarted on a new epoch, CSV through the csv module, streamed."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterator

from app.history import History, csv_chunks


def test_history_keeps_only_the_newest_frames() -> None:
    h = History(maxlen=5)
    h.restart(("t_s", "x_m"))
    for i in range(8):
        h.append([i * 0.02, float(i)])
    names, rows = h.snapshot()
    assert names == ("t_s", "x_m") and len(h) == 5 and h.maxlen == 5
    assert [r[1] for r in rows] == [3.0, 4.0, 5.0, 6.0, 7.0]


def test_a_snapshot_is_not_changed_by_later_frames_or_a_restart() -> None:
    h = History(maxlen=3)
    h.restart(("t_s",))
    h.append([0.0])
    _, rows = h.snapshot()
    h.append([0.02])
    h.restart(("t_s", "y"))
    assert [list(r) for r in rows] == [[0.0]]
    assert len(h) == 0 and h.snapshot() == (("t_s", "y"), [])


def test_csv_has_a_header_and_full_precision_rows_nan_as_nan() -> None:
    rows = [[0.1, math.nan, 1 / 3], [0.2, math.inf, -1e-300]]
    text = "".join(csv_chunks(("t_s", "a", "b"), rows))
    parsed = list(csv.reader(io.StringIO(text)))
    assert parsed[0] == ["t_s", "a", "b"]
    assert parsed[1] == ["0.1", "nan", repr(1 / 3)]
    assert [float(v) for v in parsed[2]] == [0.2, math.inf, -1e-300]
    assert text.endswith("\n") and "\r" not in text


def test_csv_quotes_what_needs_quoting() -> None:
    text = "".join(csv_chunks(("a,b", 'say "hi"'), []))
    assert list(csv.reader(io.StringIO(text))) == [["a,b", 'say "hi"']]


def test_csv_is_streamed_in_chunks_reading_rows_only_as_needed() -> None:
    taken = 0

    def rows() -> Iterator[list[float]]:
        nonlocal taken
        for i in range(45):
            taken += 1
            yield [float(i)]

    chunks = csv_chunks(("x",), rows(), chunk=20)
    assert next(chunks) == "x\n"
    assert taken == 0  # the header goes out before any row is formatted
    first = next(chunks)
    assert first.count("\n") == 20 and taken == 20
    rest = list(chunks)
    assert [c.count("\n") for c in rest] == [20, 5] and taken == 45
