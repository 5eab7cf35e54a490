"""``GET /api/control_view``: the closed-loop poles and step responses of the newest frame.

Per channel, three loops (:mod:`sim_core.loop_analysis`): the designed one (loop gain ratio
g = 1), the adaptive flight's at the frame (g = M/M*) and the fixed gain's at the frame's mass
(g = M0/M*). The frame is the one the lab shows (:meth:`app.lab.Lab.shown_frame`: the newest
step, or the timeline's cursor while paused). Before the first step of a flight (a fresh or reset
lab waits at t = 0) there is no frame yet; the view is then made from the simulation's state.

One analysis serves every viewer: it is cached for its frame and, while the flight runs, reused
for :data:`MIN_REFRESH_S` of wall time (its ``t_s`` says which moment it shows), so 200 pages
polling once a second cost about two analyses a second, not 200. The analysis (a few tens of ms)
runs in a worker thread, one at a time, so the loop keeps its timing. The answer carries an ETag:
a page that polls a paused lab is answered 304, without the body.
"""

from __future__ import annotations

import asyncio
import hashlib
import time
from collections.abc import Mapping
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import Response
from pydantic import BaseModel, Field

from sim_core.params import CHANNELS, SimConfig
from sim_core.quadrotor import gain_coefficients, linear_gains

from ..lab import Lab
from ..schemas import dumps, error_responses
from .deps import LabDep

router = APIRouter(tags=["control view"])

#: Wall time a running flight's analysis is reused for, s (pages poll about once a second).
MIN_REFRESH_S: float = 0.5
#: The frame fields an analysis reads.
FRAME_FIELDS: tuple[str, ...] = ("t_s", "mass_kg", *(f"{p}_{ch}" for ch in CHANNELS
                                                     for p in ("M", "M_ideal")))


class StepModel(BaseModel):
    """A unit step response of the reference-to-output loop."""

    t_s: list[float] = Field(description="time after the step, s")
    y: list[float] = Field(description="output per unit of reference (cut at +-100 if unstable)")


class LoopModel(BaseModel):
    """One closed loop at its loop gain ratio."""

    gain_ratio: float | None = Field(description="g = M K, the loop gain relative to the design "
                                                 "(null for a diverged frame)")
    poles_z: list[tuple[float, float]] = Field(description="closed-loop poles, z-plane [re, im]")
    poles_s: list[tuple[float, float]] = Field(description="their ln(z)/T, 1/s, [re, im]")
    stable: bool = Field(description="every pole strictly inside the unit circle")
    step: StepModel


class LoopsModel(BaseModel):
    """The designed loop, the adaptive flight's and the fixed gain's."""

    designed: LoopModel
    adaptive: LoopModel
    fixed: LoopModel


class ChannelView(BaseModel):
    """One channel's loops."""

    loops: LoopsModel


class ChannelsModel(BaseModel):
    """The four channels."""

    roll: ChannelView
    pitch: ChannelView
    yaw: ChannelView
    alt: ChannelView


class ControlViewResponse(BaseModel):
    """``GET /api/control_view``."""

    t_s: float = Field(description="simulated time of the frame analysed, s")
    mass_kg: float | None = Field(description="mass carried at that frame, kg")
    sample_time_s: float = Field(description="the loop's sample time T, s")
    channels: ChannelsModel


class _ControlView:
    """The cached answer and the lock of one lab."""

    def __init__(self, lab: Lab) -> None:
        self.lab = lab
        self.lock = asyncio.Lock()
        self.key: tuple[Any, ...] | None = None
        self.body = b""
        self.etag = ""
        self.computed_at = -float("inf")

    def inputs(self) -> tuple[tuple[Any, ...], dict[str, float], SimConfig]:
        """The cache key, the frame's fields and the config, read on the loop's thread."""
        lab = self.lab
        # A replay is analysed with the recorded flight's gains and vehicle when the file names
        # them.
        replay = lab.control.replay
        recorded = replay.config if replay is not None else None
        epoch, config = lab.control.epoch, recorded or lab.control.sim.config
        frame = lab.shown_frame()  # the newest, or the timeline's chosen one
        if frame is not None and all(f in frame for f in FRAME_FIELDS):
            values = {f: float(frame[f]) for f in FRAME_FIELDS}
        else:
            values = _initial_frame(lab)
        return (epoch, config), values, config

    def fresh(self, key: tuple[Any, ...], t_s: float) -> bool:
        """Whether the cached answer serves a request for ``key`` at ``t_s``."""
        if self.key is None or self.key[:2] != key:
            return False
        return self.key[2] == t_s or (self.lab.pacer.running
                                      and time.monotonic() - self.computed_at < MIN_REFRESH_S)


def _initial_frame(lab: Lab) -> dict[str, float]:
    """The analysis inputs from the simulation's state, for a flight not yet stepped."""
    sim = lab.control.sim
    config, flight = sim.config, sim.flight
    quad = config.quad
    # At rest before the first step the quad sits at its start, the tether hanging straight down.
    height = max(float(flight.outputs()[3]), 0.0)
    mass = quad.mass0_kg + config.tether.density_kg_per_m * height
    K = linear_gains(mass, quad, gain_coefficients(quad))
    out = {"t_s": float(sim.t_s), "mass_kg": mass}
    for c, ch in enumerate(CHANNELS):
        out[f"M_{ch}"], out[f"M_ideal_{ch}"] = float(flight.M[c]), float(1.0 / K[c])
    return out


def _analyse(frame: Mapping[str, float], config: SimConfig) -> bytes:
    # python-control takes about two seconds to import: it is loaded with the first request, not
    # with every server start.
    from sim_core.loop_analysis import control_view

    return dumps(control_view(frame, config))


def _view_of(request: Request, lab: Lab) -> _ControlView:
    view: _ControlView | None = getattr(request.app.state, "control_view", None)
    if view is None or view.lab is not lab:
        view = _ControlView(lab)
        request.app.state.control_view = view
    return view


@router.get("/control_view", response_model=ControlViewResponse,
            responses={304: {"description": "unchanged since the ETag sent as If-None-Match"},
                       **error_responses(403, 503)})
async def control_view(request: Request, lab: LabDep) -> Response:
    """Per channel the closed-loop poles (z-plane and ln z / T) and unit step responses of the
    designed loop (g = 1), the adaptive flight's loop at the newest frame (g = M/M*) and the fixed
    gain's at the frame's mass (g = M0/M*); the loop is the engine's: ZOH double integrator,
    PID-A with its Tustin derivative filter (:mod:`sim_core.loop_analysis`).
    """
    view = _view_of(request, lab)
    key, frame, config = view.inputs()
    if not view.fresh(key, frame["t_s"]):
        async with view.lock:
            key, frame, config = view.inputs()  # the newest, after waiting for the lock
            if not view.fresh(key, frame["t_s"]):
                view.body = await asyncio.to_thread(_analyse, frame, config)
                view.etag = '"' + hashlib.blake2b(view.body, digest_size=12).hexdigest() + '"'
                view.key = (*key, frame["t_s"])
                view.computed_at = time.monotonic()
    # A page polling a paused lab gets 304 without the body (about 80 kB).
    headers = {"Cache-Control": "no-cache", "ETag": view.etag}
    if request.headers.get("if-none-match") == view.etag:
        return Response(status_code=304, headers=headers)
    return Response(view.body, media_type="application/json", headers=headers)
