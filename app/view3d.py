"""The viser 3D view of the tethered quad-rotor: a scene built once, then only its properties moved.

:class:`View3D` owns one :class:`viser.ViserServer` bound to an internal loopback port. The public
FastAPI app reaches it through :mod:`app.viser_proxy` (page under ``/viser/``, websocket relayed).

Threads
-------
* ``update``, ``apply_params``, ``apply_state`` and ``refresh_access`` are meant to be called from
  the server's asyncio loop (one thread); they only set viser handle properties, which viser queues
  thread-safely to its own event-loop thread.
* GUI callbacks run on viser's thread pool. They never touch the simulation: they only call
  ``submit_params`` / ``submit_control`` (the lead's thread-safe entry points).
* Camera reports run on viser's event loop (an async callback); they and the camera moves made
  in ``update`` share the view's lock.

Camera
------
Each client's camera follows the quad by default ("Camera follows quad" in its panel): at most
:data:`app.view_camera.FOLLOW_PERIOD_S` apart it looks at the quad from a fixed direction, at the
distance that keeps the tether's anchor in view (:mod:`app.view_camera`). Moving the camera in the
browser (orbit, zoom, pan) frees it and unticks the box; ticking it again follows from where the
user left the camera. A new flight is known by its epoch (``update(frame, epoch)``, or the
``epoch`` of ``apply_state``), never by time going backwards: it starts a new trail at once.

Control panel and access
------------------------
The panel starts minimised (the embedded view is small). Its texts (run state, the drawn frame's
time, the lesson, health warnings) are the server's, built before any client connects, so the
panel is never empty and viser never shows its own default panel in its place. The controls are
built per client (``client.gui``) when viser registers the client, i.e. after its first camera
message, so each client gets its own ``disabled`` state. Numbers show to their declared step.
Viser tells a callback which client moved a control (``GuiEvent.client`` / ``client_id``);
programmatic assignments (our own ``apply_params``) arrive with ``client=None`` and are never
submitted, which is what breaks the feedback loop. A change is submitted only if

1. ``can_control()`` (global, e.g. "the lab is read-only") is true, and
2. ``client_can_control(ViewerClient)`` is true; without that hook the proxy's verdict is used: the
   proxy puts ``x-tetherlab-control: 1|0`` on the upstream handshake, and a connection without the
   header (a direct connection to the internal loopback port) is allowed.

A refused change is not submitted and the client's control snaps back to the last applied value.
Refused clients see their controls disabled. The proxy also drops control messages of read-only
connections before they reach viser (defence in depth, see :mod:`app.viser_proxy`).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import viser

from app.view_camera import (
    FOLLOW_PERIOD_S,
    UP_WORLD,
    ChaseCamera,
    chase_direction,
    drawn_scale,
    low_pass_gain,
)
from app.viser_proxy import CONTROL_HEADER, RENDER_HEADER
from sim_core import scenarios
from sim_core.params import CHANNELS, SPEC, ParamSpec, QuadParams, SimConfig, flat_params
from sim_core.rotations import R_world_body, quat_wxyz_zup
from sim_core.telemetry import TWIN_PREFIX

logger = logging.getLogger(__name__)

VISUAL_SCALE = 3.0
"""The airframe is drawn this many times its real size (0.25 m arms are invisible at 20 m)."""
ARM_LENGTH_M = QuadParams().arm_length_m * VISUAL_SCALE
ROTOR_RADIUS_M = 0.27
ROTOR_HEIGHT_M = 0.02
ROTOR_Z_M = 0.06
QUAD_RADIUS_M = math.hypot(ARM_LENGTH_M + ROTOR_RADIUS_M, ROTOR_Z_M + ROTOR_HEIGHT_M / 2)
"""Bounding sphere of the drawn airframe about its centre (the rotors' rims are farthest)."""
TRAIL_POINTS = 500
TRAIL_DT_S = 0.1
"""One trail point every 0.1 s of simulated time: 500 points show the last 50 s of path."""
FRAME_LABEL_PERIOD_S = 0.2
"""While the lab runs, the panel's frame time changes at most this often (wall-clock seconds)."""
FOLLOW_LABEL = "Camera follows quad"
FOLLOW_DEFAULT = True
"""Each client's camera follows the quad (see :mod:`app.view_camera`) until the user moves the
camera or unticks the box."""
# Close enough that the quad reads at dashboard size; the paper flight swings over +-10 m in x, so
# the view still holds most of it. Followed, the camera keeps this direction to start with (the
# browser's first camera reports are start-up defaults, not a choice).
INITIAL_CAMERA_M = (11.0, -11.0, 8.0)
INITIAL_LOOK_AT_M = (0.0, 0.0, 3.0)
TETHER_SEGMENTS_MAX = int(SPEC["tether_nodes"].hi)
"""The drawn tether holds this many segments, the cable's most: a tether of fewer has the rest
collapsed onto its last point, so its scene node is built once and only its points move."""
GROUND_LIFT_M = 0.01
"""A tether node lying on the ground (z = 0) is drawn this high, or the ground grid would hide it;
1 cm is above the depth buffer's resolution at the camera's distances and invisible at the scene's
scale."""
TENSION_STOPS: tuple[tuple[float, tuple[int, int, int]], ...] = (
    (0.0, (120, 140, 170)), (0.1, (235, 205, 50)), (0.55, (245, 130, 30)), (1.0, (245, 35, 30)))
"""Tension colour scale, (share of the scale's top, sRGB): grey-blue slack; taut from yellow
through orange to red at the top (a straight blend of grey-blue and amber passes through a muddy
olive that reads as neither).

The top follows the highest tension at the quad (:class:`TensionScale`), not along the cable: a
snap load along the cable, far above what the quad feels, shows red and leaves the scale
readable."""
TENSION_UNKNOWN_COLOR = (128, 128, 128)
TENSION_TOP_MIN_N = 5.0
"""The tension scale's top is at least this (a calm, low tether would otherwise span a tiny
scale, every segment red)."""
NICE_STEPS = (1.0, 1.5, 2.0, 3.0, 5.0, 7.5, 10.0)
"""The tension scale's top is one of these times a power of ten (the legend reads "0-30 N"); the
highest tension at the quad is then at least 3/5 of it."""
TENSION_WINDOW_S = 20.0
"""The scale's top holds the highest tension at the quad in the frames drawn over this many
wall-clock seconds: a transient (the cable's first pull at take-off, a snap) widens it at once,
and this long after, the scale narrows back to the steady tension."""
TENSION_NARROW_SHARE = 0.9
"""The scale narrows only when the window's highest tension is below this share of the narrower
top (no flicker between two tops while the tension hovers at the boundary)."""
WIND_ARROW_M_PER_MPS = 0.25
WIND_ARROW_OFFSET_M = (0.0, 0.0, 1.2)
"""The wind arrow starts this far from the quad (world frame) so it does not hide the airframe."""

# Rotor i in the body frame. The simulation's body frame is FRD with rotor 1 front (+x), 2 right,
# 3 rear, 4 left; quat_wxyz_zup gives the attitude of the FLU body (y and z flipped), so "right" is
# -y here and "left" +y.
ROTOR_DIRS_FLU: dict[int, tuple[float, float]] = {1: (1.0, 0.0), 2: (0.0, -1.0), 3: (-1.0, 0.0),
                                                  4: (0.0, 1.0)}

ATTACH_FIELDS = ("tether_attach_x_m", "tether_attach_y_m", "tether_attach_z_m")
"""The parameters of the tether's attachment point, body frame FRD, m (the cable's end is pinned
to it on the drawn quad)."""

TetherShape = tuple[Any, Any]
"""One tether as :meth:`sim_core.Simulation.tether_nodes` gives it: points (k, 3), m, world frame,
anchor first, and tensions (k - 1,), N."""
TetherShapes = tuple[TetherShape | None, ...] | None
"""The flight's and the twin's tether shapes, ``(flight, twin)``; None: both straight."""

NODE_NAMES: tuple[str, ...] = (
    "/ground", "/anchor", "/quad", "/quad/body", *(f"/quad/arm_{i}" for i in range(1, 5)),
    *(f"/quad/rotor_{i}" for i in range(1, 5)), "/quad/axes", "/tether", "/wind", "/trail",
    "/ghost", "/twin", "/twin_tether",
)

ControlKind = Literal["slider", "number", "dropdown", "checkbox"]

#: A number whose range holds more steps than this gets a number box instead of a slider (the
#: dashboard's rule too, see static/controls.js).
MAX_SLIDER_STEPS = 2000


@dataclass(frozen=True)
class Control:
    """One parameter's GUI input, derived from its :class:`sim_core.params.ParamSpec`.

    ``name`` is the flat parameter it submits, in SI units; the input shows ``value * scale`` in
    ``unit`` (degrees for radians) rounded to ``step``, and ``lo``, ``hi`` and ``step`` are in
    those display units (``lo`` and ``hi`` rounded outward to the step; a value from the input
    is clamped to ``si_lo`` and ``si_hi``, the declared range in SI units).
    """

    name: str
    kind: ControlKind
    label: str
    hint: str
    group: str = ""
    lo: float = 0.0
    hi: float = 1.0
    step: float = 0.01
    options: tuple[str, ...] = ()
    scale: float = 1.0
    unit: str = ""
    si_lo: float = -math.inf
    si_hi: float = math.inf

    def to_display(self, value: Any) -> float:
        """``value`` (SI) as the input shows it: scaled, to the declared step (57.3, not
        57.2957795)."""
        return to_step(float(value) * self.scale, self.step)

    def from_display(self, value: Any) -> float:
        """The SI value of what the input shows. A value within one step of the declared range
        is brought inside it (the range's ends rounded to the step may sit a fraction of a step
        beyond it); one further out is passed on as it is, for the validator to refuse."""
        si = float(value) / self.scale
        slack = self.step / self.scale
        if self.si_lo - slack <= si <= self.si_hi + slack:
            return min(max(si, self.si_lo), self.si_hi)
        return si


def step_decimals(step: float) -> int:
    """Decimals that show every multiple of ``step`` exactly (0.1: 1; 0.05: 2; 10: 0)."""
    if not (math.isfinite(step) and step > 0):
        return 6
    for decimals in range(10):
        if abs(round(step, decimals) - step) <= 1e-9 * step:
            return decimals
    return 10


def to_step(value: float, step: float, how: Callable[[float], float] = round) -> float:
    """``value`` on the grid of ``step`` (``how``: round, math.floor or math.ceil), without the
    float noise of the product (0.30000000000000004 is 0.3)."""
    if not (math.isfinite(value) and math.isfinite(step) and step > 0):
        return value
    steps = value / step
    if how is math.floor:
        steps += 1e-9  # 2.9999999999 steps are 3, not 2
    elif how is math.ceil:
        steps -= 1e-9
    return round(how(steps) * step, step_decimals(step))


def control_from_spec(spec: ParamSpec) -> Control:
    """The GUI input of one spec entry: slider, number box, dropdown or checkbox."""
    unit = spec.display_unit if spec.display_unit not in ("", "1") else ""
    label = f"{spec.label} ({unit})" if unit else spec.label
    common = {"name": spec.name, "label": label, "hint": spec.help or spec.label,
              "group": spec.group or "Other", "unit": unit}
    if spec.kind == "boolean":
        return Control(kind="checkbox", **common)
    if spec.kind == "choice":
        return Control(kind="dropdown", options=tuple(spec.choices or ()), **common)
    scale = float(spec.display_scale or 1.0)
    step = float(spec.step) if spec.step else (1.0 if spec.kind == "integer" else 0.01)
    si_lo = float(spec.lo) if spec.lo is not None else -math.inf
    si_hi = float(spec.hi) if spec.hi is not None else math.inf
    lo = to_step(si_lo * scale, step, math.floor) if math.isfinite(si_lo) else -math.inf
    hi = to_step(si_hi * scale, step, math.ceil) if math.isfinite(si_hi) else math.inf
    slider = math.isfinite(lo) and math.isfinite(hi) and (hi - lo) / step <= MAX_SLIDER_STEPS
    return Control(kind="slider" if slider else "number", lo=lo, hi=hi, step=step, scale=scale,
                   si_lo=si_lo, si_hi=si_hi, **common)


#: Every parameter the spec marks ``ui``, in the spec's order (nothing hand-written here).
CONTROLS: tuple[Control, ...] = tuple(control_from_spec(s) for s in SPEC.values() if s.ui)
CONTROL_BY_NAME: dict[str, Control] = {c.name: c for c in CONTROLS}
CONTROL_LABELS: dict[str, str] = {c.name: c.label for c in CONTROLS}
#: The folders of the panel: the spec's groups, in the order they first appear.
CONTROL_GROUPS: dict[str, tuple[Control, ...]] = {
    g: tuple(c for c in CONTROLS if c.group == g) for g in dict.fromkeys(c.group for c in CONTROLS)
}
#: The frame's health flags the panel warns about (flight and twin).
HEALTH_FIELDS: tuple[str, ...] = tuple(
    f"{prefix}{kind}_{ch}" for prefix in ("", "twin_") for kind in ("band_hit", "frozen")
    for ch in CHANNELS)
BUTTON_LABELS: dict[str, str] = {"start": "Start", "pause": "Pause", "reset": "Reset"}
"""Button label per ``submit_control({"action": ...})`` action."""


@dataclass(frozen=True)
class ViewerClient:
    """What is known about the viser client that moved a control.

    ``headers`` are the handshake headers of its connection to the internal viser server, which
    the proxy sets (``x-tetherlab-control``, ``x-forwarded-for``); empty when unknown.
    """

    client_id: int
    headers: Mapping[str, str] = field(default_factory=dict)

    @property
    def proxy_can_control(self) -> bool | None:
        """The proxy's verdict from the ``x-tetherlab-control`` header; None without a proxy."""
        value = self.headers.get(CONTROL_HEADER)
        return None if value is None else value.strip() == "1"

    @property
    def software_rendering(self) -> bool:
        """True when the client's page said its WebGL is drawn on the CPU (through the proxy)."""
        return self.headers.get(RENDER_HEADER, "").strip() == "software"


def rotor_color(omega_radps: float, omega_max_radps: float) -> tuple[int, int, int]:
    """Blue-grey when stopped, orange-red at the motor limit; grey when unknown (NaN)."""
    if not (math.isfinite(omega_radps) and omega_max_radps > 0):
        return (128, 128, 128)
    f = min(max(omega_radps / omega_max_radps, 0.0), 1.0)
    f = round(f * 32.0) / 32.0  # quantised: no update message for sub-percent changes
    (r0, g0, b0), (r1, g1, b1) = (60, 110, 170), (255, 70, 20)
    return (round(r0 + (r1 - r0) * f), round(g0 + (g1 - g0) * f), round(b0 + (b1 - b0) * f))


def tension_colors(tensions_N: Any, top_N: float) -> np.ndarray:
    """Colour of each tension on the scale from 0 (grey-blue, slack) to ``top_N`` (red).

    Parameters
    ----------
    tensions_N : array_like, shape (n,)
        Tensions, N; NaN is unknown (grey). Beyond the top they stay red.
    top_N : float
        The scale's top, N.

    Returns
    -------
    numpy.ndarray, shape (n, 3), uint8
        sRGB, quantised to 1/32 of the scale (no update message for sub-percent changes).
    """
    t = np.asarray(tensions_N, dtype=float).reshape(-1)
    with np.errstate(invalid="ignore"):
        f = np.round(np.clip(t / top_N, 0.0, 1.0) * 32.0) / 32.0
    stops = np.array([s for s, _ in TENSION_STOPS])
    rgb = np.array([c for _, c in TENSION_STOPS], dtype=float)
    out = np.stack([np.interp(f, stops, rgb[:, i]) for i in range(3)], axis=-1)
    out[~np.isfinite(t)] = TENSION_UNKNOWN_COLOR
    return np.round(out).astype(np.uint8)


def tension_scale_N(peak_N: float) -> float:
    """The top of the tension scale for a highest tension ``peak_N``, N: the smallest of
    :data:`NICE_STEPS` times a power of ten that holds it, at least :data:`TENSION_TOP_MIN_N`."""
    peak = max(peak_N, TENSION_TOP_MIN_N) if math.isfinite(peak_N) else TENSION_TOP_MIN_N
    decade = 10.0 ** math.floor(math.log10(peak))
    return next(round(k * decade, 12) for k in NICE_STEPS if k * decade >= peak * (1 - 1e-12))


class TensionScale:
    """The top of the tether's colour scale, N: the highest tension at the quad over the last
    :data:`TENSION_WINDOW_S` of wall-clock time, rounded up by :func:`tension_scale_N`.

    Parameters
    ----------
    clock : callable
        Wall-clock seconds (``time.monotonic``).
    """

    def __init__(self, clock: Callable[[], float]) -> None:
        self._clock = clock
        #: [start wall s, highest tension N] of each second of drawn frames, oldest first.
        self._peaks: deque[list[float]] = deque()
        self.top_N = tension_scale_N(0.0)

    def reset(self) -> None:
        """A new flight: forget the old one's tensions."""
        self._peaks.clear()
        self.top_N = tension_scale_N(0.0)

    def note(self, tension_N: float) -> float:
        """Note the tension at the quad in a frame drawn now (NaN: none); return the top, N."""
        now = self._clock()
        if math.isfinite(tension_N):
            if self._peaks and now - self._peaks[-1][0] < 1.0:
                self._peaks[-1][1] = max(self._peaks[-1][1], tension_N)
            else:
                self._peaks.append([now, tension_N])
        while self._peaks and now - self._peaks[0][0] > TENSION_WINDOW_S:
            self._peaks.popleft()
        peak = max((p for _, p in self._peaks), default=0.0)
        top = tension_scale_N(peak)
        if top > self.top_N or (top < self.top_N and peak <= TENSION_NARROW_SHARE * top):
            self.top_N = top
        return self.top_N


def tension_legend_html(top_N: float) -> str:
    """The panel's legend of the tether's colours: the gradient of :data:`TENSION_STOPS` from
    0 N (slack) to ``top_N``."""
    stops = ",".join(f"rgb{c} {100 * s:g}%" for s, c in TENSION_STOPS)
    return (
        '<div style="font-size:0.8em;line-height:1.4">'
        f"<b>Tether tension 0–{top_N:g} N</b>"
        f'<div style="height:0.6em;border-radius:2px;background:linear-gradient(to right,{stops})">'
        "</div>"
        '<div style="display:flex;justify-content:space-between">'
        f"<span>0 (slack)</span><span>{top_N / 2:g}</span><span>≥ {top_N:g} N</span></div></div>")


def linear_u8(srgb: np.ndarray) -> np.ndarray:
    """sRGB colours (..., 3), uint8, as the linear RGB values a line's per-vertex colours take.

    Viser draws a line of one colour in that colour (three.js converts it from sRGB), but hands
    per-vertex colours to the GPU as they are, read as linear: sent unconverted, the tether's
    grey-blue would show almost white.
    """
    c = np.asarray(srgb, dtype=float) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return np.round(lin * 255.0).astype(np.uint8)


def tether_segments(points_m: Any, segments: int = TETHER_SEGMENTS_MAX) -> np.ndarray:
    """The polyline through ``points_m`` as ``segments`` line segments, as the scene draws it.

    Parameters
    ----------
    points_m : array_like, shape (k, 3)
        The nodes, anchor first, m (k >= 2).
    segments : int
        Segments drawn: those past the polyline's k - 1 are collapsed onto its last point; a
        polyline of more keeps every n-th node (and both ends).

    Returns
    -------
    numpy.ndarray, shape (segments, 2, 3), float32
        Each segment's start and end.
    """
    p = np.asarray(points_m, dtype=np.float32).reshape(-1, 3)
    if len(p) - 1 > segments:
        p = p[np.unique(np.round(np.linspace(0, len(p) - 1, segments + 1)).astype(int))]
    out = np.empty((segments, 2, 3), dtype=np.float32)
    out[:] = p[-1]
    n = len(p) - 1
    out[:n, 0] = p[:-1]
    out[:n, 1] = p[1:]
    return out


def lift_off_ground(points_m: np.ndarray) -> np.ndarray:
    """``points_m`` (k, 3) with every node but the anchor at least :data:`GROUND_LIFT_M` high."""
    p = np.array(points_m, dtype=float)
    p[1:, 2] = np.maximum(p[1:, 2], GROUND_LIFT_M)
    return p


def pin_end(points_m: np.ndarray, end_m: np.ndarray) -> np.ndarray:
    """``points_m`` (k, 3) moved so that the last lands on ``end_m`` and the first stays: each node
    by the end's offset times its share of the length from the anchor.

    The simulation's nodes may be a step ahead of the frame drawn (a frame holds the state at its
    step's start); pinned, the cable ends on the quad as drawn.
    """
    p = np.array(points_m, dtype=float)
    offset = np.asarray(end_m, dtype=float) - p[-1]
    arc = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))))
    share = arc / arc[-1] if arc[-1] > 0 else np.linspace(0.0, 1.0, len(p))
    return p + share[:, None] * offset


