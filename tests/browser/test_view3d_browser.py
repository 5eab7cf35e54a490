"""The 3D view embedded in the dashboard, rendered for real (WebGL through SwiftShader).

Opens the dashboard from the ``live_server`` fixture in Debian's chromium with SwiftShader's
WebGL, waits for viser's canvas inside the ``#view3d`` iframe to render, and

* reads the 3D view's websocket both ways: the camera the browser reports (after applying the
  server's camera moves) looks at the quad, which is in the middle of its view with the tether's
  anchor inside it, and the "Camera follows quad" box stays ticked (the browser's own reports of
  the poses it was given do not count as the user moving the camera);
* with following switched off, takes two screenshots of the iframe about a second apart
  (``test-artifacts/view3d_1.png`` and ``view3d_2.png``). The paper flight rolls as sin(2t), so
  the two must differ, and only where the quad-rotor (its tether, trail and reference ghost) is
  drawn: a small region of the picture, not all of it.

Under SwiftShader the page fixes the view's pixel ratio (``?fixedDpr=``) and says so to the server
(no shadows). No request may leave the loopback interface. The lab's panel starts minimised and
holds the lab's texts from the start (never viser's default panel); paused, a time chosen on the
timeline is the time of the frame the 3D view shows. The embedded view is saved as
``/work/screens/view3d-embedded.png``.

On the nonlinear plant with the cable in wind, the tether the browser is sent is a polyline of the
cable's segments, its nodes on the ground above the grid, in several tension colours, with the
legend in the panel (``/work/screens/cable-embedded.png``).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest
from browser_support import (
    ARTIFACTS,
    CHROMIUM,
    WEBGL_ARGS,
    block_external,
    decode_png,
    wait_for,
)

# The protocol-level viser client of the app tests decodes the server's frames.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "app"))
from viser_client import decode_frame

pytestmark = pytest.mark.browser

#: A pixel "changed" when one of its channels moved by more than this (0-255).
PIXEL_THRESHOLD = 24
#: At least this many changed pixels between the two screenshots.
MIN_CHANGED_PIXELS = 40
#: The changed pixels' bounding box covers less than this share of the picture.
MAX_CHANGED_BBOX_SHARE = 0.6
#: SwiftShader is slow: the viser client's first frame can take a while.
RENDER_TIMEOUT_MS = 90_000

#: viser's scene canvas (the largest canvas on its page): [left, top, right, bottom] in CSS pixels
#: of the frame and its drawing-buffer size, or null while there is none with a non-zero size.
CANVAS_JS = """() => {
  let best = null;
  for (const c of document.querySelectorAll('canvas')) {
    const r = c.getBoundingClientRect();
    if (!(c.width > 0 && c.height > 0 && r.width > 0 && r.height > 0)) continue;
    if (!best || r.width * r.height > best.area) {
      best = {area: r.width * r.height, rect: [r.left, r.top, r.right, r.bottom],
              buffer: [c.width, c.height]};
    }
  }
  return best;
}"""


#: The text of the 3D view's page (the panel's, once it is open).
PANEL_TEXT_JS = "() => document.body.textContent"

#: The lab's panel starts minimised: open it (its content mounts then); what it was before.
EXPAND_JS = """() => {
  const button = document.querySelector('[data-dock-minimize]');
  if (!button) return null;
  const was = button.getAttribute('aria-expanded');
  if (was === 'false') button.click();
  return was;
}"""

#: The 3D panel's "Camera follows quad" checkbox: "on", "off", or null while it is not there
#: (the panel opened first).
FOLLOW_JS = """() => {
  document.querySelector('[data-dock-minimize][aria-expanded="false"]')?.click();
  const box = [...document.querySelectorAll('input[type=checkbox]')].find((el) =>
    (el.closest('label, .mantine-Checkbox-root, div')?.textContent || '').includes(
      'Camera follows quad') || (el.id && document.querySelector(`label[for="${el.id}"]`)
      ?.textContent.includes('Camera follows quad')));
  return box ? (box.checked ? 'on' : 'off') : null;
}"""
UNFOLLOW_JS = FOLLOW_JS.replace("return box ?", "if (box && box.checked) box.click(); return box ?")
REFOLLOW_JS = FOLLOW_JS.replace("return box ?", "if (box && !box.checked) box.click(); return box ?")


class Wire:
    """What went over the 3D view's websocket: the browser's camera reports, the quad's poses."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.cameras: list[dict[str, Any]] = []  # ViewerCameraMessage, newest last
        self.quad: list[tuple[float, ...]] = []  # /quad positions, newest last
        self.shadows: list[bool] = []  # what EnableLightsMessages said of shadows
        self.tether: dict[str, np.ndarray] = {}  # the /tether line's newest points and colours

    def attach(self, ws: Any) -> None:
        if "/viser" not in ws.url:
            return
        ws.on("framesent", self._sent)
        ws.on("framereceived", self._received)

    def _sent(self, payload: Any) -> None:
        if isinstance(payload, (bytes, bytearray)):
            with self.lock:
                m = msgspec.msgpack.decode(payload)
                if isinstance(m, dict) and m.get("type") == "ViewerCameraMessage":
                    self.cameras.append(m)

    def _received(self, payload: Any) -> None:
        if isinstance(payload, (bytes, bytearray)):
            messages = decode_frame(bytes(payload))
            poses = [tuple(m["position"]) for m in messages
                     if m.get("type") == "SetPositionMessage" and m.get("name") == "/quad"]
            tether = {k: np.asarray(v) for m in messages if m.get("name") == "/tether"
                      for k, v in (m.get("updates") or m.get("props") or {}).items()
                      if k in ("points", "colors")}
            with self.lock:
                self.quad += poses
                self.tether.update(tether)
                self.shadows += [m["cast_shadow"] for m in messages
                                 if m.get("type") == "EnableLightsMessage"]


