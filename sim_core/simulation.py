"""The live simulation: one adaptive flight and, optionally, its twin, as a batch of two.

The flights are rows of the engine's arrays (:mod:`sim_core.rows`), stepped by the compiled
engine (:mod:`sim_core.engine`), the same code that flies a sweep's thousands of members.
The environment (references, wind, sensor noise, dither) is drawn once per step and handed to
both rows, so the adaptive flight and its twin meet identical disturbances. Parameter changes
arrive through :meth:`Simulation.set_params` and are applied between steps: the state carries
over, the plant's across a plant switch, and a changed estimator method, model structure,
window length, NLMS step or prefilter starts afresh from the present estimate at the next step.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import engine
from .layout import (
    DRAWS_PER_STEP,
    FLIGHT_FLAGS,
    FLIGHT_PARAMS,
    FLIGHT_STATE,
    FRAME,
    IP,
    LC,
    LIVE_CURSOR,
    LIVE_DRAWS,
    LIVE_SETTINGS,
    ME,
    SI,
)
from .params import SimConfig, apply_changes, climb_limit_m, flat_params, validate
from .rotations import euler_rate_matrix
from .rows import (
    dither_amplitudes,
    environment_state,
    estimator_key,
    estimator_state,
    flight_params,
    lay_cable,
    log_compile_once,
    member_params,
    n_params,
    noise_amplitudes,
    random_streams,
    stack_flights,
    tether_geometry,
    wind_tables,
)
from .summary import TRANSIENT_S
from .telemetry import field_names, schema_dicts

log = logging.getLogger(__name__)

#: Steps of random draws made at a time (the streams are the same as drawn one by one).
DRAW_BLOCK = 256
_A_KNOWN = np.tile([2.0, -1.0], (4, 1))  # (-a1, -a2) of the double integrator, per channel
#: The attributes holding the flights' rows (one per flight, in the kernel's layouts).
_ROW_ARRAYS = ("_fp", "_ip", "_sf", "_si", "_theta", "_P", "_bx", "_by")
N_FLIGHT_FIELDS = FRAME.size


@dataclass
class _Row:
    """What the live simulation keeps of one flight beside its rows in the engine's arrays."""

    config: SimConfig
    key: tuple[Any, ...]  # the estimator settings its state was built for
    cutoff_radps: float  # the prefilter its state was built for
    n: int  # the parameters per channel its state was built for

    def copy(self) -> _Row:
        """A copy for a twin that starts from this flight (the fields are immutable)."""
        return dataclasses.replace(self)