def attachment_world(x: float, y: float, z: float, roll: float, pitch: float, yaw: float,
                     attach_frd_m: Any) -> np.ndarray:
    """The tether's attachment point in the world frame (x north, y west, z up), m, for the
    centre of gravity at ``(x, y, z)`` and the attitude in radians; ``attach_frd_m`` is its offset
    from the centre of gravity in the body frame (front, right, down), m."""
    flip = np.array((1.0, -1.0, -1.0))  # NED <-> the z-up world, FRD <-> FLU
    return np.array((x, y, z)) + flip * (R_world_body(roll, pitch, yaw) @ np.asarray(
        attach_frd_m, dtype=float))


def _quad_tension(frame: Mapping[str, Any], prefix: str, shape: TetherShape | None) -> float:
    """The tension at the quad, N: the frame's ``tether_force_N`` (the charts' tension), else the
    last segment's of ``shape``; NaN when neither is known."""
    t = _value(frame, prefix + "tether_force_N")
    if not math.isfinite(t) and shape is not None:
        last = np.asarray(shape[1], dtype=float).reshape(-1)[-1:]
        t = float(last[0]) if last.size else math.nan
    return t


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _value(frame: Mapping[str, Any], name: str) -> float:
    """``frame[name]`` as a float; NaN when missing or not a number."""
    try:
        return float(frame.get(name, math.nan))
    except (TypeError, ValueError):
        return math.nan


