"""The bounded telemetry buffer behind ``GET /api/telemetry.csv``, and its CSV, streamed.

The CSV is ``tetherlab run``'s ``telemetry.csv`` format: a header of field names, then one row per
frame at full (``repr``) precision, NaN as ``nan``, written by the :mod:`csv` module. It is produced
in chunks so that a route can yield to the event loop between them.
"""

from __future__ import annotations

import csv
import io
from array import array
from collections import deque
from collections.abc import Iterable, Iterator, Sequence

#: Frames kept: ten minutes at 50 Hz.
HISTORY_FRAMES: int = 30_000
#: Rows per CSV chunk (20 twin frames format in about 1.5 ms).
CSV_CHUNK_ROWS: int = 20


class History:
    """The newest ``maxlen`` frames (oldest dropped first), with their field names.

    Parameters
    ----------
    maxlen : int
        Frames kept.
    """

    def __init__(self, maxlen: int = HISTORY_FRAMES) -> None:
        self._rows: deque[array[float]] = deque(maxlen=maxlen)
        self.fields: tuple[str, ...] = ()

    @property
    def maxlen(self) -> int:
        """Frames kept at most."""
        return self._rows.maxlen or 0

    def __len__(self) -> int:
        return len(self._rows)

    def append(self, row: Sequence[float]) -> None:
        """Keep one frame (copied into a compact array)."""
        self._rows.append(array("d", row))

    def restart(self, fields: Sequence[str]) -> None:
        """Forget every frame; the frames to come have ``fields``."""
        self._rows.clear()
        self.fields = tuple(fields)

    def snapshot(self) -> tuple[tuple[str, ...], list[array[float]]]:
        """The field names and the frames, oldest first (the rows are shared, never modified)."""
        return self.fields, list(self._rows)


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
