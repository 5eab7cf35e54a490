"""Browser tests: skipped without Playwright or chromium, except under CI where that fails them.

``pw`` is the one Playwright driver of the session: the sync API allows only one at a time per
thread, and module fixtures (each with its own browser) overlap.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from browser_support import require_browser, sync_api


@pytest.fixture(scope="session", autouse=True)
def _browser_available() -> None:
    # Session-scoped so that it runs before the modules' browser fixtures.
    require_browser()


@pytest.fixture(scope="session")
def pw(_browser_available: None) -> Iterator[Any]:
    with sync_api.sync_playwright() as p:
        yield p