class Scene:
    """The open page, its 3D frame and what was seen on the way."""

    def __init__(self, page: Any, frame: Any, blocked: list[str], errors: list[str],
                 wire: Wire) -> None:
        self.page = page
        self.frame = frame
        self.blocked = blocked
        self.errors = errors
        self.wire = wire

    def canvas(self) -> dict[str, Any] | None:
        return self.frame.evaluate(CANVAS_JS)

    def wait_canvas_settled(self, steady_s: float = 3.0, timeout_s: float = 60.0) -> dict:
        """Wait until the canvas keeps its drawing-buffer size for ``steady_s``.

        The viser client lowers its resolution while it renders slowly (SwiftShader), a step
        every ~2.5 s down to 3/4 of the device pixel ratio; a resolution change between the two
        screenshots would change every pixel.
        """
        deadline = time.monotonic() + timeout_s
        last, since = None, time.monotonic()
        while True:
            c = self.canvas()
            size = c and c["buffer"]
            if size != last:
                last, since = size, time.monotonic()
            elif size and time.monotonic() - since >= steady_s:
                return c
            if time.monotonic() > deadline:
                pytest.fail(f"the 3D canvas never settled (last size {last})")
            time.sleep(0.25)

    def shot(self, name: str) -> np.ndarray:
        ARTIFACTS.mkdir(exist_ok=True)
        png = self.page.locator("#view3d").screenshot(path=str(ARTIFACTS / name),
                                                      animations="allow", timeout=60_000)
        return decode_png(png)


