"""examples/lessons.ipynb executed with nbclient in the venv's python3 kernel.

It must run without an error, show a DataFrame head of the flight, a plotly figure, and the claims
table of both lessons: every claim's sentence, each marked as holding (the lessons' claims hold on
their own seed's flight, which the notebook flies).
"""

from __future__ import annotations

from html.parser import HTMLParser
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

from sim_core import lessons  # noqa: E402 (after the skips)

NOTEBOOK = Path(__file__).resolve().parents[1] / "examples" / "lessons.ipynb"
#: Seconds a cell may take (a lesson's flight takes a few seconds; the first imports more).
CELL_TIMEOUT_S = 600
LESSONS = ("heavy-tether", "paper")


class _Tables(HTMLParser):
    """The rows (lists of cell texts) of every HTML table in a text."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[list[str]] = []
        self._cell: list[str] | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag == "tr":
            self.rows.append([])
        elif tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag: str) -> None:
        if tag in ("td", "th") and self._cell is not None and self.rows:
            self.rows[-1].append("".join(self._cell).strip())
            self._cell = None

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)


@pytest.fixture(scope="module")
def executed() -> object:
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOK.parent)}})
    client.execute()
    return nb


def _outputs(nb: object) -> list[dict]:
    return [o for cell in nb.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]


def test_the_notebook_runs_without_errors(executed: object) -> None:
    outputs = _outputs(executed)
    assert outputs
    errors = [o for o in outputs if o["output_type"] == "error"]
    assert not errors, errors[0].get("evalue") if errors else ""
    assert not [o for o in outputs if o["output_type"] == "stream" and o["name"] == "stderr"
                and "Traceback" in o["text"]]


def test_it_shows_a_dataframe_head_and_a_figure(executed: object) -> None:
    data = [o.get("data", {}) for o in _outputs(executed)]
    html = "\n".join(d.get("text/html", "") for d in data)
    assert "mass_kg" in html and "M_ideal_roll" in html
    assert any("application/vnd.plotly.v1+json" in d for d in data)


def test_it_shows_every_claim_of_both_lessons_holding(executed: object) -> None:
    tables = _Tables()
    for o in _outputs(executed):
        tables.feed(o.get("data", {}).get("text/html", ""))
    header = next(r for r in tables.rows if "text" in r and "holds" in r)
    text_col, holds_col = header.index("text"), header.index("holds")
    # pandas' header row begins with an empty cell over the index, so its body rows line up.
    shown = {r[text_col]: r[holds_col] for r in tables.rows if len(r) == len(header)}
    for name in LESSONS:
        for claim in lessons.get(name).claims:
            assert claim.text in shown, f"{name}: claim missing from the notebook's table"
            assert shown[claim.text] == "True", f"{name}: {claim.text}"
