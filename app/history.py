"""The live flight's record: an hour of frames in numpy blocks, the timeline's marks, and the CSV.

:class:`History` keeps the newest :data:`HISTORY_FRAMES` frames (an hour at 50 Hz) in float64
blocks of :data:`BLOCK_ROWS` rows, allocated as the flight goes: one row costs its values and
nothing else (a deque of per-row arrays costs an object per frame), and the bound holds to the
row. A :class:`Snapshot` is a list of views of those blocks; a row once written is never written
again, so a snapshot stays valid, without a copy, while the flight goes on or restarts. It gives
the rows for the CSV, the columns for the summary, a decimated table for the whole-flight view
and the frame nearest a time for the timeline.

The CSV is ``tetherlab run``'s ``telemetry.csv`` format: a header of field names, then one row per
frame at full (``repr``) precision, NaN as ``nan``, written by the :mod:`csv` module. It is produced
in chunks so that a route can yield to the event loop between them.

:class:`Marks` are the timeline's labels (parameter changes, lesson start and end, reset, preset).
"""

from __future__ import annotations

import csv
import io
import math
from collections import deque
from collections.abc import Iterable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np

#: Frames kept: an hour at 50 Hz.
HISTORY_FRAMES: int = 180_000
#: Rows per block: with the twin's 157 fields a block is 5 MB; the blocks hold the bound's rows
#: rounded up to whole blocks, plus the one the oldest rows are being dropped from.
BLOCK_ROWS: int = 4096
#: Rows per CSV chunk (20 twin frames format in about 1.5 ms).
CSV_CHUNK_ROWS: int = 20
#: Marks kept per flight (a slider dragged for an hour is coalesced; see :meth:`Marks.add`).
MAX_MARKS: int = 500
#: Parameter changes closer than this in simulated time make one mark, s.
MARK_MERGE_S: float = 1.0


class Snapshot:
    """The frames of a :class:`History` at one moment, oldest first (read-only views).

    Parameters
    ----------
    names : tuple of str
        Field names, in column order.
    parts : list of numpy.ndarray
        Consecutive 2-D row blocks, shape ``(rows, len(names))``.
    """

    def __init__(self, names: tuple[str, ...], parts: Sequence[np.ndarray]) -> None:
        self.names = names
        self._parts = [p for p in parts if len(p)]
        self._t = names.index("t_s") if "t_s" in names else None

    def __len__(self) -> int:
        return sum(len(p) for p in self._parts)

    def rows(self, chunk: int = CSV_CHUNK_ROWS) -> Iterator[list[float]]:
        """Every frame as a list of Python floats, converted ``chunk`` rows at a time."""
        for part in self._parts:
            for a in range(0, len(part), chunk):
                yield from part[a:a + chunk].tolist()

    def array(self) -> np.ndarray:
        """All frames as one new ``(n, len(names))`` float64 array."""
        if not self._parts:
            return np.empty((0, len(self.names)))
        return np.concatenate(self._parts)

    def columns(self) -> dict[str, np.ndarray]:
        """Field name -> 1-D array of the whole record (views of one new array)."""
        data = self.array()
        return {name: data[:, i] for i, name in enumerate(self.names)}

    def times(self) -> np.ndarray:
        """The ``t_s`` column (empty if the record has none)."""
        if self._t is None or not self._parts:
            return np.empty(0)
        return np.concatenate([p[:, self._t] for p in self._parts])

    def t_range(self) -> tuple[float, float] | None:
        """``(first, last)`` frame time, or None for an empty record."""
        if self._t is None or not self._parts:
            return None
        return float(self._parts[0][0, self._t]), float(self._parts[-1][-1, self._t])

    def take(self, index: np.ndarray) -> np.ndarray:
        """The rows at the (sorted) global positions ``index``, as a new array."""
        out = []
        offset = 0
        for part in self._parts:
            sel = index[(index >= offset) & (index < offset + len(part))] - offset
            if sel.size:
                out.append(part[sel])
            offset += len(part)
        return np.concatenate(out) if out else np.empty((0, len(self.names)))

    def nearest(self, t_s: float) -> list[float] | None:
        """The frame whose time is nearest ``t_s`` (the earlier of two equally near)."""
        t = self.times()
        if not t.size:
            return None
        i = int(np.searchsorted(t, t_s))
        if i == t.size or (i > 0 and t_s - t[i - 1] <= t[i] - t_s):
            i -= 1
        return self.take(np.array([i]))[0].tolist()

    def decimated(self, max_rows: int, t0_s: float | None = None,
                  t1_s: float | None = None) -> tuple[np.ndarray, int]:
        """Every ``stride``-th frame with ``t0_s <= t <= t1_s``, at most ``max_rows`` of them.

        Returns
        -------
        rows : numpy.ndarray
            The kept frames, the first in the window included.
        stride : int
            The smallest step that keeps at most ``max_rows`` rows.
        """
        t = self.times()
        a = 0 if t0_s is None else int(np.searchsorted(t, t0_s, side="left"))
        b = t.size if t1_s is None else int(np.searchsorted(t, t1_s, side="right"))
        n = max(0, b - a)
        stride = max(1, math.ceil(n / max_rows))
        return self.take(np.arange(a, a + n, stride)), stride


