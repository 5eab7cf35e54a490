"""The simulation: one adaptive flight, optionally a fixed-gain twin in lockstep, one environment.

The environment (references, wind, sensor noise) is computed once per step and handed to every
flight, so the adaptive flight and its fixed-gain twin meet identical disturbances. Parameter
changes arrive through :meth:`Simulation.set_params` and are applied between steps.
"""

from __future__ import annotations

import copy
import logging
import math
from typing import Any

import numpy as np

from .controller import PIDA, adaptive_gain
from .estimator import Prefilter, rls_update_batch
from .integrators import integrate
from .linear_plant import horizontal_accel_ned, model_b1, step_channels
from .params import SimConfig, apply_changes, flat_params, validate
from .quadrotor import (
    gain_coefficients,
    hover_speed_radps,
    linear_gains,
    mix_with_priority,
    quad_dynamics,
    static_plant_constants,
    with_wind,
)
from .references import reference_values
from .rotations import euler_rate_matrix
from .telemetry import (
    FAULT_ATTITUDE,
    FAULT_GROUND,
    FAULT_NAN,
    FAULT_SATURATION,
    field_names,
    schema_dicts,
)
from .tether import carried_mass_kg, tether_force_N, tether_length_m
from .wind import Wind

log = logging.getLogger(__name__)

NOISE_BLOCK = 256


