"""pytest plugin for mutation runs (``-p scripts.mutation_order``, set in ``[tool.mutmut]``).

mutmut stops a mutant's tests at the first failure (``-x``), so the order decides how long a killed
mutant costs: the targeted ``test_kills_*`` files run first, then the engine's tests, then the app's,
each group in its usual order. A plain ``pytest`` run never loads this module.
"""

from __future__ import annotations

from typing import Any


def _rank(nodeid: str) -> int:
    path = nodeid.split("::", 1)[0]
    name = path.rsplit("/", 1)[-1]
    if name.startswith("test_kills_"):
        return 0
    if "tests/sim_core/" in path:
        return 1
    return 2


def pytest_collection_modifyitems(session: Any, config: Any, items: list[Any]) -> None:
    # sorted() is stable: within a group, pytest's order (and its fixture scoping) is kept.
    items[:] = sorted(items, key=lambda item: _rank(item.nodeid))