class _Airframe:
    """Handles of one drawn quad (body, four arms, four rotors) under a root frame."""

    def __init__(self, scene: viser.SceneApi, root: str, *, body_color: tuple[int, int, int],
                 opacity: float | None, rotors: bool = True) -> None:
        L = ARM_LENGTH_M
        self.root = scene.add_frame(root, show_axes=False, position=(0.0, 0.0, -100.0))
        #: Every part with its position at scale 1 (a frame's scale does not reach its children,
        #: so :meth:`set_scale` scales each part and its offset).
        self.parts: list[tuple[Any, tuple[float, float, float]]] = []
        body = scene.add_box(f"{root}/body", color=body_color, opacity=opacity,
                             dimensions=(0.3, 0.3, 0.1), cast_shadow=opacity is None)
        self.parts.append((body, (0.0, 0.0, 0.0)))
        for i, (dx, dy) in ROTOR_DIRS_FLU.items():
            dims = (L, 0.05, 0.03) if dx else (0.05, L, 0.03)
            at = (dx * L / 2, dy * L / 2, 0.0)
            self.parts.append((scene.add_box(f"{root}/arm_{i}", color=body_color,
                                             opacity=opacity, dimensions=dims, position=at,
                                             cast_shadow=opacity is None), at))
        self.rotors: list[Any] = []
        if rotors:
            for i, (dx, dy) in ROTOR_DIRS_FLU.items():
                at = (dx * L, dy * L, ROTOR_Z_M)
                self.rotors.append(scene.add_cylinder(
                    f"{root}/rotor_{i}", radius=ROTOR_RADIUS_M, height=ROTOR_HEIGHT_M,
                    color=rotor_color(0.0, 1.0), opacity=opacity, position=at,
                    cast_shadow=opacity is None))
                self.parts.append((self.rotors[-1], at))
        self.scale = 1.0
        # The colours viser was last given: its setter casts a colour to an array before it
        # compares, tens of microseconds per rotor per frame even when nothing changed.
        self._colors: list[tuple[int, int, int] | None] = [None] * len(self.rotors)

    def set_scale(self, scale: float) -> None:
        """Draw the airframe ``scale`` times its size (about its centre)."""
        if scale == self.scale:
            return
        self.scale = scale
        for handle, (x, y, z) in self.parts:
            handle.scale = scale
            handle.position = (x * scale, y * scale, z * scale)

    def set_pose(self, x: float, y: float, z: float, roll: float, pitch: float,
                 yaw: float) -> bool:
        """Move the airframe; hides it (and returns False) when the pose is not finite."""
        if not _finite(x, y, z, roll, pitch, yaw):
            self.root.visible = False
            return False
        self.root.position = (x, y, z)
        self.root.wxyz = quat_wxyz_zup(roll, pitch, yaw)
        self.root.visible = True
        return True

    def set_rotor_speeds(self, omegas: list[float], omega_max: float) -> None:
        for i, (handle, omega) in enumerate(zip(self.rotors, omegas, strict=False)):
            color = rotor_color(omega, omega_max)
            if color != self._colors[i]:
                handle.color = color
                self._colors[i] = color


