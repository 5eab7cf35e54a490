"""The Sweeps view in headless Chromium against the real server: start a small sweep from the
page, wait for its map, click a cell, and find that flight's parameters and seed in the live lab.

The server is this module's own (its sweeps kept in a temporary directory, no 3D view), so the
sweep shares no state with the other browser tests.
"""

from __future__ import annotations

import contextlib
import json
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager as ContextManager
from typing import Any

import pytest
from browser_support import ARTIFACTS, CHROMIUM, CHROMIUM_ARGS, block_external, wait_for

pytestmark = pytest.mark.browser


def rest(base: str, method: str, path: str, body: dict[str, Any] | None = None) -> Any:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, method=method,
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=60) as resp:
        return json.loads(resp.read())


@pytest.fixture(scope="module")
def base_url(serve: Callable[..., ContextManager[str]],
             tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    env = {"TETHERLAB_VISER": "0",
           "TETHERLAB_SWEEP_DIR": str(tmp_path_factory.mktemp("sweeps_view") / "store")}
    with serve("sweeps_view", env, startup_s=120.0, flying=True) as base:
        yield base


def test_a_sweep_from_the_page_draws_its_map_and_a_cell_flies_live(base_url: str,
                                                                    pw: Any) -> None:
    browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
    context = browser.new_context(viewport={"width": 1440, "height": 1000})
    page = context.new_page()
    blocked: list[str] = []
    errors: list[str] = []
    try:
        block_external(context, blocked)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(base_url + "/")
        page.wait_for_function("() => document.querySelectorAll('#sweep-x option').length > 5",
                               timeout=15000)
        assert rest(base_url, "GET", "/api/params")["tether_density_kg_per_m"] == 0.2
        page.select_option("#sweep-x", "tether_density_kg_per_m")
        page.fill("#sweep-x-values", "0.2,2")
        page.select_option("#sweep-y", "noise_deg")
        page.fill("#sweep-y-values", "0.5:1:2")
        page.fill("#sweep-seeds", "1")
        page.fill("#sweep-duration", "6")
        page.click("#sweep-start")
        # progress shows while it runs, the map once it is done
        page.wait_for_selector("#sweep-heatmap .sweep-cell", timeout=180_000)
        assert page.locator("#sweep-heatmap .sweep-cell").count() == 4
        status = page.text_content("#sweep-status") or ""
        assert status.startswith("done: 4 of 4 flights"), status
        assert page.get_attribute("#sweep-download", "href", timeout=1000).endswith(
            "/results.parquet")

        listing = rest(base_url, "GET", "/api/sweeps")
        record = listing["sweeps"][0]
        heat = rest(base_url, "GET", f"/api/sweeps/{record['id']}/map?x=tether_density_kg_per_m"
                                     "&y=noise_deg")
        # the cell at density 2, noise 1: its value on the page is the API's
        cell = page.locator("#sweep-heatmap .sweep-cell[data-ix='1'][data-iy='1']")
        assert float(cell.get_attribute("data-value") or "nan") == pytest.approx(
            heat["adaptive_rms"][1][1])
        flight = heat["member"][1][1]
        assert flight["params"] == {"tether_density_kg_per_m": 2.0, "noise_deg": 1.0}
        before = rest(base_url, "GET", "/api/state")
        cell.click()

        seen: dict[str, Any] = {}

        def loaded() -> bool:
            params = rest(base_url, "GET", "/api/params")
            state = rest(base_url, "GET", "/api/state")
            seen.update(density=params["tether_density_kg_per_m"], noise=params["noise_deg"],
                        seed=state["seed"], running=state["running"], epoch=state["epoch"],
                        status=page.text_content("#sweep-status"))
            return (params["tether_density_kg_per_m"] == 2.0 and params["noise_deg"] == 1.0
                    and state["seed"] == flight["seed"] and state["running"]
                    and state["epoch"] > before["epoch"])

        try:
            wait_for(loaded, 20, "the clicked flight in the live lab")
        except BaseException:
            print("last seen:", seen, "expected seed", flight["seed"], "epoch before",
                  before["epoch"])
            raise
        wait_for(lambda: (page.text_content("#sweep-status") or "").startswith("flying live"),
                 5, "the page to say it flies the cell")
        assert blocked == [] and errors == []
    finally:
        with contextlib.suppress(Exception):
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "sweeps-view.png"), full_page=True)
        browser.close()