class Flight:
    """One controlled vehicle: plant state, per-channel estimators, PID-A and adaptive gains."""

    def __init__(self, config: SimConfig, *, adaptive: bool) -> None:
        self.adaptive_override = adaptive
        self.config = config
        self.T = config.sample_time_s
        self.ctrl = PIDA(config.gains, self.T)
        self._derive(config)
        self.reset()

    # -- configuration -----------------------------------------------------------------------
    def configure(self, config: SimConfig) -> None:
        """Take a new config between steps; the flight's state carries over."""
        if config.plant != self.config.plant:
            self._switch_plant(config.plant)
        self.config = config
        self.ctrl.configure(config.gains)
        self._derive(config)

    def _derive(self, config: SimConfig) -> None:
        """Constants that follow from the parameters alone: computed here, not every step."""
        quad, tether = config.quad, config.tether
        self._gain_coef = gain_coefficients(quad)
        # 1/K at the tetherless mass m0: the model value the fixed-gain flight uses.
        self.M_nominal = 1.0 / linear_gains(quad.mass0_kg, quad, self._gain_coef)
        self._plant_static = static_plant_constants(
            quad, tether.density_kg_per_m, (tether.anchor_x_m, -tether.anchor_y_m)
        )

    @property
    def adaptive(self) -> bool:
        return self.adaptive_override and self.config.estimator.adaptive

    def reset(self) -> None:
        cfg = self.config
        # Linear plant: outputs (roll, pitch, yaw, alt) and rates; horizontal NED position/velocity.
        self.y = np.zeros(4)
        self.ydot = np.zeros(4)
        self.horiz = np.zeros(4)  # north, east, v_north, v_east
        # Nonlinear plant: 12-state NED vector (see quad_dynamics).
        self.x = [0.0] * 12
        b1_0 = model_b1(linear_gains(cfg.quad.mass0_kg, cfg.quad), self.T)
        self.theta = np.stack([np.array([2.0, -1.0, b, b]) for b in b1_0])
        self.P = np.stack([cfg.estimator.p0 * np.eye(4) for _ in range(4)])
        self.M = self.M_nominal
        # Regressors of eq. 15 per channel (rows): y(k-1), y(k-2), u(k-1), u(k-2), prefiltered.
        self.X = np.zeros((4, 4))
        self.prefilter = Prefilter(cfg.estimator.prefilter_radps, self.T, (2, 4))
        self._id_buf = np.zeros((2, 4))
        # Samples touched by saturation or ground contact break the linear model; with the
        # prefilter their effect lingers for a few filter time constants.
        wc = cfg.estimator.prefilter_radps
        self.hold_steps = 2 + (math.ceil(4.0 / (wc * self.T)) if wc > 0 else 0)
        self.freeze_left = [0, 0, 0, 0]
        self.clipped_prev = [False] * 4
        self.k = 0
        self.ctrl.reset()
        self.u_last = np.zeros(4)
        self.omega = np.full(4, hover_speed_radps(cfg.quad.mass0_kg, cfg.quad))

    def _switch_plant(self, plant: str) -> None:
        """Carry the state across a plant change, so a switch mid-flight is continuous."""
        if plant == "nonlinear":
            phi, theta, psi = self.y[:3].tolist()
            # Invert eq. 2 for the body rates.
            p, q, r = np.linalg.solve(euler_rate_matrix(phi, theta), self.ydot[:3]).tolist()
            n, e, vn, ve = self.horiz.tolist()
            self.x = [n, e, -self.y[3], vn, ve, -self.ydot[3], phi, theta, psi, p, q, r]
        else:
            n, e, d, vn, ve, vd, phi, theta, psi, p, q, r = self.x
            self.y = np.array([phi, theta, psi, -d])
            self.ydot = np.append(euler_rate_matrix(phi, theta) @ [p, q, r], -vd)
            self.horiz = np.array([n, e, vn, ve])

    # -- one control step ---------------------------------------------------------------------
    def outputs(self) -> np.ndarray:
        """True roll, pitch, yaw (rad) and altitude (m)."""
        if self.config.plant == "linear":
            return self.y.copy()
        x = self.x
        return np.array([x[6], x[7], x[8], -x[2]])

    def geometry(self) -> tuple[float, float, float, float, float, float]:
        """Position and velocity in the z-up world frame (x north, y west, z up)."""
        if self.config.plant == "linear":
            n, e, vn, ve = self.horiz.tolist()
            return n, -e, float(self.y[3]), vn, -ve, float(self.ydot[3])
        x = self.x
        return x[0], -x[1], -x[2], x[3], -x[4], -x[5]

    def step(
        self, refs: np.ndarray, noise: np.ndarray, wind_zup: np.ndarray, out: list[float]
    ) -> None:
        """Measure, identify, control and advance the plant by one sample; append the frame."""
        cfg = self.config
        quad, T, est = cfg.quad, self.T, cfg.estimator
        rho = cfg.tether.density_kg_per_m
        linear = cfg.plant == "linear"
        y_true = self.outputs()
        px, py, pz, vx, vy, vz = self.geometry()
        length = tether_length_m(px - cfg.tether.anchor_x_m, py - cfg.tether.anchor_y_m, pz)
        # Eq. 24: the linear plant uses the altitude as the paper does; the nonlinear plant carries
        # the paid-out tether, the straight line to the anchor (the same over the anchor).
        mass = carried_mass_kg(quad.mass0_kg, rho, pz if linear else length)
        K = linear_gains(mass, quad, self._gain_coef)
        y_meas = y_true + noise
        finite = math.isfinite(float(y_true.sum())) and (linear or math.isfinite(sum(self.x)))

        # Identification, eqs. 14-19, on prefiltered data: regress y(k) on y(k-1), y(k-2),
        # u(k-1), u(k-2). The filter's rows lag together, so y_id(k) pairs with u_id(k-1).
        X = self.X
        if finite:
            buf = self._id_buf
            buf[0] = y_meas
            buf[1] = self.u_last
            y_id, u_id_prev = self.prefilter(buf)
        else:
            y_id, u_id_prev = y_meas, self.u_last
        X[:, 3] = X[:, 2]
        X[:, 2] = u_id_prev
        frozen = self.freeze_left
        active_list = [finite and f == 0 for f in frozen]
        if self.k >= 2 and any(active_list):
            active = np.array(active_list)
            trace_max = est.covariance_trace_max if est.forgetting < 1.0 else np.inf
            self.theta, self.P = rls_update_batch(
                self.theta, self.P, X, y_id, active, est.forgetting, trace_max
            )
        X[:, 1] = X[:, 0]
        X[:, 0] = y_id

        # Adaptive gain M from the identified numerator (the paper's 0.0002 / b1).
        M_nom = self.M_nominal
        if self.adaptive and self.k * T >= est.adapt_after_s:
            th = self.theta
            b_hat = th[:, 2] if est.gain_source == "b1" else 0.5 * (th[:, 2] + th[:, 3])
            self.M = adaptive_gain(b_hat, self.M, M_nom, est.M_band, T, est.M_slew_per_s)
        else:
            self.M = M_nom

        # PID-A, eq. 23, u = Gc M.
        error = refs - y_meas if finite else np.zeros(4)
        if any(self.clipped_prev):
            hold = np.array(self.clipped_prev) & (np.sign(error) == np.sign(self.u_last))
        else:
            hold = self.clipped_prev
        u_cmd = self.ctrl.update(error, hold) * self.M
        if not math.isfinite(float(u_cmd.sum())):
            u_cmd = np.zeros(4)

        # Mixer and motor limits. The linear plant sits at the hover trim of its true mass; the
        # nonlinear controller trims at the mass the winch reports (m0 + rho h_measured), tilted.
        if linear:
            omega_trim = hover_speed_radps(mass, quad)
        else:
            tilt = max(math.cos(y_meas[0]) * math.cos(y_meas[1]), 0.5) if finite else 1.0
            m_est = carried_mass_kg(quad.mass0_kg, rho, float(y_meas[3]) if finite else 0.0)
            omega_trim = hover_speed_radps(m_est, quad) / math.sqrt(tilt)
        omega, u = mix_with_priority(omega_trim, u_cmd, quad.omega_min_radps, quad.omega_max_radps)
        saturated = u is not u_cmd  # the mixer hands back u_cmd itself when nothing had to give
        clipped = (u != u_cmd).tolist() if saturated else [False] * 4

        # Plant.
        ground = False
        wx, wy, wz = float(wind_zup[0]), float(wind_zup[1]), float(wind_zup[2])
        if linear:
            rx, ry, rz = wx - vx, wy - vy, wz - vz
            drag = (0.5 * quad.air_density_kg_per_m3 * quad.drag_area_m2
                    * math.sqrt(rx * rx + ry * ry + rz * rz) / mass)
            accel = K * u
            accel[3] += drag * rz
            self.y, self.ydot = step_channels(self.y, self.ydot, accel, T)
            an, ae = horizontal_accel_ned(y_true[0], y_true[1], y_true[2], quad.g_mps2)
            an += drag * rx
            ae -= drag * ry
            n, e, vn, ve = self.horiz.tolist()
            n, vn = step_channels(n, vn, an, T)
            e, ve = step_channels(e, ve, ae, T)
            self.horiz = np.array([n, e, vn, ve])
            if self.y[3] < 0.0:
                self.y[3] = 0.0
                self.ydot[3] = max(self.ydot[3], 0.0)
                ground = True
        else:
            p = with_wind(self._plant_static, (wx, -wy, -wz))
            n_sub = cfg.physics_substeps
            try:
                self.x = integrate(quad_dynamics, 0.0, self.x, omega.tolist(), p, T / n_sub, n_sub)
            except (ValueError, OverflowError, ZeroDivisionError):
                # A diverged state (inf in a trig function) is a fault to report, not a crash.
                self.x = [math.nan] * 12
            if self.x[2] > 0.0:
                self.x[2] = 0.0
                self.x[5] = min(self.x[5], 0.0)
                ground = True

        fault = 0
        if not finite:
            fault |= FAULT_NAN
        if saturated:
            fault |= FAULT_SATURATION
        if ground:
            fault |= FAULT_GROUND
        if abs(y_true[0]) > math.pi / 2 or abs(y_true[1]) > math.pi / 2:
            fault |= FAULT_ATTITUDE

        self.freeze_left = [
            self.hold_steps if c else max(f - 1, 0) for f, c in zip(frozen, clipped, strict=True)
        ]
        if ground:
            self.freeze_left[3] = self.hold_steps
        self.clipped_prev = clipped
        self.u_last = u
        self.omega = omega
        self.k += 1

        out += (mass, length, rho, tether_force_N(rho, length, quad.g_mps2))
        yt, rf, ym, uu = y_true.tolist(), refs.tolist(), y_meas.tolist(), u.tolist()
        th = self.theta.tolist()
        b1m = model_b1(K, T).tolist()
        Ms = self.M.tolist()
        Mi = (1.0 / K).tolist()
        for c in range(4):
            tc = th[c]
            out += (yt[c], rf[c], ym[c], uu[c], -tc[0], -tc[1], tc[2], tc[3], b1m[c], Ms[c], Mi[c])
        out += omega.tolist()
        out += (px, py, pz, vx, vy, vz, wx, wy, wz, float(fault))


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
        return schema_dicts(self._config.twin)

    def params(self) -> dict[str, Any]:
        return flat_params(self._config)

    def reset(self, seed: int | None = None) -> None:
        """Back to t = 0 at rest on the ground; a new ``seed`` replaces the old one."""
        if seed is not None:
            self.seed = int(seed)
        noise_ss, wind_ss = np.random.SeedSequence(self.seed).spawn(2)
        self._rng_noise = np.random.default_rng(noise_ss)
        self.wind = Wind(self._config.wind, self._config.sample_time_s,
                         np.random.default_rng(wind_ss))
        self._noise_block = np.empty((0, 4))
        self._set_noise_scale()
        self._noise_pos = 0
        self.k = 0
        self.t_s = 0.0
        self.flight = Flight(self._config, adaptive=True)
        self.twin = Flight(self._config, adaptive=False) if self._config.twin else None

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
        old = self._config
        self._config = new
        self._set_noise_scale()
        if new.wind != old.wind:
            self.wind.set_params(new.wind)
        self.flight.configure(new)
        if new.twin and self.twin is None:
            # The twin starts from the adaptive flight's present state, with adaptation off.
            self.twin = copy.deepcopy(self.flight)
            self.twin.adaptive_override = False
        elif not new.twin:
            self.twin = None
        if self.twin is not None:
            self.twin.configure(new)
        return new

    def step(self) -> dict[str, float]:
        """Advance one sample time and return the frame of the state at its start."""
        return dict(zip(self.field_names, self.step_row(), strict=True))

    def step_row(self) -> list[float]:
        """Like :meth:`step`, as a list in :attr:`field_names` order (no dictionary)."""
        cfg = self._config
        t = self.t_s
        refs = reference_values(t, cfg.refs)
        wind = self.wind.step(t, max(float(refs[3]), 0.0))
        noise = self._next_noise() * self._noise_scale
        row: list[float] = [t]
        self.flight.step(refs, noise, wind, row)
        if self.twin is not None:
            self.twin.step(refs, noise, wind, row)
        self.k += 1
        self.t_s = self.k * cfg.sample_time_s
        return row

    def run(self, n_steps: int) -> np.ndarray:
        """``n_steps`` steps as an array of shape (n_steps, len(field_names))."""
        return np.array([self.step_row() for _ in range(n_steps)], dtype=float)

    # -- internals ----------------------------------------------------------------------------
    def _set_noise_scale(self) -> None:
        """Amplitude of each channel's uniform sensor noise: +-noise_deg on angles, metres on alt."""
        cfg = self._config
        self._noise_scale = np.array([math.radians(cfg.noise_deg)] * 3 + [cfg.noise_alt_m])

    def _next_noise(self) -> np.ndarray:
        """Uniform white noise in [-1, 1) per channel; drawn in blocks, same stream as one by one."""
        if self._noise_pos >= len(self._noise_block):
            self._noise_block = self._rng_noise.uniform(-1.0, 1.0, size=(NOISE_BLOCK, 4))
            self._noise_pos = 0
        v = self._noise_block[self._noise_pos]
        self._noise_pos += 1
        return v


__all__ = ["Flight", "Simulation"]