class _Tether:
    """One drawn tether: a polyline of :data:`TETHER_SEGMENTS_MAX` segments, each coloured by its
    tension (:func:`tension_colors`)."""

    def __init__(self, scene: viser.SceneApi, name: str, anchor: np.ndarray, *,
                 thickness: float, visible: bool) -> None:
        self._colors = np.broadcast_to(linear_u8(np.array(TENSION_UNKNOWN_COLOR)),
                                       (TETHER_SEGMENTS_MAX, 2, 3)).copy()
        # Lines in screen pixels: the camera may stand hundreds of metres off, where a line a
        # few centimetres thick would fall between the pixels.
        self.handle = scene.add_line_segments(
            name, points=tether_segments(np.stack((anchor, anchor))), colors=self._colors,
            thickness=thickness, thickness_units="screen", visible=visible)

    def draw(self, points_m: np.ndarray, tensions_N: np.ndarray, top_N: float) -> None:
        """Show the polyline through ``points_m`` (k, 3), its nodes on the ground lifted, with the
        k - 1 segments coloured by ``tensions_N`` on the scale up to ``top_N``."""
        segments = tether_segments(lift_off_ground(points_m))
        per_segment = linear_u8(tension_colors(tensions_N, top_N))
        n = min(len(per_segment), TETHER_SEGMENTS_MAX)
        colors = np.empty((TETHER_SEGMENTS_MAX, 2, 3), dtype=np.uint8)
        colors[:n] = per_segment[:n, None, :]
        colors[n:] = per_segment[n - 1] if n else self._colors[-1]  # collapsed: unseen
        self.handle.points = segments
        if not np.array_equal(colors, self._colors):
            self.handle.colors = colors
            self._colors = colors
        self.handle.visible = True


@dataclass
class _Panel:
    """One client's control panel."""

    client: viser.ClientHandle
    inputs: dict[str, Any] = field(default_factory=dict)
    buttons: dict[str, Any] = field(default_factory=dict)
    follow: bool = FOLLOW_DEFAULT
    follow_box: Any = None
    chase: ChaseCamera = field(default_factory=ChaseCamera)
    allowed: bool = True


