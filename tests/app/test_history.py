"""The telemetry history: bounded to the row, an hour at the length of real use in bounded memory,
restarted on a new epoch, snapshots that later frames never change, decimation, the nearest frame,
the timeline's marks, and the CSV through the csv module, streamed."""

from __future__ import annotations

import csv
import io
import math
import tracemalloc
from collections.abc import Iterator

import numpy as np
import pytest

from app.history import (
    BLOCK_ROWS,
    HISTORY_FRAMES,
    MARK_MERGE_S,
    MAX_MARKS,
    History,
    Marks,
    csv_chunks,
)
from sim_core.telemetry import field_names


def _filled(n: int, maxlen: int, block_rows: int = 4) -> History:
    h = History(maxlen=maxlen, block_rows=block_rows)
    h.restart(("t_s", "x_m"))
    for i in range(n):
        h.append([i * 0.02, float(i)])
    return h


def test_history_keeps_only_the_newest_frames() -> None:
    for n in range(12):  # across block boundaries (4 rows a block), below and above the bound
        h = _filled(n, maxlen=5, block_rows=4)
        snap = h.snapshot()
        assert snap.names == ("t_s", "x_m") and h.maxlen == 5
        assert len(h) == len(snap) == min(n, 5)
        assert [r[1] for r in snap.rows()] == [float(i) for i in range(max(0, n - 5), n)]


def test_a_snapshot_is_not_changed_by_later_frames_or_a_restart() -> None:
    h = _filled(3, maxlen=6, block_rows=4)
    snap = h.snapshot()
    for i in range(3, 20):  # the snapshot's block gets new rows, then is dropped
        h.append([i * 0.02, float(i)])
    h.restart(("t_s", "y"))
    assert list(snap.rows()) == [[0.0, 0.0], [0.02, 1.0], [0.04, 2.0]]
    assert len(h) == 0 and list(h.snapshot().rows()) == [] and h.snapshot().names == ("t_s", "y")


def test_an_hour_of_twin_frames_stays_within_its_bound_and_drops_the_oldest() -> None:
    names = field_names(True)
    extra = 1000  # frames beyond the hour: the oldest must go
    row = np.arange(len(names), dtype=float)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        h = History()
        h.restart(names)
        for i in range(HISTORY_FRAMES + extra):
            row[0] = i * 0.02
            h.append(row)
        used = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    # The frames, in whole blocks, plus the block the oldest are dropped from.
    values = (math.ceil(HISTORY_FRAMES / BLOCK_ROWS) + 1) * BLOCK_ROWS * len(names) * 8
    print(f"\n{HISTORY_FRAMES} frames x {len(names)} fields: {used / 1e6:.1f} MB traced, "
          f"{h.nbytes / 1e6:.1f} MB of blocks (values alone: "
          f"{HISTORY_FRAMES * len(names) * 8 / 1e6:.1f} MB)")
    assert len(h) == HISTORY_FRAMES
    assert h.nbytes <= values and used <= values * 1.01
    snap = h.snapshot()
    assert snap.t_range() == pytest.approx((extra * 0.02, (HISTORY_FRAMES + extra - 1) * 0.02))
    assert np.allclose(np.diff(snap.times()), 0.02)  # every frame kept, in order


def test_columns_are_the_frames_by_name() -> None:
    h = _filled(10, maxlen=7)
    cols = h.snapshot().columns()
    assert list(cols) == ["t_s", "x_m"]
    assert cols["x_m"].tolist() == [float(i) for i in range(3, 10)]
    assert cols["t_s"] == pytest.approx(np.arange(3, 10) * 0.02)


@pytest.mark.parametrize(("n", "max_rows", "stride"), [(10, 100, 1), (10, 5, 2), (10, 4, 3),
                                                        (10, 1, 10), (9, 3, 3)])
def test_decimation_keeps_every_stride_th_frame_and_at_most_max_rows(
        n: int, max_rows: int, stride: int) -> None:
    h = _filled(n, maxlen=100)
    rows, got = h.snapshot().decimated(max_rows)
    assert got == stride and len(rows) <= max_rows
    assert rows[:, 1].tolist() == [float(i) for i in range(0, n, stride)]


