"""The Sweeps view in headless Chromium against the real server: start a small sweep from the
page, wait for its map, click a cell, and find that flight's parameters and seed in the live lab;
fly the default sweep (density x motor limit on the heavy-tether preset) with its progress in
flights, its log ratio scale centred on 1, its axis titles and its climb flags, and restore a
finished sweep's form with "show".

The server is this module's own (its sweeps kept in a temporary directory, no 3D view), so the
sweep shares no state with the other browser tests.
"""

from __future__ import annotations

import contextlib
import re
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager as ContextManager
from pathlib import Path
from typing import Any

import pytest
from browser_support import ARTIFACTS, CHROMIUM, CHROMIUM_ARGS, block_external, rest, wait_for

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def base_url(serve: Callable[..., ContextManager[str]],
             tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    env = {"TETHERLAB_VISER": "0", "TETHERLAB_AUTOSTART": "1",
           "TETHERLAB_SWEEP_DIR": str(tmp_path_factory.mktemp("sweeps_view") / "store")}
    with serve("sweeps_view", env, startup_s=120.0) as base:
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
        page.select_option("#sweep-scenario", "")  # from the live flight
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
        assert status.startswith("done: 4 / 4 flights"), status
        assert page.get_attribute("#sweep-download", "href", timeout=1000).endswith(
            "/results.parquet")

        listing = rest(base_url, "GET", "/api/sweeps")
        record = listing["sweeps"][0]
        heat = rest(base_url, "GET", f"/api/sweeps/{record['id']}/map?x=tether_density_kg_per_m"
                                     "&y=noise_deg")
        # the cell at density 2, noise 1: its value on the page is the API's (the ratio first)
        cell = page.locator("#sweep-heatmap .sweep-cell[data-ix='1'][data-iy='1']")
        assert float(cell.get_attribute("data-value") or "nan") == pytest.approx(
            heat["ratio"][1][1])
        page.select_option("#sweep-metric", "adaptive_rms")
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


SCREENS = Path("/work/screens")


def test_the_default_sweep_maps_where_adaptation_pays_and_show_restores_its_form(
        base_url: str, pw: Any) -> None:
    browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
    context = browser.new_context(viewport={"width": 1440, "height": 1000})
    page = context.new_page()
    errors: list[str] = []
    try:
        block_external(context, [])
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(base_url + "/")
        page.wait_for_function("() => document.querySelector('#sweep-scenario').value !== ''",
                               timeout=15000)
        listing = rest(base_url, "GET", "/api/sweeps")
        default = listing["default"]
        # the number boxes' ranges are the server's, not the page's own
        for sel, name in (("#sweep-seeds", "seeds"), ("#sweep-duration", "duration_s")):
            limit = listing["limits"][name]
            shown = page.eval_on_selector(sel, "e => [Number(e.min), Number(e.max), e.step]")
            step = limit.get("step")
            assert shown[:2] == [limit["min"], limit["max"]], sel
            assert (float(shown[2]) == step) if step is not None else shown[2] == "any", sel
        x, y = default["axes"]
        form = {"#sweep-scenario": "heavy-tether", "#sweep-x": x["name"], "#sweep-y": y["name"],
                "#sweep-x-values": f"{x['start']:g}:{x['stop']:g}:{x['count']}",
                "#sweep-y-values": f"{y['start']:g}:{y['stop']:g}:{y['count']}",
                "#sweep-seeds": str(default["seeds"]), "#sweep-duration": "80"}
        assert {sel: page.input_value(sel) for sel in form} == form
        total = x["count"] * y["count"] * default["seeds"]
        t0 = time.monotonic()
        page.click("#sweep-start")
        # progress as flights done out of the total, while it runs
        statuses: set[str] = set()
        cells = x["count"] * y["count"]
        # (the page may show an earlier sweep's map meanwhile: wait for this one's)
        while not ((page.text_content("#sweep-status") or "").startswith(
                f"done: {total} / {total}")
                and page.locator("#sweep-heatmap .sweep-cell").count() == cells):
            statuses.add(page.text_content("#sweep-status") or "")
            assert time.monotonic() - t0 < 300, statuses
            time.sleep(0.05)
        print(f"default sweep ({total} flights of 80 s) mapped in {time.monotonic() - t0:.1f} s "
              "from the click")
        running = [s for s in statuses if s.startswith("running: ")]
        assert running, statuses
        for text in running:
            done = int(re.match(r"running: (\d+) / (\d+) flights", text).group(1))
            assert 0 <= done <= total and f"/ {total} flights" in text
        assert (page.text_content("#sweep-status") or "").startswith(
            f"done: {total} / {total} flights")
        assert page.locator("#sweep-heatmap .sweep-cell").count() == x["count"] * y["count"]
        record = rest(base_url, "GET", "/api/sweeps")["sweeps"][0]
        heat = rest(base_url, "GET", f"/api/sweeps/{record['id']}/map")
        # axes titled with label and unit
        assert page.text_content("#sweep-x-title") == "Tether density ρ [kg/m]"
        assert page.text_content("#sweep-y-title") == "Motor limit ω_max [rad/s]"
        # the ratio's colours are the server's log scale; the climb flags its ceilings
        cells = page.eval_on_selector_all("#sweep-heatmap .sweep-cell", """cells => cells.map(
            b => [Number(b.dataset.iy), Number(b.dataset.ix), b.dataset.colour,
                  b.dataset.cannotClimb === 'true', getComputedStyle(b).backgroundImage])""")
        for iy, ix, colour, flagged, image in cells:
            assert colour == (heat["ratio_colour"][iy][ix] or "#dddddd")
            assert flagged == heat["cannot_climb"][iy][ix]
            assert ("gradient" in image) == flagged
        assert any(heat["cannot_climb"][0]) and not any(heat["cannot_climb"][-1])
        # the boundary shows: strong motors, heavy tethers lose the fixed gain, light ones not
        assert heat["fixed_fails"][-1][-1] and not heat["fixed_fails"][-1][0]
        # the legend is centred on 1: the tick "1" sits in the middle of a symmetric log scale
        ticks = page.eval_on_selector_all(
            "#sweep-legend .sweep-legend-tick", "t => t.map(e => [e.textContent, "
            "Number(e.dataset.position)])")
        assert ["1", 0.5] in ticks and ticks[0][0] == "≤ 0.1" and ticks[-1][0] == "≥ 10"
        centre = heat["ratio_scale"]["colorscale"][len(heat["ratio_scale"]["colorscale"]) // 2]
        assert centre[0] == 0.5
        SCREENS.mkdir(exist_ok=True)
        page.locator("#sweeps").screenshot(path=str(SCREENS / "sweep-map.png"))

        # another form, then "show" puts the finished sweep's back
        page.select_option("#sweep-scenario", "")
        page.select_option("#sweep-y", "")
        page.fill("#sweep-x-values", "1,2")
        page.fill("#sweep-seeds", "1")
        page.fill("#sweep-duration", "5")
        page.click(f"#sweep-list li[data-id='{record['id']}'] .sweep-show")
        wait_for(lambda: page.input_value("#sweep-scenario") == "heavy-tether", 10,
                 "the form restored")
        assert {sel: page.input_value(sel) for sel in form} == form
        assert errors == []
    finally:
        with contextlib.suppress(Exception):
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "sweeps-default.png"), full_page=True)
        browser.close()