class History:
    """The newest ``maxlen`` frames (oldest dropped first), with their field names.

    Parameters
    ----------
    maxlen : int
        Frames kept.
    block_rows : int
        Rows per allocated block.
    """

    def __init__(self, maxlen: int = HISTORY_FRAMES, block_rows: int = BLOCK_ROWS) -> None:
        self._maxlen = maxlen
        self._block_rows = max(1, min(block_rows, maxlen))
        self._blocks: deque[np.ndarray] = deque()
        self._start = 0  # first kept row of the oldest block
        self._fill = 0   # rows written in the newest block
        self._len = 0
        self.fields: tuple[str, ...] = ()

    @property
    def maxlen(self) -> int:
        """Frames kept at most."""
        return self._maxlen

    @property
    def nbytes(self) -> int:
        """Bytes held by the blocks."""
        return sum(b.nbytes for b in self._blocks)

    def __len__(self) -> int:
        return self._len

    def append(self, row: Sequence[float]) -> None:
        """Keep one frame (copied into the newest block)."""
        if not self._blocks or self._fill == self._block_rows:
            self._blocks.append(np.empty((self._block_rows, len(self.fields) or len(row))))
            self._fill = 0
        self._blocks[-1][self._fill] = row
        self._fill += 1
        self._len += 1
        if self._len > self._maxlen:
            self._len -= 1
            self._start += 1
            if self._start == self._block_rows:
                self._blocks.popleft()
                self._start = 0

    def restart(self, fields: Sequence[str]) -> None:
        """Forget every frame; the frames to come have ``fields``."""
        self._blocks.clear()
        self._start = self._fill = self._len = 0
        self.fields = tuple(fields)

    def snapshot(self) -> Snapshot:
        """The field names and the frames, oldest first (views, never modified)."""
        blocks = list(self._blocks)
        parts = []
        for i, block in enumerate(blocks):
            lo = self._start if i == 0 else 0
            hi = self._fill if i == len(blocks) - 1 else self._block_rows
            parts.append(block[lo:hi])
        return Snapshot(self.fields, parts)


def _value_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


class Marks:
    """The timeline's marks of one flight: ``{"t_s", "kind", "text"}``, oldest first.

    ``kind`` is ``param`` (text ``"name = value, ..."``, SI values), ``lesson``, ``preset`` or
    ``reset``. Parameter changes within :data:`MARK_MERGE_S` of the last parameter mark join it
    (a dragged slider is one mark, with its last value); beyond :data:`MAX_MARKS` the oldest go.
    """

    def __init__(self) -> None:
        self._marks: deque[dict[str, Any]] = deque(maxlen=MAX_MARKS)
        self._values: dict[str, Any] = {}  # of the last mark, while it is a parameter mark

    def clear(self) -> None:
        """Forget every mark (a new flight)."""
        self._marks.clear()
        self._values = {}

    def add(self, kind: str, t_s: float, text: str) -> None:
        """Mark an event at ``t_s``."""
        self._marks.append({"t_s": float(t_s), "kind": kind, "text": text})
        self._values = {}

    def add_params(self, t_s: float, values: Mapping[str, Any]) -> None:
        """Mark parameter changes (name -> new value) at ``t_s``, merged with a recent one."""
        last = self._marks[-1] if self._marks else None
        if last is not None and last["kind"] == "param" and abs(t_s - last["t_s"]) <= MARK_MERGE_S:
            self._marks.pop()
            t_s, values = last["t_s"], {**self._values, **values}
        text = ", ".join(f"{name} = {_value_text(v)}" for name, v in values.items())
        self._marks.append({"t_s": float(t_s), "kind": "param", "text": text})
        self._values = dict(values)

    def list(self) -> list[dict[str, Any]]:
        """The marks as plain dictionaries (copies)."""
        return [dict(m) for m in self._marks]


def csv_chunks(names: Sequence[str], rows: Iterable[Sequence[float]],
               chunk: int = CSV_CHUNK_ROWS) -> Iterator[str]:
    """CSV text: the header first, then chunks of ``chunk`` rows."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")

    def take() -> str:
        text = buf.getvalue()
        buf.seek(0)
        buf.truncate()
        return text

    writer.writerow(names)
    yield take()
    pending = 0
    for row in rows:
        writer.writerow(row)
        pending += 1
        if pending == chunk:
            pending = 0
            yield take()
    if pending:
        yield take()