def test_decimation_of_a_time_window_includes_its_ends() -> None:
    h = _filled(50, maxlen=100)
    rows, stride = h.snapshot().decimated(100, t0_s=0.1, t1_s=0.3)
    assert stride == 1 and rows[:, 1].tolist() == [float(i) for i in range(5, 16)]
    rows, _ = h.snapshot().decimated(100, t0_s=5.0)
    assert rows.shape == (0, 2)


def test_the_nearest_frame_to_a_time() -> None:
    h = History(maxlen=100, block_rows=3)
    h.restart(("t_s", "x_m"))
    for i in range(10):
        h.append([i * 0.25, float(i)])  # times exact in binary: halfway is halfway
    snap = h.snapshot()
    assert snap.nearest(0.0) == [0.0, 0.0]
    assert snap.nearest(0.6)[1] == 2.0 and snap.nearest(0.65)[1] == 3.0
    assert snap.nearest(0.625)[1] == 2.0  # halfway: the earlier frame
    assert snap.nearest(99.0)[1] == 9.0 and snap.nearest(-1.0)[1] == 0.0
    assert History().snapshot().nearest(0.0) is None


def test_marks_merge_a_dragged_slider_and_keep_events_apart() -> None:
    marks = Marks()
    marks.add("preset", 0.0, "preset paper, seed 0")
    marks.add_params(2.0, {"tether_density_kg_per_m": 0.3})
    marks.add_params(2.0 + MARK_MERGE_S / 2, {"tether_density_kg_per_m": 0.35,
                                               "wind_speed_mps": 2.0})
    marks.add_params(2.0 + 2 * MARK_MERGE_S, {"twin": True, "turbulence": "light"})
    marks.add("reset", 9.0, "reset")
    marks.add_params(9.0, {"noise_deg": 0.1})
    assert marks.list() == [
        {"t_s": 0.0, "kind": "preset", "text": "preset paper, seed 0"},
        {"t_s": 2.0, "kind": "param",
         "text": "tether_density_kg_per_m = 0.35, wind_speed_mps = 2"},
        {"t_s": 2.0 + 2 * MARK_MERGE_S, "kind": "param", "text": "twin = true, turbulence = light"},
        {"t_s": 9.0, "kind": "reset", "text": "reset"},
        {"t_s": 9.0, "kind": "param", "text": "noise_deg = 0.1"},
    ]
    for i in range(MAX_MARKS + 5):
        marks.add("reset", float(i), "reset")
    assert len(marks.list()) == MAX_MARKS and marks.list()[0]["t_s"] == 5.0
    marks.clear()
    assert marks.list() == []


def test_csv_has_a_header_and_full_precision_rows_nan_as_nan() -> None:
    rows = [[0.1, math.nan, 1 / 3], [0.2, math.inf, -1e-300]]
    text = "".join(csv_chunks(("t_s", "a", "b"), rows))
    parsed = list(csv.reader(io.StringIO(text)))
    assert parsed[0] == ["t_s", "a", "b"]
    assert parsed[1] == ["0.1", "nan", repr(1 / 3)]
    assert [float(v) for v in parsed[2]] == [0.2, math.inf, -1e-300]
    assert text.endswith("\n") and "\r" not in text


def test_csv_of_a_snapshot_is_at_full_precision() -> None:
    h = History(maxlen=10, block_rows=3)
    h.restart(("t_s", "v"))
    values = [[0.02 * i, 1 / 3 + i] for i in range(7)]
    for v in values:
        h.append(v)
    snap = h.snapshot()
    parsed = list(csv.reader(io.StringIO("".join(csv_chunks(snap.names, snap.rows(chunk=2))))))
    assert [[float(x) for x in r] for r in parsed[1:]] == values
    assert parsed[1] == [repr(0.0), repr(1 / 3)]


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