class FlightView:
    """One flight of a :class:`Simulation`, read from its rows in the engine's arrays.

    The arrays returned are views of the present state: writing the plant state (``x``, ``y``)
    changes the flight, as a test that injects a fault does. They go stale when the twin is
    switched on or off and at :meth:`Simulation.reset`: read them again after either.
    """

    def __init__(self, sim: Simulation, row: int) -> None:
        self._sim, self._row = sim, row

    @property
    def config(self) -> SimConfig:
        """The parameters this flight flies (the twin's: :meth:`SimConfig.twin_config`)."""
        return self._sim._rows[self._row].config

    @property
    def n(self) -> int:
        """Parameters per channel of the estimator state: 4 (arx4) or 2 (known-a). A change of
        structure takes effect at the next step, when the state is rebuilt."""
        return self._sim._rows[self._row].n

    @property
    def adaptive(self) -> bool:
        """Whether M adapts (else it stays at its nominal value)."""
        return bool(self._sim._ip[self._row, IP.adaptive])

    @property
    def theta_n(self) -> np.ndarray:
        """(4, n) the normalised estimate per channel."""
        return self._sim._theta[self._row, :, :self.n]

    @property
    def P(self) -> np.ndarray:
        """(4, n, n) the estimator's covariance per channel (NLMS: its step matrix)."""
        return self._sim._P[self._row, :, :self.n, :self.n]

    def _sf(self, field: str) -> np.ndarray:
        return FLIGHT_STATE.view(self._sim._sf[self._row], field)

    @property
    def M(self) -> np.ndarray:
        """(4,) the gain multiplier per channel."""
        return self._sf("M")

    @property
    def residual(self) -> np.ndarray:
        """(4,) the last a-priori residual per channel."""
        return self._sf("residual")

    @property
    def x(self) -> np.ndarray:
        """(12,) the nonlinear plant's NED state (see :func:`sim_core.quadrotor.derivative`)."""
        return self._sf("x")

    @property
    def y(self) -> np.ndarray:
        """(4,) the linear plant's outputs: roll, pitch, yaw (rad), altitude (m)."""
        return self._sf("y")

    @y.setter
    def y(self, value: np.ndarray) -> None:
        self.y[:] = value

    @property
    def kalman_Q(self) -> np.ndarray:
        """(n,) the Kalman estimator's random walk per step, normalised units."""
        return self._fp("kalman_q")[:self.n]

    @property
    def kalman_R(self) -> np.ndarray:
        """(4,) the Kalman estimator's equation-error variance per channel."""
        return self._fp("kalman_r")

    @property
    def M_nominal(self) -> np.ndarray:
        """(4,) 1/K at the tetherless mass: the fixed-gain flight's M."""
        return self._fp("M_nom")

    @property
    def M_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(4,) each, the band M is kept in: the M* of the physically possible masses, widened by
        M_band (:func:`sim_core.rows.M_limits`)."""
        return self._fp("M_min"), self._fp("M_max")

    @property
    def hold_steps(self) -> int:
        """Steps a channel's identification stays frozen after saturation or ground contact."""
        return int(self._sim._ip[self._row, IP.hold_steps])

    def _fp(self, field: str) -> np.ndarray:
        return FLIGHT_PARAMS.view(self._sim._fp[self._row], field)

    def outputs(self) -> np.ndarray:
        """True roll, pitch, yaw (rad) and altitude (m)."""
        if self.config.plant == "linear":
            return self.y.copy()
        x = self.x
        return np.array([x[6], x[7], x[8], -x[2]])