class View3D:
    """The viser 3D view: scene, per-client control panel, and the hooks the server calls.

    Parameters
    ----------
    submit_params : callable
        Called with ``{flat_name: value}`` when a permitted client moves a control (from a viser
        thread), the value in SI units (radians for angles, whatever the panel shows). To refuse
        a change later (validation), call :meth:`apply_params` with the current values: that
        snaps every panel back.
    submit_control : callable
        Called with ``{"action": "start" | "pause" | "reset"}`` (from a viser thread).
    host, port : str, int
        Where the internal viser server binds. ``port=0`` lets the OS choose; a busy port makes
        viser silently try the next one, so read :attr:`port` (or ``start()``'s result).
    can_control : callable, optional
        Global gate, ``() -> bool``; false means nobody may change anything (read-only lab): every
        control is disabled and every change refused. Re-evaluated on each change and on
        :meth:`refresh_access` / :meth:`apply_state`.
    client_can_control : callable, optional
        Per-client gate, ``(ViewerClient) -> bool``. Defaults to the proxy's verdict (see the
        module docstring).
    anchor : tuple
        Tether anchor in the world frame (x north, y west, z up), metres.
    label : str
        Title of the viser control panel.
    clock : callable
        Wall-clock seconds (``time.monotonic``) that pace the camera updates; tests give their own.
    """

    def __init__(
        self,
        *,
        submit_params: Callable[[dict], None],
        submit_control: Callable[[dict], None],
        host: str = "127.0.0.1",
        port: int = 0,
        can_control: Callable[[], bool] | None = None,
        client_can_control: Callable[[ViewerClient], bool] | None = None,
        anchor: tuple[float, float, float] = (0.0, 0.0, 0.0),
        label: str = "tetherlab",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._submit_params = submit_params
        self._submit_control = submit_control
        self._host = host
        self.port: int = port
        self._can_control = can_control
        self._client_can_control = client_can_control
        self._anchor = np.asarray(anchor, dtype=float)
        self._label = label
        self._server: viser.ViserServer | None = None
        self._lock = threading.RLock()
        self._panels: dict[int, _Panel] = {}
        defaults = flat_params(SimConfig())
        self._params: dict[str, Any] = {c.name: defaults[c.name] for c in CONTROLS}
        self._omega_max = float(defaults["omega_max_radps"])
        self._attach_frd_m = np.array([float(defaults[n]) for n in ATTACH_FIELDS])
        self._state: dict[str, Any] = {}
        self._flags: dict[str, bool] = {}
        self._clock = clock
        self._tension_scale = TensionScale(clock)
        #: The top of the tether's colour scale, N, as the panel's legend shows it.
        self.tension_top_N = self._tension_scale.top_N
        self._epoch: int | None = None
        self._follow_at: np.ndarray | None = None
        self._follow_wall_s = -math.inf
        self._trail = np.zeros((TRAIL_POINTS, 3), dtype=np.float32)
        self._trail_started = False
        self._trail_dirty = False
        self._last_trail_t = -math.inf
        #: The newest frame given to :meth:`update` and its tethers (drawn for a client that
        #: arrives).
        self._newest: Mapping[str, float] | None = None
        self._newest_tether: TetherShapes = None
        #: How many times its size the airframe is drawn beyond :data:`VISUAL_SCALE`
        #: (:func:`app.view_camera.drawn_scale`).
        self.drawn_scale = 1.0
        #: The simulated time of the frame the scene shows (None before the first is drawn);
        #: the panel shows it too ("Frame: t = ... s").
        self.drawn_t_s: float | None = None
        self._frame_label_wall_s = -math.inf

    # -- lifecycle ------------------------------------------------------------------------------
    @property
    def server(self) -> viser.ViserServer | None:
        """The running viser server (None before :meth:`start` and after :meth:`stop`)."""
        return self._server

    def start(self) -> int:
        """Start the viser server, build the scene once, and return the port it actually bound."""
        if self._server is not None:
            return self.port
        server = viser.ViserServer(host=self._host, port=self.port, label=self._label,
                                   verbose=False)
        # The share button opens a tunnel through share.viser.studio: hide it, and refuse the
        # request even if a client sends it anyway (the proxy drops it too).
        server.gui.configure_theme(show_share_button=False, show_logo=False,
                                   control_width="small")
        server.request_share_url = _refuse_share_url  # type: ignore[method-assign]
        # The embedded view is small: the panel starts folded away (its title bar stays, one
        # click opens it); a placement viser replays to every client that connects later.
        server.gui.main_panel.minimize()
        self._server = server
        self.port = server.get_port()
        self._build_scene(server)
        self._build_shared_gui(server)
        server.on_client_connect(self._on_client_connect)
        server.on_client_disconnect(self._on_client_disconnect)
        return self.port

    def _build_shared_gui(self, server: viser.ViserServer) -> None:
        """The panel's texts every client sees alike (run state, lesson, health, the frame's
        time), built once before any client connects.

        Viser's client shows its own default panel while the panel holds nothing: with these
        in it from the start, a client never sees that panel, neither before its own controls
        are built (after its first camera message) nor while it reconnects.
        """
        gui = server.gui
        self._status_md = gui.add_markdown(self._status_markdown(), order=0.0)
        self._frame_md = gui.add_markdown(self._frame_markdown(), order=0.1)
        self._lesson_md = gui.add_markdown(self._lesson_markdown(), order=0.2)
        self._health_md = gui.add_markdown(self._health_markdown(), order=0.3)
        self._tension_html = gui.add_html(tension_legend_html(self.tension_top_N), order=0.25)

    def _frame_markdown(self) -> str:
        t = self.drawn_t_s
        return f"**Frame:** t = {t:.2f} s" if t is not None and math.isfinite(t) else \
            "**Frame:** –"

    def _show_frame_time(self, force: bool = False) -> None:
        """The drawn frame's time in the panel: at once while the lab is not running (a paused
        lab, the timeline's frame), at most :data:`FRAME_LABEL_PERIOD_S` apart while it runs."""
        md = getattr(self, "_frame_md", None)
        if md is None:
            return
        text = self._frame_markdown()
        now = self._clock()
        running = bool(self._state.get("running")) and not self._state.get("paused")
        if text != md.content and (force or not running
                                   or now - self._frame_label_wall_s >= FRAME_LABEL_PERIOD_S):
            md.content = text
            self._frame_label_wall_s = now

    def stop(self) -> None:
        """Stop the viser server (blocks up to a few seconds while its threads wind down)."""
        server, self._server = self._server, None
        with self._lock:
            self._panels.clear()
        if server is not None:
            server.stop()

    # -- scene ----------------------------------------------------------------------------------
    def _build_scene(self, server: viser.ViserServer) -> None:
        scene = server.scene
        scene.set_up_direction("+z")
        server.initial_camera.position = INITIAL_CAMERA_M
        server.initial_camera.look_at = INITIAL_LOOK_AT_M
        scene.add_grid("/ground", width=60.0, height=60.0, plane="xy", cell_size=1.0,
                       section_size=5.0)
        ax, ay, az = (float(v) for v in self._anchor)
        scene.add_icosphere("/anchor", radius=0.2, color=(40, 40, 40), position=(ax, ay, az))
        self._quad = _Airframe(scene, "/quad", body_color=(50, 50, 60), opacity=None)
        self._axes = scene.add_frame("/quad/axes", show_axes=True, axes_length=1.0,
                                     axes_radius=0.025)
        self._tether = _Tether(scene, "/tether", self._anchor, thickness=3.0, visible=True)
        self._wind = scene.add_arrows(
            "/wind", points=np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]]), colors=(60, 160, 255),
            shaft_radius=0.04, head_radius=0.12, head_length=0.25, visible=False)
        self._trail_h = scene.add_line_segments(
            "/trail", points=np.zeros((TRAIL_POINTS - 1, 2, 3), dtype=np.float32),
            colors=(120, 120, 220), thickness=1.5, thickness_units="screen")
        self._ghost = _Airframe(scene, "/ghost", body_color=(40, 200, 90), opacity=0.25,
                                rotors=False)
        self._twin = _Airframe(scene, "/twin", body_color=(240, 140, 40), opacity=0.35)
        self._twin_tether = _Tether(scene, "/twin_tether", self._anchor, thickness=2.0,
                                    visible=False)
        self._twin.root.visible = False
        self._ghost.root.visible = False

    def update(self, frame: Mapping[str, float], epoch: int | None = None, *,
               tether: TetherShapes = None) -> None:
        """Move the scene to one telemetry frame (all of its changes grouped in ``atomic()``).

        ``epoch`` is the flight's number (the lab's, incremented by every reset and preset): a new
        one starts a new trail and snaps the cameras to the new flight. Without it the frame is
        taken as part of the current flight; time going backwards means nothing here.

        ``tether`` is the shape of the flight's and the twin's tethers, ``(flight, twin)``, each
        ``(points, tensions)`` as :meth:`sim_core.Simulation.tether_nodes` gives it (points
        (k, 3), m, world frame, anchor first; tensions (k - 1,), N) or None. A tether without a
        shape (a replay, an older frame of the timeline) is drawn straight from the anchor to the
        frame's quad, with the frame's ``tether_force_N``. Either way it ends on the quad as
        drawn (:func:`pin_end`).

        While no client is connected, only the trail is kept and the frame noted: the first
        client to arrive gets the scene drawn from the newest frame (:meth:`_on_client_connect`).
        A lab nobody watches in 3D thus skips viser's per-property work, a few milliseconds
        per frame, 50 times a second, on the loop that also paces the simulation.
        """
        server = self._server
        if server is None:
            return
        self.new_flight(epoch)
        x, y, z = _value(frame, "x_m"), _value(frame, "y_m"), _value(frame, "z_m")
        with self._lock:
            self._newest, self._newest_tether = frame, tether
            if _finite(x, y, z, _value(frame, "roll"), _value(frame, "pitch"),
                       _value(frame, "yaw")):
                self._record_trail(np.array((x, y, z), dtype=np.float32), _value(frame, "t_s"))
            watched = bool(self._panels)
            ok = self._draw(server, frame, tether) if watched else _finite(x, y, z)
        if ok:
            # Paced even while nobody watches (it then aims no one): a client that arrives is
            # first aimed at the pace's next slot, not at once, amid its browser's start-up
            # camera reports, which would otherwise read as the user's own move.
            self._follow(np.array((x, y, z), dtype=float))

    def _draw(self, server: viser.ViserServer, frame: Mapping[str, float],
              tether: TetherShapes = None) -> bool:
        """Set the scene's properties from ``frame`` and its tethers (with the lock held); True
        if the quad's pose is finite."""
        g = functools.partial(_value, frame)
        x, y, z = g("x_m"), g("y_m"), g("z_m")
        shapes = (None, None) if tether is None else tuple(tether) + (None,) * (2 - len(tether))
        with server.atomic():
            ok = self._quad.set_pose(x, y, z, g("roll"), g("pitch"), g("yaw"))
            self._quad.set_rotor_speeds([g(f"omega_{i}_radps") for i in range(1, 5)],
                                        self._omega_max)
            fx, fy, fz = g("twin_x_m"), g("twin_y_m"), g("twin_z_m")
            twin_ok = self._twin.set_pose(fx, fy, fz, g("twin_roll"), g("twin_pitch"),
                                          g("twin_yaw"))
            top = self._tension_scale.note(float(np.fmax(  # fmax: the one that is known
                _quad_tension(frame, "", shapes[0]) if ok else math.nan,
                _quad_tension(frame, TWIN_PREFIX, shapes[1]) if twin_ok else math.nan)))
            if ok:
                self._draw_tether(self._tether, frame, "", shapes[0], top)
                if self._trail_dirty:
                    self._trail_h.points = np.stack((self._trail[:-1], self._trail[1:]), axis=1)
                    self._trail_h.visible = True
                    self._trail_dirty = False
            else:
                self._tether.handle.visible = False
            self._update_wind(x, y, z, g("wind_x_mps"), g("wind_y_mps"), g("wind_z_mps"))
            self._ghost.set_pose(x, y, g("alt_ref"), g("roll_ref"), g("pitch_ref"), g("yaw_ref"))
            if twin_ok:
                self._twin.set_rotor_speeds([g(f"twin_omega_{i}_radps") for i in range(1, 5)],
                                            self._omega_max)
                self._draw_tether(self._twin_tether, frame, TWIN_PREFIX, shapes[1], top)
            else:
                self._twin_tether.handle.visible = False
        if top != self.tension_top_N:
            self.tension_top_N = top
            self._tension_html.content = tension_legend_html(top)
        flags = {n: g(n) > 0.5 for n in HEALTH_FIELDS}
        if flags != self._flags:
            self._flags = flags
            self._health_md.content = self._health_markdown()
        self.drawn_t_s = g("t_s")
        self._show_frame_time()
        return ok

    def _draw_tether(self, tether: _Tether, frame: Mapping[str, float], prefix: str,
                     shape: TetherShape | None, top_N: float) -> None:
        """One tether of ``frame`` (``prefix``: "" the flight, "twin_" the twin): ``shape``'s
        nodes pinned to the drawn quad's attachment, or without a shape the straight line from
        the anchor to the quad; coloured on the scale up to ``top_N``."""
        g = functools.partial(_value, frame)
        x, y, z = g(prefix + "x_m"), g(prefix + "y_m"), g(prefix + "z_m")
        angles = (g(prefix + "roll"), g(prefix + "pitch"), g(prefix + "yaw"))
        if shape is None:
            points = np.array((self._anchor, (x, y, z)))
            tensions = np.array((g(prefix + "tether_force_N"),))
        else:
            points = np.asarray(shape[0], dtype=float).reshape(-1, 3)
            tensions = np.asarray(shape[1], dtype=float).reshape(-1)
            end = attachment_world(x, y, z, *angles, self._attach_frd_m) if _finite(*angles) \
                else np.array((x, y, z))
            if len(points) >= 2 and np.all(np.isfinite(points)):
                points = pin_end(points, end)
            else:  # a shape the view cannot draw: the straight line
                points, tensions = np.array((self._anchor, (x, y, z))), tensions[-1:]
        tether.draw(points, tensions, top_N)

    def _draw_newest(self) -> None:
        """Draw the newest frame (for a client that arrived while nobody watched)."""
        with self._lock:
            server, frame = self._server, self._newest
            if server is not None and frame is not None:
                self._draw(server, frame, self._newest_tether)

    def new_flight(self, epoch: int | None) -> None:
        """Note the flight's number; a new one (reset, preset, seed) drops the old trail at once,
        even while paused, and lets the cameras jump to the new flight instead of gliding."""
        if epoch is None or epoch == self._epoch:
            return
        first, self._epoch = self._epoch is None, epoch
        if first:
            return
        self._trail_started = False
        self._last_trail_t = -math.inf
        self._follow_at = None
        self._tension_scale.reset()  # a new flight, a new scale (set by its first frame)
        if self._server is not None:
            self._trail_h.visible = False  # until the new flight's first point
        with self._lock:
            for panel in self._panels.values():
                panel.chase.distance_m = math.nan

    def _follow(self, quad_world_m: np.ndarray) -> None:
        """Aim every following client's camera at the quad, at most once per FOLLOW_PERIOD_S.

        The camera looks at the quad's newest position: a low-pass on it would lag the paper
        flight's fast swings by metres (at 7 m/s, 1.4 m for a 0.2 s time constant). Each client's
        camera keeps its own direction, and its distance, which frames the tether, glides
        (:class:`app.view_camera.ChaseCamera`).
        """
        now = self._clock()
        dt = now - self._follow_wall_s
        if self._follow_at is not None and dt < FOLLOW_PERIOD_S:
            return
        self._follow_at = quad_world_m
        self._follow_wall_s = now
        gain = low_pass_gain(dt)
        with self._lock:
            panels = [panel for panel in self._panels.values() if panel.follow]
            for panel in panels:
                self._aim(panel, quad_world_m, gain)
            self._rescale(panels)

    def _rescale(self, panels: list[_Panel]) -> None:
        """Draw the airframes large enough for the farthest following camera (the scene is shared;
        a camera the user placed is left to the user)."""
        scale = 1.0
        for panel in panels:
            try:
                fov = float(panel.client.camera.fov)
            except (AssertionError, ValueError, TypeError):
                continue
            scale = max(scale, drawn_scale(panel.chase.distance_m, fov, QUAD_RADIUS_M))
        if not panels or scale == self._quad.scale:
            return
        # Rare (the scale moves in steps), so not grouped: the next frame's atomic() follows.
        for airframe in (self._quad, self._twin, self._ghost):
            airframe.set_scale(scale)
        self._axes.scale = scale
        self.drawn_scale = scale

    def _aim(self, panel: _Panel, target: np.ndarray, gain: float) -> None:
        """One client's camera onto ``target`` (called with the lock held)."""
        cam = panel.client.camera
        try:
            position = panel.chase.aim(target, self._anchor, cam.position, cam.look_at, cam.fov,
                                       cam.aspect, gain)
            if (float(np.max(np.abs(position - cam.position))) < 1e-3
                    and float(np.max(np.abs(target - cam.look_at))) < 1e-3):
                return  # nothing moved (paused): no message
            with panel.client.atomic():
                cam.up_direction = UP_WORLD
                # Position first: viser shifts look_at along with it, then look_at is set.
                cam.position = position
                cam.look_at = target
            panel.chase.commanded(position)
        except (AssertionError, ValueError, ZeroDivisionError):
            # AssertionError: no camera message from this client yet; ValueError: a degenerate
            # pose viser refuses. Either way, try again at the next update.
            logger.debug("view3d: camera of client %s not aimed", panel.client.client_id,
                         exc_info=True)

    def _on_camera(self, client_id: int, position_world_m: np.ndarray) -> None:
        """A camera pose reported by a client: one we did not command means the user moved the
        camera, so that client stops following (its box is unticked)."""
        with self._lock:
            panel = self._panels.get(client_id)
            if panel is None or not panel.follow or not panel.chase.user_moved(position_world_m):
                return
            logger.info("view3d: client %s moved its camera: following stops", client_id)
            self._set_follow(panel, False)
            if panel.follow_box is not None:
                panel.follow_box.value = False  # programmatic: its callback sees client=None

    def _follow_toggled(self, panel: _Panel, on: bool) -> None:
        """The checkbox changed (by the user, or by us when a drag freed the camera)."""
        with self._lock:
            self._set_follow(panel, on)

    @staticmethod
    def _set_follow(panel: _Panel, on: bool) -> None:
        if on != panel.follow:
            panel.follow = on
            panel.chase.restart()

    def _record_trail(self, p: np.ndarray, t: float) -> None:
        """Add ``p`` to the trail if a trail interval has passed (drawn by :meth:`_draw`)."""
        if not self._trail_started:
            self._trail[:] = p
            self._trail_started = True
        elif math.isfinite(t) and t - self._last_trail_t < TRAIL_DT_S - 1e-9:
            return
        else:
            self._trail[:-1] = self._trail[1:]
            self._trail[-1] = p
        self._last_trail_t = t
        self._trail_dirty = True

    def _update_wind(self, x: float, y: float, z: float, wx: float, wy: float, wz: float) -> None:
        speed = math.sqrt(wx * wx + wy * wy + wz * wz) if _finite(wx, wy, wz) else math.nan
        if not (_finite(x, y, z) and math.isfinite(speed) and speed > 1e-3):
            self._wind.visible = False
            return
        k = WIND_ARROW_M_PER_MPS
        self._wind.position = (x + WIND_ARROW_OFFSET_M[0], y + WIND_ARROW_OFFSET_M[1],
                               z + WIND_ARROW_OFFSET_M[2])
        self._wind.points = np.array([[[0.0, 0.0, 0.0], [wx * k, wy * k, wz * k]]],
                                     dtype=np.float32)
        self._wind.visible = True

    # -- params and state -----------------------------------------------------------------------
    def apply_params(self, params: Mapping[str, Any]) -> None:
        """Show these parameter values on every panel; nothing is submitted back.

        Values are in SI units (flat names); unknown names are ignored; ``omega_max_radps``
        rescales the rotor colours.
        """
        params = dict(params)
        if "omega_max_radps" in params:
            self._omega_max = float(params["omega_max_radps"])
        with contextlib.suppress(TypeError, ValueError):
            self._attach_frd_m = np.array([float(params.get(n, v)) for n, v in zip(
                ATTACH_FIELDS, self._attach_frd_m, strict=True)])
        with self._lock:
            changed = {n: params[n] for n in CONTROL_BY_NAME if n in params}
            self._params.update(changed)
            for panel in self._panels.values():
                for name, value in changed.items():
                    self._show_value(panel, name, value)

    def apply_state(self, state: Mapping[str, Any]) -> None:
        """Show the run state (``status`` or ``running``/``paused`` flags), the lesson of the
        preset (``preset``) and the physics notices (``notices``), and re-check access.

        A new ``epoch`` (reset or preset, even while paused) is a new flight: see
        :meth:`new_flight`.
        """
        epoch = state.get("epoch")
        if isinstance(epoch, int) and not isinstance(epoch, bool):
            self.new_flight(epoch)
        with self._lock:
            self._state = dict(state)
            if self._server is not None:
                text, lesson = self._status_markdown(), self._lesson_markdown()
                if self._status_md.content != text:
                    self._status_md.content = text
                if self._lesson_md.content != lesson:
                    self._lesson_md.content = lesson
                self._show_frame_time(force=True)
        self.refresh_access()

    def _lesson_markdown(self) -> str:
        """The preset's two-line "what to watch", then the notices (e.g. a thrust ceiling)."""
        s = self._state
        name = s.get("preset")
        parts = []
        if isinstance(name, str) and name:
            watch = getattr(scenarios, "WATCH", {}).get(name, "")
            lines = [ln.strip() for ln in watch.split("\n") if ln.strip()]
            parts.append(f"**What to watch ({_md(name)}):**  \n" + "  \n".join(_md(ln)
                                                                              for ln in lines))
        notices = s.get("notices")
        if isinstance(notices, (list, tuple)):
            parts += [f"**Notice:** {_md(str(n))}" for n in notices if n]
        return "\n\n".join(parts) or " "

    def _health_markdown(self) -> str:
        """Warnings from the latest frame: M held by the band, identification frozen."""
        lines = []
        for prefix, who in (("", ""), ("twin_", "twin ")):
            band = [ch for ch in CHANNELS if self._flags.get(f"{prefix}band_hit_{ch}")]
            frozen = [ch for ch in CHANNELS if self._flags.get(f"{prefix}frozen_{ch}")]
            if band:
                lines.append(f"⚠ {who}{', '.join(band)}: M held by the safety band")
            if frozen:
                lines.append(f"⚠ {who}{', '.join(frozen)}: identification frozen")
        return "  \n".join(lines) or " "

    def refresh_access(self) -> None:
        """Re-evaluate who may control (e.g. after the lab became read-only) and (dis)able panels."""
        with self._lock:
            for panel in self._panels.values():
                allowed = self._client_allowed(panel.client.client_id)
                if allowed != panel.allowed:
                    panel.allowed = allowed
                    for handle in (*panel.inputs.values(), *panel.buttons.values()):
                        handle.disabled = not allowed

    def _status_markdown(self) -> str:
        s = self._state
        status = s.get("status") or s.get("state")
        if not isinstance(status, str):
            if s.get("paused"):
                status = "paused"
            elif s.get("running"):
                status = "running"
            elif "running" in s:  # the lab's state: not running is paused (at t = 0: ready)
                status = "paused"
            else:
                status = "stopped" if s else "unknown"
        lesson = s.get("lesson")
        if isinstance(lesson, Mapping) and isinstance(lesson.get("name"), str):
            status += f", lesson {_md(lesson['name'])} ({_md(str(lesson.get('state', '')))})"
        cursor = s.get("cursor_t_s")
        if isinstance(cursor, int | float) and math.isfinite(cursor):
            status += f"; timeline at t = {cursor:.2f} s"
        return f"**Run:** {status}"

    # -- access ---------------------------------------------------------------------------------
    def viewer_client(self, client_id: int) -> ViewerClient:
        """What is known about a connected client (its handshake headers, lower-case names)."""
        headers: dict[str, str] = {}
        server = self._server
        try:
            # viser 1.1.1 keeps the raw websocket of each client here; not a public API, so a
            # failure only loses the proxy's verdict.
            conn = server._websock_server._live_connections.get(client_id)  # type: ignore[union-attr]
            if conn is not None:
                headers = {k.lower(): v for k, v in conn.request.headers.raw_items()}
        except AttributeError:
            pass
        return ViewerClient(client_id=client_id, headers=headers)

    def _client_allowed(self, client_id: int) -> bool:
        try:
            if self._can_control is not None and not self._can_control():
                return False
            info = self.viewer_client(client_id)
            if self._client_can_control is not None:
                return bool(self._client_can_control(info))
            return info.proxy_can_control is not False
        except Exception:  # an access check that fails refuses
            logger.exception("view3d: access check failed")
            return False

    # -- per-client panels ----------------------------------------------------------------------
    # Both are coroutines so that viser runs them on its event loop, in order: a disconnect can
    # never overtake the connect that builds the panel (sync callbacks go to a thread pool).
    async def _on_client_connect(self, client: viser.ClientHandle) -> None:
        self._build_panel(client)
        self._draw_newest()  # the scene is not drawn while nobody watches (see update)

        # Async, so viser runs it on its loop right after it stored the reported pose.
        async def camera_moved(camera: viser.CameraHandle) -> None:
            self._on_camera(client.client_id, np.array(camera.position, dtype=float))

        client.camera.on_update(camera_moved)

    async def _on_client_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._panels.pop(client.client_id, None)

    def _build_panel(self, client: viser.ClientHandle) -> None:
        with self._lock:
            if self._server is None or client.client_id in self._panels:
                return
            panel = _Panel(client=client, allowed=self._client_allowed(client.client_id),
                           chase=ChaseCamera(chase_direction(np.subtract(INITIAL_CAMERA_M,
                                                                         INITIAL_LOOK_AT_M))))
            if self.viewer_client(client.client_id).software_rendering:
                # Three cascaded shadow maps, each a pass over the scene per frame, on the CPU
                # that also draws the page's charts: this client's view goes without shadows.
                client.scene.configure_default_lights(enabled=True, cast_shadow=False)
                # Nor an environment map: its prefiltering passes and the per-pixel lookups of
                # every lit surface kept SwiftShader busy for seconds, during which the page's
                # frames (its charts) stalled: paused, 0-1 frames a second with it, 13-25 without.
                client.scene.configure_environment_map(hdri=None)
            gui = client.gui
            panel.follow_box = gui.add_checkbox(
                FOLLOW_LABEL, panel.follow,
                hint="keep the quad in the middle of the view, tether and anchor in frame; "
                     "moving the camera yourself frees it")
            panel.follow_box.on_update(
                lambda event, p=panel: self._follow_toggled(p, bool(event.target.value)))
            with gui.add_folder("Run"):
                for action, label in BUTTON_LABELS.items():
                    button = gui.add_button(label, disabled=not panel.allowed)
                    button.on_click(lambda event, a=action: self._on_button(a, event))
                    panel.buttons[action] = button
            for title, controls in CONTROL_GROUPS.items():
                with gui.add_folder(title):
                    for c in controls:
                        handle = self._add_input(gui, c, self._params[c.name], not panel.allowed)
                        handle.on_update(lambda event, n=c.name: self._on_input(n, event))
                        panel.inputs[c.name] = handle
            self._panels[client.client_id] = panel

    @staticmethod
    def _add_input(gui: viser.GuiApi, c: Control, value: Any, disabled: bool) -> Any:
        if c.kind == "slider":
            v = c.to_display(value)
            lo, hi = min(c.lo, v), max(c.hi, v)
            return gui.add_slider(c.label, min=lo, max=hi, step=c.step, initial_value=v,
                                  hint=c.hint, disabled=disabled)
        if c.kind == "number":
            lo = c.lo if math.isfinite(c.lo) else None
            hi = c.hi if math.isfinite(c.hi) else None
            return gui.add_number(c.label, c.to_display(value), min=lo, max=hi, step=c.step,
                                  hint=c.hint, disabled=disabled)
        if c.kind == "dropdown":
            return gui.add_dropdown(c.label, c.options, initial_value=str(value), hint=c.hint,
                                    disabled=disabled)
        return gui.add_checkbox(c.label, bool(value), hint=c.hint, disabled=disabled)

    @staticmethod
    def _show_value(panel: _Panel, name: str, value: Any) -> None:
        """Programmatic assignment: viser calls our callback with ``client=None`` -> not submitted."""
        handle = panel.inputs.get(name)
        if handle is None:
            return
        c = CONTROL_BY_NAME[name]
        try:
            if c.kind in ("slider", "number"):
                v = c.to_display(value)
                if not math.isfinite(v):
                    return
                if c.kind == "slider":  # widen the slider rather than show a clipped value
                    if v > handle.max:
                        handle.max = v
                    if v < handle.min:
                        handle.min = v
                handle.value = v
            elif c.kind == "dropdown":
                if str(value) in c.options:
                    handle.value = str(value)
            else:
                handle.value = bool(value)
        except (TypeError, ValueError):
            logger.warning("view3d: cannot show %s=%r", name, value)

    def _on_input(self, name: str, event: viser.GuiEvent) -> None:
        if event.client is None:  # our own apply_params: never echo it back
            return
        client_id = event.client.client_id
        c = CONTROL_BY_NAME[name]
        raw = event.target.value
        value: Any = c.from_display(raw) if c.kind in ("slider", "number") else (
            bool(raw) if c.kind == "checkbox" else str(raw))
        if not self._client_allowed(client_id):
            with self._lock:  # snap this client's control back to the applied value
                panel = self._panels.get(client_id)
                if panel is not None:
                    self._show_value(panel, name, self._params[name])
            logger.info("view3d: refused %s=%r from client %s", name, value, client_id)
            return
        try:
            self._submit_params({name: value})
        except Exception:
            logger.exception("view3d: submit_params failed")

    def _on_button(self, action: str, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        if not self._client_allowed(event.client.client_id):
            logger.info("view3d: refused %s from client %s", action, event.client.client_id)
            return
        try:
            self._submit_control({"action": action})
        except Exception:
            logger.exception("view3d: submit_control failed")


def _md(text: str) -> str:
    """Plain text for viser's markdown: the characters markdown would interpret, escaped."""
    return "".join("\\" + ch if ch in "\\`*_{}[]<>#|" else ch for ch in text)


def _refuse_share_url(*_args: Any, **_kwargs: Any) -> None:
    """Stand-in for ``ViserServer.request_share_url``: never open a tunnel to share.viser.studio."""
    logger.warning("view3d: refused a viser share-URL request")
    return None
