"""The dashboard in headless Chromium against the real server.

One page is opened for the module. Every request that leaves the loopback interface is aborted and
counted (the page must need none: plotly.js comes from ``/vendor``), console errors and page errors
are collected, and a screenshot goes to ``test-artifacts/dashboard.png``. The flight is put back to
the paper preset afterwards.

Uses the shared ``live_server`` and ``secured_server`` fixtures of ``tests/conftest.py``.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Iterator
from typing import Any

import pytest
from browser_support import (
    ARTIFACTS,
    CHROMIUM,
    CHROMIUM_ARGS,
    block_external,
    rest,
    wait_for,
)

pytestmark = pytest.mark.browser

CHART_IDS = [
    "chart-roll", "chart-pitch", "chart-yaw", "chart-alt", "chart-rollpitch", "chart-mass",
    "chart-M-rollpitch", "chart-M-yawalt", "chart-M-error", "chart-health", "chart-idsum-roll",
    "chart-id-roll", "chart-idsum-pitch", "chart-id-pitch", "chart-idsum-yaw", "chart-id-yaw",
    "chart-idsum-alt", "chart-id-alt", "chart-rotors", "chart-wind",
]


#: The parameter controls are rendered from the spec once the hello has arrived.
CONTROLS_RENDERED = "() => document.querySelector('#param-panels [data-param]') !== null"


# --- helpers ------------------------------------------------------------------------------------
def restore_paper(base: str) -> None:
    rest(base, "PATCH", "/api/params", {"speed": 1})
    rest(base, "POST", "/api/preset", {"name": "paper", "seed": 0})
    rest(base, "POST", "/api/control", {"action": "start"})


# --- fixtures -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def base_url(live_server: str) -> str:
    return live_server.rstrip("/")


class Dashboard:
    """The open page and what was seen on it."""

    def __init__(self, page, base: str) -> None:
        self.page = page
        self.base = base
        self.blocked: list[str] = []
        self.console_errors: list[str] = []

    def js(self, expr: str, arg: Any = None) -> Any:
        return self.page.evaluate(expr, arg)

    def point_counts(self) -> dict[str, int]:
        return self.js("window.tetherlab.pointCounts()")


@pytest.fixture(scope="module")
def dash(base_url: str, pw: Any) -> Iterator[Dashboard]:
    restore_paper(base_url)
    browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
    context = browser.new_context(viewport={"width": 1440, "height": 900})
    page = context.new_page()
    d = Dashboard(page, base_url)
    try:
        block_external(context, d.blocked)
        page.on("console", lambda m: d.console_errors.append(f"console: {m.text}")
                if m.type == "error" else None)
        page.on("pageerror", lambda e: d.console_errors.append(f"pageerror: {e}"))
        page.goto(base_url + "/")
        page.wait_for_function("() => window.tetherlab && window.tetherlab.connected", timeout=15000)
        page.wait_for_function(CONTROLS_RENDERED, timeout=15000)
        yield d
    finally:
        with contextlib.suppress(Exception):
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "dashboard-final.png"), full_page=True)
        browser.close()
        restore_paper(base_url)


# --- tests --------------------------------------------------------------------------------------
def test_page_works_offline(dash: Dashboard) -> None:
    assert dash.js("typeof window.Plotly") == "object", "plotly.js did not load from /vendor"
    assert dash.js("window.tetherlab.connected") is True
    params = wait_for(lambda: dash.js("window.tetherlab.lastParams"), 5, "the hello params")
    assert "tether_density_kg_per_m" in params
    assert dash.js("document.getElementById('controls-fieldset').disabled") is False
    # No token on this server: the page controls.
    assert dash.page.inner_text("#access") == "controller"
    for chart_id in CHART_IDS:
        assert dash.page.locator(f"#{chart_id} .main-svg").count() > 0, f"#{chart_id} not drawn"
    assert dash.blocked == [], f"the page asked for non-loopback URLs: {dash.blocked}"
    # No external URL anywhere in what the page is made of.
    html = dash.js("document.documentElement.outerHTML")
    for needle in ("https://", "http://"):
        external = [u for u in html.split(needle)[1:] if not u.startswith(
            ("127.0.0.1", "localhost", "www.w3.org"))]
        assert not external, f"external {needle} reference in the page: {external[:3]}"


def test_every_control_has_a_label(dash: Dashboard) -> None:
    unlabeled = dash.js("""() => [...document.querySelectorAll('#controls input, #controls select')]
        .filter((el) => !el.id || !document.querySelector(`label[for="${el.id}"]`))
        .map((el) => el.id || el.outerHTML)""")
    assert unlabeled == []
    for el_id in ("tether_density_kg_per_m", "wind_speed_mps", "wind_dir_rad", "turbulence",
                  "roll_amp_rad", "pitch_amp_rad", "roll_freq_radps", "pitch_phase_rad",
                  "yaw_setpoint_rad", "alt_target_m", "alt_climb_time_s", "noise_deg",
                  "forgetting", "adaptive", "plant", "estimator", "model_structure",
                  "twin_control", "twin_estimator", "dither_amp_rad", "omega_max_radps",
                  "speed", "preset", "seed", "btn-start",
                  "btn-pause", "btn-step", "btn-reset", "download-csv", "status", "error-banner",
                  "access", "view3d", "view3d-fallback"):
        assert dash.page.locator(f"#{el_id}").count() == 1, f"#{el_id} missing"
    assert dash.page.get_attribute("#download-csv", "href") == "/api/telemetry.csv"
    # /viser/, with ?fixedDpr= under software WebGL (static/view3d.js)
    assert dash.page.get_attribute("#view3d", "src").split("?")[0] == "/viser/"
    assert dash.page.get_attribute("#view3d", "title") == "3D view"


def test_charts_receive_data(dash: Dashboard) -> None:
    wait_for(lambda: (c := dash.point_counts()) and all(c[i] > 0 for i in CHART_IDS)
             and c, 10, "every chart to get points")
    # The moving charts are checked on a page without the embedded 3D view: software WebGL
    # compositing (no GPU here) starves the page's redraw passes, which is measured by
    # scripts/redraw_bench.py, not asserted here.
    context = dash.page.context.browser.new_context(viewport={"width": 1440, "height": 900})
    try:
        page = context.new_page()
        block_external(context, dash.blocked)
        page.goto(dash.base + "/?view3d=0")
        page.wait_for_function("() => window.tetherlab && window.tetherlab.connected",
                               timeout=15000)
        plotted = "window.tetherlab.plottedT()"
        wait_for(lambda: (c := page.evaluate("window.tetherlab.pointCounts()"))
                 and all(c.get(i, 0) > 0 for i in CHART_IDS), 15, "charts drawn")
        first = page.evaluate(plotted)
        time.sleep(2.0)
        later = page.evaluate(plotted)
        on_screen = """(id) => { const r = document.getElementById(id).getBoundingClientRect();
                                 return r.bottom > 0 && r.top < window.innerHeight; }"""
        visible = [c for c in CHART_IDS if page.evaluate(on_screen, c)]
        assert visible
        for chart_id in visible:  # the newest sample plotted moves on (the window may be full)
            assert later[chart_id] > first[chart_id], f"{chart_id} did not move: {first} -> {later}"
    finally:
        context.close()
    # Bounded: at most 1000 points per trace.
    traces = dash.js("""() => Object.fromEntries([...document.querySelectorAll('.chart')]
        .map((d) => [d.id, Math.max(...d.data.map((t) => t.y.length))]))""")
    assert max(traces.values()) <= 1000
    assert dash.js("window.tetherlab.redraws") > 5
    status = dash.page.inner_text("#status")
    assert "connected" in status and "running" in status


# (t, mass, altitude) at the instants both the mass chart's adaptive trace and the altitude chart's
# adaptive trace have plotted (the two charts may have been redrawn at different moments).
MASS_AND_ALT = """() => {
  const m = document.getElementById('chart-mass').data.find((t) => t.meta === 'mass_kg');
  const a = document.getElementById('chart-alt').data.find((t) => t.meta === 'alt');
  const alt = new Map();
  for (let i = 0; i < a.x.length; i++) alt.set(a.x[i], a.y[i]);
  const out = [];
  for (let i = 0; i < m.x.length; i++) {
    if (alt.has(m.x[i])) out.push([m.x[i], m.y[i], alt.get(m.x[i])]);
  }
  return out;
}"""


def test_density_slider_changes_param_and_plot(dash: Dashboard) -> None:
    base = dash.base
    params = rest(base, "GET", "/api/params")
    m0, old = params["mass0_kg"], params["tether_density_kg_per_m"]
    new = 0.4 if abs(old - 0.4) > 0.05 else 0.3
    # The paper preset's mass law (linear plant): m = m0 + rho * altitude. Wait for some altitude
    # so the two densities give clearly different masses.
    wait_for(lambda: dash.js("window.tetherlab.latest('alt')") > 0.5, 20, "altitude > 0.5 m")
    sent_before = dash.js("window.tetherlab.sent")
    # Move the slider as a user's drag ends (input, then change) and time until the plotted mass
    # follows the new density.
    latency_ms = dash.js("""([id, value, m0, rho]) => new Promise((resolve) => {
        const points = POINTS;
        const el = document.getElementById(id);
        const t0 = performance.now();
        el.value = String(value);
        el.dispatchEvent(new Event('input', {bubbles: true}));
        el.dispatchEvent(new Event('change', {bubbles: true}));
        const check = () => {
          const p = points();
          const last = p[p.length - 1];
          if (last && Math.abs(last[1] - (m0 + rho * Math.max(last[2], 0))) < 0.01) {
            resolve(performance.now() - t0);
          } else if (performance.now() - t0 > 5000) {
            resolve(-1);
          } else {
            requestAnimationFrame(check);
          }
        };
        requestAnimationFrame(check);
    })""".replace("POINTS", MASS_AND_ALT), ["tether_density_kg_per_m", new, m0, new])
    assert dash.js("window.tetherlab.sent") > sent_before, "no set message went out"
    wait_for(lambda: math.isclose(rest(base, "GET", "/api/params")["tether_density_kg_per_m"],
                                  new), 3, "GET /api/params to show the new density")
    assert dash.page.input_value("#tether_density_kg_per_m") == str(new)
    # The plotted response: later points follow the new density, not the old one.
    time.sleep(0.3)
    pts = wait_for(lambda: [p for p in dash.js(MASS_AND_ALT) if p[2] > 0.3], 5,
                   "mass points at altitude")
    t, mass, alt = pts[-1]
    expect_new, expect_old = m0 + new * alt, m0 + old * alt
    assert abs(mass - expect_new) < 0.02, (t, mass, alt, expect_new)
    assert abs(mass - expect_old) > 0.05, (t, mass, alt, expect_old)
    print(f"\nslider -> plotted mass: {latency_ms:.0f} ms")
    assert latency_ms > 0, "the mass chart never showed the new density"
    assert latency_ms < 2000, f"slider change took {latency_ms:.0f} ms to show in the chart"


def test_params_broadcast_moves_controls_without_echo(dash: Dashboard) -> None:
    sent_before = dash.js("window.tetherlab.sent")
    rest(dash.base, "PATCH", "/api/params", {"wind_speed_mps": 3.5, "roll_amp_rad": 0.5})
    wait_for(lambda: dash.page.input_value("#wind_speed_mps") == "3.5", 3,
             "the wind slider to follow the broadcast")
    wait_for(lambda: abs(float(dash.page.input_value("#roll_amp_rad")) - math.degrees(0.5)) < 0.1,
             3, "the roll amplitude slider (degrees) to follow the broadcast")
    assert dash.page.inner_text("output[for=wind_speed_mps]") == "3.5"
    time.sleep(0.3)
    assert dash.js("window.tetherlab.sent") == sent_before, "a broadcast was echoed back"
    assert dash.js("window.tetherlab.lastParams.wind_speed_mps") == 3.5


def test_second_page_sees_the_same_controls(dash: Dashboard) -> None:
    other = dash.page.context.new_page()
    try:
        other.goto(dash.base + "/")
        other.wait_for_function("() => window.tetherlab && window.tetherlab.lastParams", timeout=15000)
        dash.js("""() => { const el = document.getElementById('noise_deg');
            el.value = '1.25'; el.dispatchEvent(new Event('input', {bubbles: true}));
            el.dispatchEvent(new Event('change', {bubbles: true})); }""")
        wait_for(lambda: other.input_value("#noise_deg") == "1.25", 3,
                 "the other page's noise slider to follow")
        assert other.evaluate("window.tetherlab.sent") == 0, "the other page echoed the change"
        clients = wait_for(lambda: dash.js("window.tetherlab.state.clients") >= 2, 3,
                           "the client count to include both pages")
        assert clients
    finally:
        other.close()
    rest(dash.base, "PATCH", "/api/params", {"noise_deg": 0.5})


def test_refused_change_shows_error_and_reverts(dash: Dashboard) -> None:
    # The climb time is a number box (its range holds too many steps for a slider): a typed value
    # below the spec's minimum goes to the server, which refuses it naming the field.
    before = rest(dash.base, "GET", "/api/params")["alt_climb_time_s"]
    assert dash.js("document.getElementById('alt_climb_time_s').type") == "number"
    dash.js("""() => { const el = document.getElementById('alt_climb_time_s');
        el.value = '0'; el.dispatchEvent(new Event('input', {bubbles: true}));
        el.dispatchEvent(new Event('change', {bubbles: true})); }""")
    banner = dash.page.locator("#error-banner")
    banner.wait_for(state="visible", timeout=3000)
    text = dash.page.inner_text("#error-text")
    assert text.startswith("alt_climb_time_s:"), text
    assert rest(dash.base, "GET", "/api/params")["alt_climb_time_s"] == before
    wait_for(lambda: math.isclose(float(dash.page.input_value("#alt_climb_time_s")), before),
             3, "the number box to go back to the server's value")
    dash.page.click("#error-close")
    assert not banner.is_visible()


# --- controls from the spec, estimator health, notices, lessons, twin labels ----------------
SPEC_ON_PAGE = """() => [...document.querySelectorAll('#param-panels [data-param]')].map((el) => ({
    name: el.dataset.param, id: el.id, tag: el.tagName, type: el.type,
    min: el.min, max: el.max, step: el.step, title: el.title,
    options: el.tagName === 'SELECT' ? [...el.options].map((o) => o.value) : null,
    label: document.querySelector(`label[for="${el.id}"]`)?.textContent || '',
    group: el.closest('section.panel')?.dataset.group || '',
}))"""


def test_controls_match_the_spec(dash: Dashboard) -> None:
    spec = [p for p in rest(dash.base, "GET", "/api/spec") if p["ui"]]
    assert spec, "the spec marks no parameter ui"
    shown = {c["name"]: c for c in dash.js(SPEC_ON_PAGE)}
    assert list(shown) == [p["name"] for p in spec], "one control per ui parameter, in order"
    assert "wind_dir_deg" not in shown
    sliders = 0
    for p in spec:
        c = shown[p["name"]]
        assert c["id"] == p["name"], c
        assert p["label"] in c["label"], (p["name"], c["label"])
        if p["display_unit"] and p["display_unit"] != "1":
            assert p["display_unit"] in c["label"], (p["name"], c["label"])
        assert c["group"] == p["group"], (p["name"], c["group"])
        if p["help"]:
            assert c["title"] == p["help"], p["name"]
        if p["kind"] == "choice":
            assert c["tag"] == "SELECT" and c["options"] == p["choices"], (p["name"], c)
        elif p["kind"] == "boolean":
            assert c["type"] == "checkbox", (p["name"], c)
        else:
            assert c["type"] in ("range", "number"), (p["name"], c)
            sliders += c["type"] == "range"
            scale = p["display_scale"]
            assert math.isclose(float(c["min"]), p["min"] * scale, abs_tol=1e-12), (p["name"], c)
            assert math.isclose(float(c["max"]), p["max"] * scale, abs_tol=1e-12), (p["name"], c)
            assert math.isclose(float(c["step"]), p["step"]), (p["name"], c)
    assert sliders >= 10
    # Every control of the panel names its parameter; the run controls are the only others.
    unnamed = dash.js("""() => [...document.querySelectorAll('#controls input, #controls select')]
        .filter((el) => !el.dataset.param).map((el) => el.id)""")
    assert sorted(unnamed) == ["lesson-select", "preset", "replay-file", "replay-pick", "seed"], \
        unnamed


def test_angle_control_sends_radians_under_the_flat_name(dash: Dashboard) -> None:
    dash.js("""() => { const el = document.getElementById('wind_dir_rad');
        el.value = '90'; el.dispatchEvent(new Event('input', {bubbles: true}));
        el.dispatchEvent(new Event('change', {bubbles: true})); }""")
    wait_for(lambda: math.isclose(rest(dash.base, "GET", "/api/params")["wind_dir_rad"],
                                  math.pi / 2, rel_tol=1e-9), 3, "wind_dir_rad = pi/2")
    assert dash.page.inner_text("output[for=wind_dir_rad]") == "90"
    rest(dash.base, "PATCH", "/api/params", {"wind_dir_rad": 0.0})


def test_health_chart_draws(dash: Dashboard) -> None:
    wait_for(lambda: dash.point_counts().get("chart-health", 0) > 0, 10, "health chart points")
    axis = dash.js("document.getElementById('chart-health').layout.yaxis.type")
    assert axis == "log", "trace(P) is drawn on a log axis"
    fields = dash.js("document.getElementById('chart-health').data.map((t) => t.meta)")
    for ch in ("roll", "pitch", "yaw", "alt"):
        assert f"trace_P_{ch}" in fields and f"residual_{ch}" in fields, fields
    assert dash.page.locator("#chart-health .main-svg").count() > 0


def test_band_warning_appears(dash: Dashboard) -> None:
    """A 1 m tether and a x1.01 band: past 1 m the mass leaves the masses the winch allows, M*
    falls below the band, and M, following it, reaches the band's edge (17 s into the climb: at
    speed x10 under 2 s)."""
    try:
        rest(dash.base, "POST", "/api/preset", {"name": "paper", "seed": 0})
        rest(dash.base, "PATCH", "/api/params", {"M_band": 1.01, "tether_length_max_m": 1.0,
                                                 "speed": 10})
        rest(dash.base, "POST", "/api/control", {"action": "start"})
        warning = dash.page.locator("#health-warning")
        warning.wait_for(state="visible", timeout=15000)
        wait_for(lambda: "safety band" in dash.page.inner_text("#health-warning"), 10,
                 "the band warning")
        kinds = dash.js("window.tetherlab.health.map((i) => i.kind)")
        assert "band" in kinds, kinds
        # The status shows the newest frame's faults: M touches the band's edge in most frames,
        # not necessarily in the one on screen at this instant.
        wait_for(lambda: "M held by the band" in dash.page.inner_text("#status-fault"), 10,
                 "the band fault in the status line")
    finally:
        restore_paper(dash.base)
    wait_for(lambda: "safety band" not in dash.page.inner_text("#health-warning")
             or not dash.page.locator("#health-warning").is_visible(), 10,
             "the band warning to clear in the new flight")


def test_notices_are_shown(dash: Dashboard) -> None:
    try:
        rest(dash.base, "PATCH", "/api/params", {"tether_density_kg_per_m": 5.0,
                                                 "omega_max_radps": 1300.0})
        notices = dash.page.locator("#notices")
        notices.wait_for(state="visible", timeout=5000)
        assert "cannot climb" in notices.inner_text(), notices.inner_text()
    finally:
        restore_paper(dash.base)
    dash.page.locator("#notices").wait_for(state="hidden", timeout=5000)


def test_lesson_text_follows_the_preset(dash: Dashboard) -> None:
    from sim_core.scenarios import WATCH

    assert dash.page.inner_text("#lesson-name") == "paper"
    try:
        dash.page.select_option("#preset", "heavy-tether")
        wait_for(lambda: rest(dash.base, "GET", "/api/state")["preset"] == "heavy-tether", 5,
                 "the server to switch preset")
        # The page learns of the switch from the socket a moment after the server makes it.
        wait_for(lambda: dash.page.inner_text("#lesson-name") == "heavy-tether", 5,
                 "the page to show the heavy-tether lesson")
        text = dash.page.inner_text("#lesson-text")
        for line in WATCH["heavy-tether"].split("\n"):
            assert line in text, (line, text)
        assert dash.page.locator("#lesson").is_visible()
        # Another page's preset change (here REST) moves the lesson too.
        rest(dash.base, "POST", "/api/preset", {"name": "excitation"})
        wait_for(lambda: WATCH["excitation"].split("\n")[0] in
                 dash.page.inner_text("#lesson-text"), 5, "the excitation lesson")
    finally:
        restore_paper(dash.base)
    wait_for(lambda: dash.page.inner_text("#lesson-name") == "paper", 5, "the paper lesson")


def test_a_chosen_preset_holds_until_the_server_answers(base_url: str, token_browser: Any) -> None:
    """The lesson of a preset chosen on the page stays shown while the server's state messages
    still name the old one (they were sent before it switched); a switch the server never makes
    gives way to its word after a few seconds (static/main.js PRESET_WAIT_MS, 3 s)."""
    restore_paper(base_url)
    context = token_browser.new_context(viewport={"width": 1440, "height": 900})
    held: list[str] = []

    def route(ws: Any) -> None:
        server = ws.connect_to_server()

        def from_page(message: Any) -> None:
            if isinstance(message, str) and json.loads(message).get("type") == "preset":
                held.append(message)  # the server never hears of the switch
            else:
                server.send(message)

        ws.on_message(from_page)

    try:
        context.route_web_socket(lambda url: url.endswith("/ws"), route)
        page = context.new_page()
        page.goto(base_url + "/?view3d=0")
        page.wait_for_function("() => window.tetherlab && window.tetherlab.connected"
                               " && window.tetherlab.lessons", timeout=15000)
        wait_for(lambda: page.inner_text("#lesson-name") == "paper", 5, "the paper lesson")
        page.select_option("#preset", "heavy-tether")
        wait_for(lambda: held, 5, "the page to ask for the preset")
        seen_t_s = page.evaluate("window.tetherlab.state.t_s")
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            assert page.inner_text("#lesson-name") == "heavy-tether"
            time.sleep(0.1)
        # State messages (every 0.5 s while flying, naming paper) came meanwhile.
        state = page.evaluate("window.tetherlab.state")
        assert state["t_s"] > seen_t_s + 1.0, (seen_t_s, state)
        assert state["preset"] == "paper"
        wait_for(lambda: page.inner_text("#lesson-name") == "paper", 5,
                 "the server's preset once the wait is over")
        assert page.input_value("#preset") == "paper" or page.evaluate(
            "document.activeElement.id") == "preset"
    finally:
        context.close()


def test_twin_legends_say_what_it_flies(dash: Dashboard) -> None:
    legend = "document.querySelector('#chart-roll').closest('figure').querySelector('.legend')"
    wait_for(lambda: "twin (fixed gain)" in dash.js(f"{legend}.textContent"), 5,
             "the fixed-gain twin's legend")
    try:
        rest(dash.base, "PATCH", "/api/params", {"twin_control": "adaptive",
                                                 "twin_estimator": "kalman"})
        wait_for(lambda: "twin (adaptive, kalman, arx4)" in dash.js(f"{legend}.textContent"), 5,
                 "the adaptive twin's legend")
        wait_for(lambda: "twin (adaptive, kalman, arx4)" in dash.js(
            "document.getElementById('chart-roll').data.map((t) => t.name)"), 5,
            "the roll chart's twin trace to be renamed")
        assert "adaptive, kalman, arx4" in dash.page.inner_text("#h-flight")
    finally:
        restore_paper(dash.base)


def test_page_names_only_schema_fields(dash: Dashboard) -> None:
    from sim_core.telemetry import field_names

    used = dash.js("window.tetherlab.fieldsUsed()")
    assert len(used) > 50, used
    missing = sorted(set(used) - set(field_names(True)))
    assert missing == [], f"the page names fields the schema lacks: {missing}"


def test_screenshot_and_no_console_errors(dash: Dashboard) -> None:
    epoch = dash.js("window.tetherlab.epoch")
    restore_paper(dash.base)
    wait_for(lambda: dash.js("window.tetherlab.epoch") != epoch
             and dash.js("window.tetherlab.latest('t_s')") > 4, 15, "4 s of the new flight")
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / "dashboard.png"
    dash.page.screenshot(path=str(path), full_page=True)
    assert path.stat().st_size > 10_000
    assert dash.blocked == [], f"non-loopback requests: {dash.blocked}"
    assert dash.console_errors == [], dash.console_errors


def test_older_server_without_access_and_token_refusal(dash: Dashboard) -> None:
    """No ``access`` in ``hello`` (an older server): control. A ``token:`` error: banner, viewer."""
    context = dash.page.context.browser.new_context(viewport={"width": 1280, "height": 800})
    routes: list[Any] = []

    def relay(ws: Any) -> None:
        server = ws.connect_to_server()
        routes.append(ws)

        def downstream(message: str | bytes) -> None:
            msg = json.loads(message)
            if msg.get("type") == "hello":
                msg.pop("access", None)
                message = json.dumps(msg)
            ws.send(message)

        server.on_message(downstream)
        ws.on_message(server.send)

    try:
        page = context.new_page()
        page.route_web_socket("**/ws", relay)
        page.goto(dash.base + "/?view3d=0")
        page.wait_for_function("() => window.tetherlab && window.tetherlab.lastParams", timeout=15000)
        assert page.evaluate("window.tetherlab.access") is None
        assert page.inner_text("#access") == "controller"
        assert page.evaluate("document.getElementById('controls-fieldset').disabled") is False
        assert routes, "the page's websocket was not routed"
        refusal = "token: control needs the lab token"
        routes[-1].send(json.dumps({"type": "error", "error": refusal}))
        page.locator("#error-banner").wait_for(state="visible", timeout=3000)
        assert page.inner_text("#error-text") == refusal
        wait_for(lambda: page.inner_text("#access") == "viewer (read-only)", 3,
                 "the page to turn viewer after the refusal")
        assert page.evaluate("document.getElementById('controls-fieldset').disabled") is True
        assert page.locator("#view3d-fallback").inner_text().startswith("3D view off")
    finally:
        context.close()


def test_view3d_missing_shows_fallback(dash: Dashboard) -> None:
    """A server without ``/viser/`` (404): "3D view unavailable" instead of the frame."""
    context = dash.page.context.browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        page = context.new_page()
        page.route("**/viser/**", lambda route: route.fulfill(
            status=404, content_type="application/json", body='{"detail":"Not Found"}'))
        page.goto(dash.base + "/")
        page.wait_for_function("() => window.tetherlab && window.tetherlab.view3d === 'unavailable'",
                               timeout=15000)
        fallback = page.locator("#view3d-fallback")
        assert fallback.is_visible()
        assert "3D view unavailable" in fallback.inner_text()
        assert page.locator("#view3d").is_hidden()
        # The rest of the page is unaffected.
        page.wait_for_function("() => window.tetherlab.connected", timeout=15000)
        assert page.evaluate("document.getElementById('controls-fieldset').disabled") is False
    finally:
        context.close()


def test_view3d_can_be_hidden_and_shown(dash: Dashboard) -> None:
    context = dash.page.context.browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        page = context.new_page()
        page.goto(dash.base + "/")
        page.wait_for_function("() => window.tetherlab && window.tetherlab.view3d === 'ok'",
                               timeout=20000)
        page.click("#view3d-toggle")
        assert page.evaluate("window.tetherlab.view3d") == "off"
        assert page.inner_text("#view3d-toggle") == "Show"
        assert page.locator("#view3d").is_hidden()
        assert page.get_attribute("#view3d", "src") == "about:blank"
        assert page.locator("#view3d-fallback").inner_text().startswith("3D view off")
        page.reload()  # the choice is remembered
        page.wait_for_function("() => window.tetherlab && window.tetherlab.connected", timeout=15000)
        assert page.evaluate("window.tetherlab.view3d") == "off"
        page.click("#view3d-toggle")
        page.wait_for_function("() => window.tetherlab.view3d === 'ok'", timeout=20000)
        assert page.inner_text("#view3d-toggle") == "Hide"
        assert page.locator("#view3d").is_visible()
    finally:
        context.close()


# --- viewer (read-only) mode: a server started with TETHERLAB_TOKEN ---------------------------
CONTROL_SELECTOR = "#controls input, #controls select, #controls button"
ACCESS_JS = "() => window.tetherlab && window.tetherlab.connected && window.tetherlab.access"


@pytest.fixture
def token_server(secured_server: Any, reset_secured: Any) -> str:
    """The shared server started with ``TETHERLAB_TOKEN``: control needs the token."""
    return secured_server.base_url


@pytest.fixture(scope="module")
def token_browser(pw: Any) -> Iterator[Any]:
    browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
    try:
        yield browser
    finally:
        browser.close()


def open_page(browser: Any, url: str) -> tuple[Any, list[str]]:
    """A page in a context of its own (no cookie from another page), once it heard ``hello``."""
    context = browser.new_context(viewport={"width": 1440, "height": 900})
    errors: list[str] = []
    page = context.new_page()
    page.on("pageerror", lambda e: errors.append(f"pageerror: {e}"))
    page.goto(url)
    page.wait_for_function(ACCESS_JS, timeout=15000)
    return page, errors


def control_states(page: Any) -> dict[str, bool]:
    """Every control of the side panel: id -> disabled (as the browser sees it)."""
    return page.evaluate("""(sel) => Object.fromEntries([...document.querySelectorAll(sel)]
        .map((el) => [el.id || el.outerHTML, el.matches(':disabled')]))""", CONTROL_SELECTOR)


def test_viewer_without_token_is_read_only(token_server: str, token_browser: Any) -> None:
    page, errors = open_page(token_browser, token_server + "/")
    try:
        access = page.evaluate("window.tetherlab.access")
        assert access == {"control": False, "token_required": True}, access
        assert page.inner_text("#access") == "viewer (read-only)"
        assert "viewer" in page.inner_text("#status")
        assert page.evaluate("document.getElementById('controls-fieldset').disabled") is True
        states = control_states(page)
        assert len(states) >= 20, states
        enabled = [k for k, disabled in states.items() if not disabled]
        assert enabled == [], f"controls a viewer can use: {enabled}"
        for btn in ("btn-start", "btn-pause", "btn-step", "btn-reset"):
            assert page.evaluate(f"document.getElementById('{btn}').disabled") is True, btn
        # Even a change forced on a control (events dispatched by script) sends nothing.
        before = rest(token_server, "GET", "/api/params")["noise_deg"]
        page.evaluate("""() => { const el = document.getElementById('noise_deg');
            el.value = '2.5'; el.dispatchEvent(new Event('input', {bubbles: true}));
            el.dispatchEvent(new Event('change', {bubbles: true}));
            document.getElementById('btn-pause').click(); }""")
        time.sleep(0.5)
        assert page.evaluate("window.tetherlab.sent") == 0
        assert rest(token_server, "GET", "/api/params")["noise_deg"] == before
        assert rest(token_server, "GET", "/api/state")["running"] is True
        # Reading stays open: the charts still get the flight.
        wait_for(lambda: page.evaluate("window.tetherlab.frameMessages") > 3, 10, "frames")
        assert errors == [], errors
    finally:
        page.context.close()


def test_token_in_address_gives_control(token_server: str, secured_server: Any,
                                        token_browser: Any) -> None:
    page, errors = open_page(token_browser, f"{token_server}/?token={secured_server.token}")
    try:
        assert page.evaluate("window.tetherlab.access") == {"control": True,
                                                            "token_required": True}
        assert page.inner_text("#access") == "controller"
        assert page.evaluate("document.getElementById('controls-fieldset').disabled") is False
        disabled = [k for k, d in control_states(page).items() if d]
        # Only one of start/pause is disabled at a time (the flight runs: start).
        assert disabled == ["btn-start"], disabled
        page.evaluate("""() => { const el = document.getElementById('noise_deg');
            el.value = '1.5'; el.dispatchEvent(new Event('input', {bubbles: true}));
            el.dispatchEvent(new Event('change', {bubbles: true})); }""")
        wait_for(lambda: math.isclose(rest(token_server, "GET", "/api/params")["noise_deg"], 1.5),
                 3, "the server to take the change")
        assert page.evaluate("window.tetherlab.sent") >= 1
        assert errors == [], errors
    finally:
        page.context.close()


def test_wrong_token_is_a_viewer(token_server: str, token_browser: Any) -> None:
    page, _errors = open_page(token_browser, f"{token_server}/?token=wrong")
    try:
        assert page.evaluate("window.tetherlab.access.control") is False
        assert page.inner_text("#access") == "viewer (read-only)"
        assert page.evaluate("document.getElementById('controls-fieldset').disabled") is True
        # A refusal the server sends (e.g. about the wrong token) is shown in the banner.
        token_errors = [e for e in page.evaluate("window.tetherlab.errors")
                        if e.startswith("token")]
        if token_errors:
            assert page.locator("#error-banner").is_visible()
            assert page.inner_text("#error-text") == token_errors[-1]
    finally:
        page.context.close()