class Simulation:
    """The tethered quad-rotor lab: ``step()`` returns one telemetry frame.

    Parameters
    ----------
    config : SimConfig, optional
        Defaults to the paper scenario's parameters.
    seed : int
        Seed of the one :class:`numpy.random.SeedSequence` behind every random source.
    """

    def __init__(self, config: SimConfig | None = None, *, seed: int = 0) -> None:
        self._config = config if config is not None else SimConfig()
        validate(self._config)
        self.seed = int(seed)
        self.reset(self.seed)

    # -- public API ---------------------------------------------------------------------------
    @property
    def config(self) -> SimConfig:
        return self._config

    @property
    def field_names(self) -> tuple[str, ...]:
        return field_names(self._config.twin)

    def schema(self) -> list[dict[str, str]]:
        return schema_dicts(self._config.twin, self.twin_label())

    def twin_label(self) -> str:
        """What the comparison flight flies, for the schema's meaning strings."""
        t = self._config.twin_params
        if t.control == "fixed":
            return "fixed gain"
        return f"adaptive, {t.estimator}, {t.model_structure}"

    def notices(self) -> list[str]:
        """Physics the student should be told about, e.g. a tether too heavy to lift."""
        cfg = self._config
        out = []
        h_max = climb_limit_m(cfg)
        if h_max < cfg.refs.alt_target_m:
            out.append(
                f"cannot climb above h = {h_max:.1f} m at omega_max = "
                f"{cfg.quad.omega_max_radps:.0f} rad/s (tether {cfg.tether.density_kg_per_m:g} "
                f"kg/m, target {cfg.refs.alt_target_m:g} m)")
        return out

    def params(self) -> dict[str, Any]:
        return flat_params(self._config)

    def reset(self, seed: int | None = None) -> None:
        """Back to t = 0 at rest on the ground; a new ``seed`` replaces the old one."""
        if seed is not None:
            self.seed = int(seed)
        log_compile_once()
        self._draws = StepDraws(self.seed)
        self._set_noise_scale()
        self.k = 0
        self.t_s = 0.0
        cfg = self._config
        configs = [cfg, cfg.twin_config()] if cfg.twin else [cfg]
        self._rows = [_Row(c, estimator_key(c), c.estimator.prefilter_radps, n_params(c))
                      for c in configs]
        self._changed = False  # whether set_params ran since the last step
        # Every row identifies: the frames show the fixed-gain twin's estimates too.
        (self._fp, self._ip, self._sf, self._si, self._theta, self._P, self._bx,
         self._by) = stack_flights(configs, identify=True)
        self._me = environment_state(1)
        self._work = np.zeros(engine.BUFFERS.size + engine.LIVE_BUFFERS.size)
        self._set_environment()
        self._buffers()

    @property
    def flight(self) -> FlightView:
        """The adaptive flight."""
        return FlightView(self, 0)

    @property
    def twin(self) -> FlightView | None:
        """The comparison flight, or None when the twin is off."""
        return FlightView(self, 1) if len(self._rows) > 1 else None

    def tether_nodes(self, flight: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """The tether of flight ``flight`` (0 the flight, 1 its twin) as the 3D view draws it.

        Returns
        -------
        points : numpy.ndarray, shape (k, 3)
            From the anchor to the quad's attachment, m, world frame (x north, y west, z up):
            the cable's nodes, or the straight tether's two ends.
        tensions : numpy.ndarray, shape (k - 1,)
            Each segment's tension, N (the straight tether's weight rho g l at both ends).
        """
        if not 0 <= flight < len(self._rows):
            raise ValueError("flight: must be 0 or, with the twin on, 1")
        return tether_geometry(self._fp[flight], self._ip[flight], self._sf[flight])

    def set_params(self, **changes: Any) -> SimConfig:
        """Apply flat parameter changes between steps and return the new config.

        Raises
        ------
        ValueError
            Naming the field and the reason; nothing is changed then.
        """
        new = apply_changes(self._config, changes)
        if new.sample_time_s != self._config.sample_time_s:
            raise ValueError("sample_time_s: cannot change during a run")
        saved = self._saved_state()
        try:
            self._apply(new)
        except Exception:
            # Nothing is half applied: the simulation is as it was before the call.
            self.__dict__.update(saved)
            self._link_frame()  # the restored copies of the frame and its view, linked again
            self._set_noise_scale()  # the draws' settings, from the restored config
            raise
        return new

    def _apply(self, new: SimConfig) -> None:
        """Take the validated ``new`` config between two steps, carrying the state over."""
        old = self._config
        self._config = new
        self._changed = True
        self._set_noise_scale()
        self._set_environment()
        if new.wind != old.wind:
            self._me[0, ME.alt_ref_m] = np.nan  # new coefficients at the next step
        self._configure(0, new)
        if new.twin and len(self._rows) == 1:
            # The twin starts from the adaptive flight's present state (its own copy of it),
            # then flies its own control.
            self._rows.append(self._rows[0].copy())
            for name in _ROW_ARRAYS:
                a = getattr(self, name)
                setattr(self, name, np.concatenate([a, a[:1]]))
            self._buffers()
        elif not new.twin and len(self._rows) == 2:
            del self._rows[1]
            for name in _ROW_ARRAYS:
                setattr(self, name, getattr(self, name)[:1].copy())
            self._buffers()
        if new.twin:
            self._configure(1, new.twin_config())

    def _saved_state(self) -> dict[str, Any]:
        """A copy of everything :meth:`_apply` may change, to put back if it fails."""
        saved = dict(self.__dict__)
        for name, value in saved.items():
            if isinstance(value, np.ndarray):
                saved[name] = value.copy()
        saved["_rows"] = [row.copy() for row in self._rows]
        return saved

    def step(self) -> dict[str, float]:
        """Advance one sample time and return the frame of the state at its start."""
        self._advance()
        return dict(zip(self.field_names, self._frame.tolist(), strict=True))

    def step_row(self) -> np.ndarray:
        """Like :meth:`step`, as a new float64 array in :attr:`field_names` order (no
        dictionary, no Python floats: the lab copies it into its history and serialises it as
        it is)."""
        self._advance()
        return self._frame.copy()

    def run(self, n_steps: int) -> np.ndarray:
        """``n_steps`` steps as an array of shape (n_steps, len(field_names))."""
        out = np.empty((n_steps, self._frame.size))
        for i in range(n_steps):
            self._advance()
            out[i] = self._frame
        return out

    def _advance(self) -> None:
        """One step; its frame (the state at the step's start) is left in ``_frame``."""
        k = self.k
        if self._changed:  # a new estimator key can only come with a change
            self._changed = False
            for r in range(len(self._rows)):
                self._rebuild_estimator(r)
        used_up = engine.live_step(k, self._draws.block, self._draws.cursor,
                                   self._draws.settings, self._mp, self._me, self._tables,
                                   self._fp, self._ip, self._sf, self._si, self._theta, self._P,
                                   self._bx, self._by, TRANSIENT_S, self._rec, self._work)
        if used_up:
            self._draws.refill(used_up)
        self._frame[0] = self.t_s
        self.k += 1
        self.t_s = self.k * self._config.sample_time_s

    # -- internals ----------------------------------------------------------------------------
    def _buffers(self) -> None:
        """The kernel's outputs, sized for the present rows."""
        F = len(self._rows)
        self._frame = np.full(1 + F * N_FLIGHT_FIELDS, np.nan)
        self._link_frame()

    def _link_frame(self) -> None:
        """The kernel writes each step's frames (F, 1, FRAME.size) straight into the frame's
        buffer, after its t_s."""
        self._rec = self._frame[1:].reshape(len(self._rows), 1, FRAME.size)

    def _set_environment(self) -> None:
        """References and wind settings of the present config, as the kernel's member row."""
        tables: dict[tuple[str, float, float], int] = {}
        # The Dryden filter runs even without turbulence, so that turbulence switched on
        # mid-flight is stationary at once (the filter states are dimensionless: see
        # sim_core.wind.dryden_discrete).
        self._mp = member_params(self._config, tables, filter_always=True)[None]
        self._tables = wind_tables(tables)

    def _configure(self, r: int, config: SimConfig) -> None:
        """Row ``r`` takes ``config``: new parameter rows, the state carried over."""
        row = self._rows[r]
        if config.plant != row.config.plant:
            self._switch_plant(r, config.plant)
        fp, ip = flight_params(config)
        ip[IP.identify] = 1
        old_ip = self._ip[r].copy()
        self._fp[r], self._ip[r] = fp, ip
        row.config = config
        if ip[IP.tether_model] and (not old_ip[IP.tether_model]
                                    or ip[IP.cable_nodes] != old_ip[IP.cable_nodes]):
            lay_cable(fp, ip, self._sf[r])  # straight from the anchor to the quad, at rest

    def _rebuild_estimator(self, r: int) -> None:
        """A new estimator method, structure or prefilter (set between the last step and this
        one) starts from the present estimate, so M moves on bumplessly, with a fresh P."""
        row = self._rows[r]
        key = estimator_key(row.config)
        if key == row.key:
            return
        row.key = key
        est = row.config.estimator
        if est.prefilter_radps != row.cutoff_radps:
            row.cutoff_radps = est.prefilter_radps
            self._si[r, SI.pf_started] = 0  # starts again at its next sample
        estimator_state(row.config, self._physical_estimate(r), self._sf[r], self._theta[r],
                        self._P[r])
        row.n = n_params(row.config)
        L = int(self._ip[r, IP.window])
        if self._bx.shape[2] < L:
            grown = np.zeros((len(self._rows), 4, L, 4))
            grown[:, :, :self._bx.shape[2]] = self._bx
            self._bx = grown
            grown_y = np.zeros((len(self._rows), 4, L))
            grown_y[:, :, :self._by.shape[2]] = self._by
            self._by = grown_y
        self._bx[r], self._by[r] = 0.0, 0.0
        FLIGHT_FLAGS.view(self._si[r], "window_pos")[:] = 0

    def _physical_estimate(self, r: int) -> np.ndarray:
        """Row ``r``'s estimate (-a1, -a2, b1, b2) per channel, (4, 4): the normalised state of
        the structure it was built for, times the present normalisation b0."""
        b0 = FLIGHT_PARAMS.view(self._fp[r], "b0")
        theta_n = self._theta[r]
        if self._rows[r].n == 4:
            return theta_n * np.stack([np.ones(4), np.ones(4), b0, b0], axis=1)
        return np.concatenate([_A_KNOWN, theta_n[:, :2] * np.stack([b0, b0], axis=1)], axis=1)

    def _switch_plant(self, r: int, plant: str) -> None:
        """Carry row ``r``'s state across a plant change, so a switch mid-flight is continuous.

        The linear plant has no horizontal motion (its frames show it over the anchor): the
        nonlinear plant's horizontal position and velocity wait in its state meanwhile, so a
        switch there and back changes nothing.
        """
        sf = self._sf[r]
        y, ydot = FLIGHT_STATE.view(sf, "y"), FLIGHT_STATE.view(sf, "ydot")
        x = FLIGHT_STATE.view(sf, "x")
        # A diverged state has no counterpart (the trigonometry of inf raises): it stays
        # diverged, and the flight reports its NaN fault.
        if plant == "nonlinear" and not (np.isfinite(y).all() and np.isfinite(ydot).all()):
            x[:] = np.nan
        elif plant == "linear" and not np.isfinite(x).all():
            y[:], ydot[:] = np.nan, np.nan
        elif plant == "nonlinear":
            phi, theta, psi = y[:3].tolist()
            # Invert eq. 2 for the body rates.
            p, q, rr = np.linalg.solve(euler_rate_matrix(phi, theta), ydot[:3]).tolist()
            x[2], x[5] = -y[3], -ydot[3]
            x[6:] = [phi, theta, psi, p, q, rr]
        else:
            _, _, d, _, _, vd, phi, theta, psi, p, q, rr = x.tolist()
            y[:] = [phi, theta, psi, -d]
            ydot[:] = np.append(euler_rate_matrix(phi, theta) @ [p, q, rr], -vd)

    def _set_noise_scale(self) -> None:
        """Amplitude of each channel's uniform sensor noise: +-noise_deg on angles, metres on alt."""
        cfg = self._config
        self._draws.configure(noise_amplitudes(cfg), dither_amplitudes(cfg),
                              max(1, round(cfg.dither.period_s / cfg.sample_time_s)))


class StepDraws:
    """The live lab's random draws: sensor noise, the wind filter's white noise and the PRBS
    dither, from the three streams of one seed (:func:`rows.random_streams`).

    Each stream is drawn :data:`DRAW_BLOCK` rows at a time into its columns of :attr:`block`
    (:data:`sim_core.layout.LIVE_DRAWS`), which gives the same values as drawing them one by
    one; the compiled :func:`sim_core.engine.live_step` takes each step's rows, scales them by
    :attr:`settings` (the amplitudes, read at every step) and says when a block is used up. The
    dither's signs are drawn whatever its amplitude, so switching it on does not shift any other
    stream.
    """

    def __init__(self, seed: int) -> None:
        self._rngs = random_streams(seed)  # noise, wind, dither
        self.block = np.empty((DRAW_BLOCK, LIVE_DRAWS.size))
        self.cursor = np.zeros(LIVE_CURSOR.size, dtype=np.int64)
        self.settings = np.zeros(LIVE_SETTINGS.size)
        self.refill(0b111)

    def refill(self, used_up: int) -> None:
        """The next blocks of the streams in the bit mask ``used_up`` (1 noise, 2 wind, 4
        dither), as :func:`sim_core.engine.live_step` returns it."""
        noise_rng, wind_rng, dither_rng = self._rngs
        if used_up & 1:
            LIVE_DRAWS.view(self.block, "noise")[:] = noise_rng.uniform(-1.0, 1.0,
                                                                        size=(DRAW_BLOCK, 4))
            self.cursor[LC.noise] = 0
        if used_up & 2:
            LIVE_DRAWS.view(self.block, "normals")[:] = wind_rng.standard_normal(
                (DRAW_BLOCK, DRAWS_PER_STEP))
            self.cursor[LC.normals] = 0
        if used_up & 4:
            LIVE_DRAWS.view(self.block, "dither")[:] = dither_rng.random((DRAW_BLOCK, 4))
            self.cursor[LC.dither] = 0

    def configure(self, noise_scale: np.ndarray, dither_amps: np.ndarray,
                  dither_period: int) -> None:
        """The noise's and the dither's amplitudes and the dither's period (steps), from the next
        step; a new period takes effect at the next sign."""
        LIVE_SETTINGS.view(self.settings, "noise_scale")[:] = noise_scale
        LIVE_SETTINGS.view(self.settings, "dither_amps")[:] = dither_amps
        self.cursor[LC.dither_period] = dither_period


__all__ = ["FlightView", "Simulation", "StepDraws"]
