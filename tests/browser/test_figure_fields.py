"""The report's figure definitions name only telemetry fields the schema has.

The live page's side of the same check is ``test_page_names_only_schema_fields`` in
``test_dashboard.py`` (it asks the page which fields its charts and warnings read). Here the
report's figures are built from a mapping that records every column they ask for.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import numpy as np

from app.report import build_figures
from sim_core.telemetry import field_names


class Recording(Mapping[str, np.ndarray]):
    """Telemetry columns (every schema field, plus any other name) that record what is read."""

    def __init__(self, n: int = 50) -> None:
        self.n = n
        self.read: set[str] = set()
        self._names = field_names(True)

    def __getitem__(self, key: str) -> np.ndarray:
        self.read.add(key)
        if key == "t_s":
            return np.arange(self.n) * 0.02
        return np.linspace(1.0, 2.0, self.n)  # positive: a log axis may take it

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def __contains__(self, key: object) -> bool:
        return key in self._names


def test_report_names_only_schema_fields() -> None:
    columns = Recording()
    figures = build_figures(columns)
    assert any(f.anchor == "health" for f in figures), [f.anchor for f in figures]
    missing = sorted(columns.read - set(field_names(True)))
    assert missing == [], f"report.py names fields the schema lacks: {missing}"
    for ch in ("roll", "pitch", "yaw", "alt"):
        assert {f"trace_P_{ch}", f"residual_{ch}"} <= columns.read