@pytest.fixture(scope="module")
def scene(live_server: str, reset_paper: Callable[[], Any], pw: Any) -> Iterator[Scene]:
    browser = pw.chromium.launch(executable_path=CHROMIUM, args=WEBGL_ARGS)
    try:
        context = browser.new_context(viewport={"width": 1440, "height": 900})
        blocked: list[str] = []
        errors: list[str] = []
        block_external(context, blocked)
        page = context.new_page()
        wire = Wire()
        page.on("websocket", wire.attach)
        page.on("console", lambda m: errors.append(f"console: {m.text}")
                if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(f"pageerror: {e}"))
        page.goto(live_server + "/")
        page.wait_for_function("() => window.tetherlab && window.tetherlab.connected",
                               timeout=15_000)
        # /viser/ missing (404) shows the fallback: say so instead of waiting for a canvas.
        state = wait_for(lambda: page.evaluate(
            "() => window.tetherlab.view3d !== 'loading' && window.tetherlab.view3d"),
            30, "the 3D view to load or be found unavailable", 0.2)
        if state != "ok":
            reason = page.inner_text("#view3d-fallback")
            pytest.fail(f"3D view {state}: {reason!r} (is /viser/ served?)")
        frame = page.locator("#view3d").element_handle().content_frame()
        assert frame is not None, "the #view3d iframe has no frame"
        frame.wait_for_function(CANVAS_JS, timeout=RENDER_TIMEOUT_MS, polling=250)
        yield Scene(page, frame, blocked, errors, wire)
    finally:
        browser.close()


@pytest.fixture(scope="module")
def reset_paper(live_server: str) -> Callable[[], Any]:
    """The paper preset, x1, running (the module-scoped twin of ``reset_live``)."""
    import json
    import urllib.request

    def call(method: str, path: str, body: dict[str, Any]) -> Any:
        req = urllib.request.Request(live_server + path, data=json.dumps(body).encode(),
                                     method=method, headers={"Content-Type": "application/json"})
        with urllib.request.urlopen(req, timeout=10) as resp:
            return json.loads(resp.read())

    def reset() -> Any:
        call("PATCH", "/api/params", {"speed": 1})
        call("POST", "/api/preset", {"name": "paper", "seed": 0})
        return call("POST", "/api/control", {"action": "start"})

    reset()
    return reset


def changed_mask(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    assert a.shape == b.shape, f"screenshots of different sizes: {a.shape} vs {b.shape}"
    return np.abs(a - b).max(axis=2) > PIXEL_THRESHOLD


def bbox_share(mask: np.ndarray) -> tuple[float, tuple[int, int, int, int]]:
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    top, bottom, left, right = int(rows[0]), int(rows[-1]), int(cols[0]), int(cols[-1])
    area = (bottom - top + 1) * (right - left + 1)
    return area / mask.size, (left, top, right, bottom)


def sees(camera: dict[str, Any], point: Any, margin: float) -> bool:
    """Whether ``point`` is inside ``margin`` of the reported camera's view frustum."""
    position, look_at = np.array(camera["position"]), np.array(camera["look_at"])
    forward = (look_at - position) / np.linalg.norm(look_at - position)
    right = np.cross(forward, camera["up_direction"])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = np.asarray(point, dtype=float) - position
    depth = rel @ forward
    tan_v = math.tan(camera["fov"] / 2) * margin
    tan_h = tan_v * camera["image_width"] / camera["image_height"]
    return depth > 0 and abs(rel @ up) <= depth * tan_v and abs(rel @ right) <= depth * tan_h


def test_view3d_panel_starts_minimised_and_is_the_labs(scene: Scene) -> None:
    # Before anything opens it: viser's tab of the lab's panel, folded away.
    assert wait_for(lambda: scene.frame.evaluate(
        "() => document.querySelector('[data-dock-minimize]')?.getAttribute('aria-expanded')"),
        30, "the panel's fold control", 0.25) == "false"
    assert "tetherlab" in scene.frame.evaluate(
        "() => document.querySelector('[data-dock-tab]')?.textContent")
    assert scene.frame.evaluate(EXPAND_JS) == "false"
    text = wait_for(lambda: (t := scene.frame.evaluate(PANEL_TEXT_JS)) and "Run:" in t and t, 30,
                    "the lab's panel", 0.25)
    # the lab's texts, never viser's own default panel (in the page, folded away)
    assert "Frame:" in text
    wait_for(lambda: scene.frame.get_by_text("Run:", exact=False).first.is_visible(), 30,
             "the lab's texts shown", 0.25)
    for label in ("Orbit Origin Tool", "Dev Settings"):
        assert not scene.frame.get_by_text(label, exact=True).first.is_visible(), label


def test_view3d_camera_follows_the_quad(scene: Scene) -> None:
    assert wait_for(lambda: scene.frame.evaluate(FOLLOW_JS), 30, "the follow toggle", 0.25) == "on"
    # SwiftShader: the pixel ratio is fixed, and the server was told to leave shadows out.
    assert "fixedDpr=0.5" in scene.frame.url
    with scene.wire.lock:
        assert scene.wire.shadows == [False], scene.wire.shadows

    def aimed() -> tuple[dict[str, Any], np.ndarray] | None:
        """The browser's newest camera, if it looks at a point on the quad's recent path."""
        scene.page.wait_for_timeout(200)  # Playwright delivers websocket events while it waits
        with scene.wire.lock:
            if not scene.wire.cameras or len(scene.wire.quad) < 2:
                return None
            camera, path = scene.wire.cameras[-1], np.array(scene.wire.quad[-100:])
        look_at = np.array(camera["look_at"])
        a, ab = path[:-1], np.diff(path, axis=0)
        s = np.clip(((look_at - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0, 1)
        nearest = a + s[:, None] * ab
        i = int(np.linalg.norm(nearest - look_at, axis=1).argmin())
        if np.linalg.norm(nearest[i] - look_at) < 0.05 and path[-1][2] > 2.0:
            return camera, nearest[i], path[-1]
        return None

    camera, aimed_at, newest = wait_for(aimed, 60, "the browser's camera to look at the quad", 0.25)
    assert sees(camera, aimed_at, margin=0.05), (camera, aimed_at)  # the quad in the middle
    assert sees(camera, newest, margin=1.0), (camera, newest)  # and since, still in view
    assert sees(camera, (0.0, 0.0, 0.0), margin=1.0), camera  # with the anchor and the tether
    scene.page.wait_for_timeout(1000)
    assert scene.frame.evaluate(FOLLOW_JS) == "on"  # its own reports did not free the camera


def test_view3d_renders_and_moves(scene: Scene) -> None:
    page = scene.page
    frame_box = page.locator("#view3d").bounding_box()
    assert frame_box and frame_box["width"] >= 300 and frame_box["height"] >= 240, frame_box
    # A fixed camera shows that only the quad moves: the follow toggle off.
    wait_for(lambda: scene.frame.evaluate(FOLLOW_JS), 30, "the follow toggle", 0.25)
    assert scene.frame.evaluate(UNFOLLOW_JS) == "off"
    time.sleep(1.5)  # the last camera move lands
    for _attempt in range(3):
        before = scene.wait_canvas_settled()
        first = scene.shot("view3d_1.png")
        time.sleep(1.0)
        second = scene.shot("view3d_2.png")
        canvas = scene.canvas()
        if canvas and canvas["buffer"] == before["buffer"]:
            break
        # The client changed its resolution meanwhile: once more.
    else:
        pytest.fail("the 3D canvas kept changing its resolution")
    # The scene is drawn: the canvas has been painted with more than one colour.
    assert first.reshape(-1, 3).std(axis=0).max() > 5, "the 3D view is a flat colour"

    mask = changed_mask(first, second)
    changed = int(mask.sum())
    print(f"\n3D view: {changed} of {mask.size} pixels changed in ~1 s")
    assert changed >= MIN_CHANGED_PIXELS, (
        f"the 3D view did not move between the screenshots ({changed} pixels changed)")
    share, box = bbox_share(mask)
    print(f"changed region {box} covers {100 * share:.1f} % of the view")
    assert share < MAX_CHANGED_BBOX_SHARE, (
        f"the changes cover {100 * share:.0f} % of the view {box}: not just the quad-rotor")
    # And what moved is inside the scene's canvas, not the page or panel around it.
    c_left, c_top, c_right, c_bottom = canvas["rect"]
    left, top, right, bottom = box
    scale = first.shape[1] / frame_box["width"]  # screenshot pixels per CSS pixel
    assert c_left * scale - 2 <= left and right <= c_right * scale + 2, (box, canvas)
    assert c_top * scale - 2 <= top and bottom <= c_bottom * scale + 2, (box, canvas)


def test_view3d_needs_nothing_external(scene: Scene) -> None:
    assert scene.blocked == [], f"the page asked for non-loopback URLs: {scene.blocked}"
    state = scene.page.evaluate("window.tetherlab.view3d")
    assert state == "ok"
    assert scene.page.locator("#view3d-fallback").is_hidden()
    assert scene.page.get_attribute("#view3d", "title") == "3D view"


def _call(base: str, method: str, path: str, body: dict[str, Any]) -> Any:
    import json
    import urllib.request

    req = urllib.request.Request(base + path, data=json.dumps(body).encode(), method=method,
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as resp:
        return json.loads(resp.read())


def test_view3d_panel_is_the_labs_and_shows_the_timelines_time(scene: Scene, live_server: str,
                                                               reset_paper: Callable[[], Any]
                                                               ) -> None:
    frame = scene.frame
    frame.evaluate(EXPAND_JS)
    wait_for(lambda: "Frame:" in frame.evaluate(PANEL_TEXT_JS), 30, "the lab's panel", 0.25)
    scene.page.wait_for_timeout(2000)  # flying: a few seconds of history to scrub
    _call(live_server, "POST", "/api/control", {"action": "pause"})
    cursor = _call(live_server, "POST", "/api/timeline", {"t_s": 1.0})
    chosen = cursor.get("cursor_t_s", 1.0)
    wait_for(lambda: f"t = {chosen:.2f} s" in frame.evaluate(PANEL_TEXT_JS), 20,
             f"the 3D view's frame at t = {chosen:.2f} s", 0.25)
    SCREENS = Path("/work/screens")
    SCREENS.mkdir(exist_ok=True)
    scene.page.locator("#view3d-panel, .view3d-panel").first.screenshot(
        path=str(SCREENS / "view3d-embedded.png"), timeout=60_000)
    reset_paper()


def test_view3d_draws_the_cable_by_its_nodes(scene: Scene, live_server: str,
                                            reset_paper: Callable[[], Any]) -> None:
    _call(live_server, "POST", "/api/preset", {"name": "nonlinear-climb", "seed": 0})
    params = _call(live_server, "PATCH", "/api/params", {
        "tether_model": "cable", "wind_speed_mps": 8.0, "turbulence": "moderate", "speed": 2})
    nodes = int(params["tether_nodes"])
    _call(live_server, "POST", "/api/control", {"action": "start"})
    try:
        def cable() -> tuple[np.ndarray, np.ndarray] | None:
            scene.page.wait_for_timeout(200)  # Playwright delivers websocket events meanwhile
            with scene.wire.lock:
                points, colors = scene.wire.tether.get("points"), scene.wire.tether.get("colors")
            if points is None or colors is None:
                return None
            segments = points.reshape(-1, 2, 3)[:nodes]
            long = np.linalg.norm(segments[:, 1] - segments[:, 0], axis=1) > 1e-3
            up = segments[-1, 1, 2] > 1.0  # the quad has climbed: the cable hangs from it
            shades = {tuple(c) for c in colors.reshape(-1, 2, 3)[:nodes, 0]}
            return (segments, colors) if long.sum() >= nodes - 1 and up and len(shades) >= 3 \
                else None

        segments, _ = wait_for(cable, 120, "a cable of several segments and colours", 0.25)
        assert np.allclose(segments[1:, 0], segments[:-1, 1])  # one polyline, anchor first
        assert np.allclose(segments[0, 0], (0.0, 0.0, 0.0), atol=1e-6)
        assert np.all(segments[:, 1, 2] > 0.0)  # no node under (or in) the ground grid
        scene.frame.evaluate(EXPAND_JS)
        wait_for(lambda: "Tether tension" in scene.frame.evaluate(PANEL_TEXT_JS), 30,
                 "the tension legend in the panel", 0.25)
        assert scene.frame.evaluate(REFOLLOW_JS) == "on"  # the quad back in the middle
        screens = Path("/work/screens")
        screens.mkdir(exist_ok=True)
        scene.page.wait_for_timeout(3000)
        scene.page.locator("#view3d").screenshot(path=str(screens / "cable-embedded.png"),
                                                 timeout=60_000)
    finally:
        reset_paper()
