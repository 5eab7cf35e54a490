"""The plain, slow reference of the engine: one flight and its twin stepped in Python.

This is the lab's simulation as it was before the compiled kernel became the engine, kept for
the tests alone: :class:`ReferenceSimulation` steps each flight with numpy and plain floats, one
function per physical concern (sim_core's dynamics, mixer, PID-A, estimator functions, wind), and
the engine (``sim_core.Simulation``, the batch of ``sim_core.batch``) must give its bits, also
across every mid-run parameter change. The models are :mod:`reference_models`' plain ones.
:func:`fly_metrics_reference` is the batch's reference.
"""

from __future__ import annotations

import copy
import logging
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from reference_models import (
    PIDA,
    Prefilter,
    Wind,
    adaptive_gain,
    carried_mass_kg,
    integrate,
    mix_with_priority,
    quad_dynamics,
    reference_values,
    static_plant_constants,
    step_channels,
    step_pinned_altitude,
    tether_force_N,
    tether_length_m,
    with_wind,
)

from sim_core.batch import (
    TRACE_EVERY,
    TRACE_SIGNALS,
    _empty_columns,
    member_config,
)
from sim_core.cable import attached_mass_kg, cable_init, cable_step, cable_work
from sim_core.estimator import (
    WindowBuffer,
    estimator_update,
    window_buffer,
)
from sim_core.linear_plant import model_b1
from sim_core.params import CHANNELS, SimConfig, apply_changes, validate
from sim_core.quadrotor import (
    gain_coefficients,
    hover_speed_radps,
    linear_gains,
)
from sim_core.rotations import R_world_body as rotation_world_body
from sim_core.rotations import euler_rate_matrix
from sim_core.rows import (
    M_limits,
    cable_row,
    dither_amplitudes,
    initial_covariance,
    noise_amplitudes,
    random_streams,
)
from sim_core.summary import summarize
from sim_core.telemetry import (
    FAULT_ATTITUDE,
    FAULT_BAND,
    FAULT_GROUND,
    FAULT_NAN,
    FAULT_SATURATION,
    FLIGHT_INDEX,
    TWIN_PREFIX,
    field_names,
)

log = logging.getLogger(__name__)


# Offsets of the flight's telemetry fields, by name (telemetry.FLIGHT_FIELDS is the one order).
N_FLIGHT_FIELDS = len(FLIGHT_INDEX)
F_MASS, F_LENGTH, F_RHO, F_FORCE, F_FAULT = (FLIGHT_INDEX[n] for n in (
    "mass_kg", "tether_length_m", "tether_density_kg_per_m", "tether_force_N", "fault"))
F_OMEGA = tuple(FLIGHT_INDEX[f"omega_{i}_radps"] for i in range(1, 5))
F_GEOMETRY = tuple(FLIGHT_INDEX[n] for n in (
    "x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps", "wind_x_mps", "wind_y_mps", "wind_z_mps"))
#: Per channel, each signal's offset: the templates are telemetry's, the names filled here.
CHANNEL_INDEX: tuple[dict[str, int], ...] = tuple(
    {"y": FLIGHT_INDEX[ch], "ref": FLIGHT_INDEX[f"{ch}_ref"], "meas": FLIGHT_INDEX[f"{ch}_meas"],
     "u": FLIGHT_INDEX[f"u_{ch}"], "a1": FLIGHT_INDEX[f"a1_{ch}"], "a2": FLIGHT_INDEX[f"a2_{ch}"],
     "b1": FLIGHT_INDEX[f"b1_{ch}"], "b2": FLIGHT_INDEX[f"b2_{ch}"],
     "b1_model": FLIGHT_INDEX[f"b1_model_{ch}"], "M": FLIGHT_INDEX[f"M_{ch}"],
     "M_ideal": FLIGHT_INDEX[f"M_ideal_{ch}"], "trace_P": FLIGHT_INDEX[f"trace_P_{ch}"],
     "residual": FLIGHT_INDEX[f"residual_{ch}"], "band_hit": FLIGHT_INDEX[f"band_hit_{ch}"],
     "frozen": FLIGHT_INDEX[f"frozen_{ch}"]}
    for ch in CHANNELS)
#: Normalised initial estimates: arx4 (-a1, -a2, b1/b0, b2/b0) = (2, -1, 1, 1); known-a (1, 1).
THETA0_ARX4 = np.array([2.0, -1.0, 1.0, 1.0])
THETA0_KNOWN_A = np.array([1.0, 1.0])
_A_KNOWN = np.tile([2.0, -1.0], (4, 1))  # (-a1, -a2) of the double integrator, per channel


class ReferenceFlight:
    """One controlled vehicle: plant state, per-channel estimators, PID-A and adaptive gains."""

    def __init__(self, config: SimConfig, *, adaptive: bool = True) -> None:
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
        if self._cable and self.cable_nodes != config.tether.nodes:
            self._lay_cable()
        # The estimate is kept normalised: in physical units it follows the new normalisation.
        self._theta_from_normalised()

    def _derive(self, config: SimConfig) -> None:
        """Constants that follow from the parameters alone: computed here, not every step."""
        quad, tether = config.quad, config.tether
        self._gain_coef = gain_coefficients(quad)
        # 1/K at the tetherless mass m0: the model value the fixed-gain flight uses.
        self.M_nominal = 1.0 / linear_gains(quad.mass0_kg, quad, self._gain_coef)
        self._plant_static = static_plant_constants(
            quad, tether.density_kg_per_m, (tether.anchor_x_m, -tether.anchor_y_m)
        )
        self._M_min, self._M_max = M_limits(config)
        self._cable = config.plant == "nonlinear" and tether.model == "cable"
        self._cp = cable_row(config)
        # The regression runs on normalised parameters (-a1, -a2, b1/b0, b2/b0), b0 the model's
        # b1 at m0, so that one P0, Q or EFRA bound fits every channel (b is ~1e-4 in rad, ~2e-6
        # in m); theta = theta_n * scale.
        self._b0 = model_b1(1.0 / self.M_nominal, self.T)
        self._scale4 = np.stack([np.ones(4), np.ones(4), self._b0, self._b0], axis=1)
        self._scale2 = np.stack([self._b0, self._b0], axis=1)
        est = config.estimator
        noise = np.array([math.radians(config.noise_deg)] * 3 + [config.noise_alt_m])
        # The Kalman estimator's covariances, public as filterpy's R and Q (the batch engine
        # reads them). R, the equation-error variance (c,): kalman_r times the (uniform) sensor
        # noise variance, floored so a noiseless run does not divide by zero. Q (n,): the
        # parameters' random walk per step, in normalised units.
        self.kalman_R = est.kalman_r * np.maximum(noise, 1e-5) ** 2 / 3.0
        q = np.array([est.kalman_q_a] * 2 + [est.kalman_q_b] * 2) ** 2 * self.T
        self.kalman_Q = q if est.model_structure == "arx4" else q[2:]

    @property
    def adaptive(self) -> bool:
        return self.adaptive_override and self.config.estimator.adaptive

    def reset(self) -> None:
        # Linear plant: outputs (roll, pitch, yaw, alt) and rates; horizontal NED position/velocity.
        self.y = np.zeros(4)
        self.ydot = np.zeros(4)
        # Nonlinear plant: 12-state NED vector (see quad_dynamics).
        self.x = [0.0] * 12
        # The motors' lag: the linear plant's channel inputs, the nonlinear plant's rotor speeds.
        self.u_motor = np.zeros(4)
        self.rotor = np.zeros(4)
        self.cable_nodes = 0
        self._lay_cable()
        b1_0 = self._b0
        self._init_estimator(np.stack([np.array([2.0, -1.0, b, b]) for b in b1_0]))
        self.M = self.M_nominal
        self.band_hit = [False] * 4
        # Regressors of eq. 15 per channel (rows): y(k-1), y(k-2), u(k-1), u(k-2), prefiltered.
        self.X = np.zeros((4, 4))
        self._init_prefilter()
        self._id_buf = np.zeros((2, 4))
        self.freeze_left = [0, 0, 0, 0]
        self.clipped_prev = [False] * 4
        self.k = 0
        self.ctrl.reset()
        self.u_last = np.zeros(4)

    def _lay_cable(self) -> None:
        """The cable straight from the anchor to the quad, at rest (when it is the model)."""
        self.cable_force = np.zeros(3)
        if not self._cable:
            self.cable_nodes = 0
            return
        n = self.config.tether.nodes
        self.cable_nodes = n
        self.cable_pos, self.cable_vel = np.zeros((n + 1, 3)), np.zeros((n + 1, 3))
        quad = np.array(self.x[:3], dtype=float)
        self.paid_out = cable_init(self.cable_pos, self.cable_vel, n, self._cp, quad)
        self._cable_work = cable_work(n)

    def _init_prefilter(self) -> None:
        wc = self.config.estimator.prefilter_radps
        self.prefilter_cutoff = wc
        self.prefilter = Prefilter(wc, self.T, (2, 4))
        # Samples touched by saturation or ground contact break the linear model; with the
        # prefilter their effect lingers for a few filter time constants.
        self.hold_steps = 2 + (math.ceil(4.0 / (wc * self.T)) if wc > 0 else 0)

    @staticmethod
    def _estimator_key(config: SimConfig) -> tuple[Any, ...]:
        """The settings an estimator's state is built for; a change rebuilds the state."""
        e = config.estimator
        return (e.estimator, e.model_structure, e.window_length, e.prefilter_radps,
                e.nlms_step if e.estimator == "nlms" else None)

    def _init_estimator(self, theta: np.ndarray) -> None:
        """Estimator state for the configured method and structure, starting from ``theta``.

        Parameters
        ----------
        theta : numpy.ndarray, shape (4, 4)
            The present estimate (-a1, -a2, b1, b2) per channel, in physical units.
        """
        est = self.config.estimator
        b0 = self._b0
        if est.model_structure == "arx4":
            self._n = 4
            theta_n = theta / np.stack([np.ones(4), np.ones(4), b0, b0], axis=1)
        else:
            self._n = 2
            theta_n = theta[:, 2:] / b0[:, None]
        bad = ~np.isfinite(theta_n).all(axis=1)
        theta_n[bad] = THETA0_ARX4 if self._n == 4 else THETA0_KNOWN_A
        self.theta_n = theta_n
        self._theta_prior = theta_n.copy()
        n = self._n
        p_init = initial_covariance(est)
        self.P = np.stack([p_init * np.eye(n) for _ in range(4)])
        self.window: WindowBuffer | None = (
            window_buffer(4, n, est.window_length) if est.estimator == "window" else None)
        self.residual = np.zeros(4)
        self._est_key = self._estimator_key(self.config)
        self._est_params = self.config.estimator  # the frozen object the key was read from
        self._theta_from_normalised()

    def _theta_from_normalised(self) -> None:
        """Physical (-a1, -a2, b1, b2) per channel from the normalised estimate."""
        if self._n == 4:
            self.theta = self.theta_n * self._scale4
        else:
            self.theta = np.concatenate([_A_KNOWN, self.theta_n * self._scale2], axis=1)

    def _identify(self, X: np.ndarray, y_id: np.ndarray, active: np.ndarray) -> None:
        """One update of the configured estimator on the regressors of eq. 15."""
        est = self.config.estimator
        if self._n == 4:
            Xn = X * self._scale4
            yn = y_id
        else:
            # known-a: y(k) - 2 y(k-1) + y(k-2) = b1 u(k-1) + b2 u(k-2).
            Xn = X[:, 2:] * self._scale2
            yn = y_id - 2.0 * X[:, 0] + X[:, 1]
        step, window = estimator_update(est, self.theta_n, self.P, Xn, yn, active,
                                        kalman_Q=self.kalman_Q, kalman_R=self.kalman_R,
                                        window=self.window, theta_prior=self._theta_prior)
        if window is not None:
            self.window = window
        self.theta_n, self.P, self.residual = step.theta, step.P, step.residual
        self._theta_from_normalised()

    def _switch_plant(self, plant: str) -> None:
        """Carry the state across a plant change, so a switch mid-flight is continuous."""
        if plant == "nonlinear" and not (np.isfinite(self.y).all() and np.isfinite(self.ydot).all()):
            self.x = [math.nan] * 12  # a diverged state stays diverged
        elif plant == "linear" and not np.isfinite(self.x).all():
            self.y, self.ydot = np.full(4, math.nan), np.full(4, math.nan)
        elif plant == "nonlinear":
            phi, theta, psi = self.y[:3].tolist()
            # Invert eq. 2 for the body rates; the horizontal state waited in x meanwhile.
            p, q, r = np.linalg.solve(euler_rate_matrix(phi, theta), self.ydot[:3]).tolist()
            n, e, _, vn, ve = self.x[:5]
            self.x = [n, e, -self.y[3], vn, ve, -self.ydot[3], phi, theta, psi, p, q, r]
        else:
            _, _, d, _, _, vd, phi, theta, psi, p, q, r = self.x
            self.y = np.array([phi, theta, psi, -d])
            self.ydot = np.append(euler_rate_matrix(phi, theta) @ [p, q, r], -vd)

    # -- one control step ---------------------------------------------------------------------
    def outputs(self) -> np.ndarray:
        """True roll, pitch, yaw (rad) and altitude (m)."""
        if self.config.plant == "linear":
            return self.y.copy()
        x = self.x
        return np.array([x[6], x[7], x[8], -x[2]])

    def geometry(self) -> tuple[float, float, float, float, float, float]:
        """Position and velocity in the z-up world frame (x north, y west, z up)."""
        if self.config.plant == "linear":  # held over the anchor
            t = self.config.tether
            return t.anchor_x_m, t.anchor_y_m, float(self.y[3]), 0.0, 0.0, float(self.ydot[3])
        x = self.x
        return x[0], -x[1], -x[2], x[3], -x[4], -x[5]

    def _lag(self, state: str, command: np.ndarray, tau_s: float) -> np.ndarray:
        """The motors' first-order lag over one step: the response's mean over the step to the
        held ``command``; its end value is kept as the state."""
        if tau_s <= 0.0:
            setattr(self, state, np.array(command, dtype=float))
            return command
        start = getattr(self, state) - command
        decay = math.exp(-self.T / tau_s)
        setattr(self, state, command + start * decay)
        return command + start * (tau_s / self.T * (1.0 - decay))

    def _step_cable(self, omega: np.ndarray, wind_ned: tuple[float, float, float]
                    ) -> dict[str, float]:
        """The cable over the step (sim_core.cable), the quad's end integrated with it; the
        force and mass the quad's dynamics hold over the step."""
        x, q, t = self.x, self.config.quad, self.config.tether
        R = rotation_world_body(x[6], x[7], x[8]).tolist()
        r = (t.attach_x_m, t.attach_y_m, t.attach_z_m)
        wr = (x[10] * r[2] - x[11] * r[1], x[11] * r[0] - x[9] * r[2], x[9] * r[1] - x[10] * r[0])
        n = self.cable_nodes
        m = attached_mass_kg(q.mass0_kg, n, self._cp, self.paid_out)
        thrust = q.thrust_coeff_N_s2 * float(
            omega[0] ** 2 + omega[1] ** 2 + omega[2] ** 2 + omega[3] ** 2)
        # The attachment's position and velocity (r and omega x r rotated to the world), and
        # every other force on the quad over its mass (thrust and weight).
        pos = [x[a] + R[a][0] * r[0] + R[a][1] * r[1] + R[a][2] * r[2] for a in range(3)]
        vel = [x[3 + a] + R[a][0] * wr[0] + R[a][1] * wr[1] + R[a][2] * wr[2] for a in range(3)]
        acc = [(-R[a][2] * thrust + (q.mass0_kg * q.g_mps2 if a == 2 else 0.0)) / m
               for a in range(3)]
        fx, fy, fz, _, self.paid_out, _ = cable_step(
            self.cable_pos, self.cable_vel, n, self._cp, np.array(pos), np.array(vel),
            np.array(wind_ned), self.T, 2, self.paid_out, m, np.array(acc), self._cable_work)
        self.cable_force = np.array([fx, fy, fz])
        return {"cable": True, "cable_n_N": fx, "cable_e_N": fy, "cable_d_N": fz,
                "cable_mass_kg": m, "attach_x_m": r[0], "attach_y_m": r[1], "attach_z_m": r[2]}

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
        if self._cable:
            # The weight the rotors carry: m0 and the cable's pull down.
            length = self.paid_out
            mass = quad.mass0_kg + max(float(self.cable_force[2]), 0.0) / quad.g_mps2
            pull = float(np.sqrt((self.cable_force ** 2).sum()))
        else:
            # Eq. 24: the straight tether, the line to the anchor (h over it).
            length = tether_length_m(px - cfg.tether.anchor_x_m, py - cfg.tether.anchor_y_m, pz)
            mass = carried_mass_kg(quad.mass0_kg, rho, length)
            pull = tether_force_N(rho, length, quad.g_mps2)
        K = linear_gains(mass, quad, self._gain_coef)
        y_meas = y_true + noise
        finite = math.isfinite(float(y_true.sum())) and (linear or math.isfinite(sum(self.x)))

        # Parameters are frozen: only a new estimator object can carry a new key (not every step).
        if cfg.estimator is not self._est_params:
            self._est_params = cfg.estimator
            if self._est_key != self._estimator_key(cfg):
                # A new estimator, structure or prefilter (set between the last step and this
                # one) starts from the present estimate, so M moves on bumplessly, with a fresh P.
                if est.prefilter_radps != self.prefilter_cutoff:
                    self._init_prefilter()
                self._init_estimator(self.theta)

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
        active_list = [finite and f == 0 and self.k >= 2 for f in frozen]
        if any(active_list):
            self._identify(X, y_id, np.array(active_list))
        X[:, 1] = X[:, 0]
        X[:, 0] = y_id

        # Adaptive gain M from the identified numerator (the paper's 0.0002 / b1).
        M_nom = self.M_nominal
        if self.adaptive and self.k * T >= est.adapt_after_s:
            th = self.theta
            b_hat = th[:, 2] if est.gain_source == "b1" else 0.5 * (th[:, 2] + th[:, 3])
            self.M = adaptive_gain(b_hat, self.M, self._M_min, self._M_max, T,
                                   est.M_slew_per_s)
            # The band is the last resort: say so whenever it, not the estimate, sets M.
            at_low = self._M_min * (1 + 1e-12) >= self.M
            at_high = self._M_max * (1 - 1e-12) <= self.M
            self.band_hit = (at_low | at_high).tolist()
        else:
            self.M = M_nom
            self.band_hit = [False] * 4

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
            omega_trim = math.sqrt(m_est * quad.g_mps2 / (4.0 * quad.thrust_coeff_N_s2) / tilt)
        lo, hi = quad.omega_min_radps, quad.omega_max_radps
        omega, u = mix_with_priority(omega_trim, u_cmd, lo, hi)
        # The mixer hands back u_cmd itself when nothing had to give. A trim beyond the motor
        # limit (a tether too heavy for the rotors) saturates even a zero command.
        saturated = u is not u_cmd or not lo <= omega_trim <= hi
        if saturated:
            # What the rotors really deliver, relative to the trim (the mixer inverted).
            w1, w2, w3, w4 = omega.tolist()
            u = np.array([w4 - w2, w1 - w3, (w1 + w3) - (w2 + w4),
                          (w1 + w2 + w3 + w4) - 4.0 * omega_trim])
            clipped = (np.abs(u - u_cmd) > 1e-9 * (1.0 + np.abs(u_cmd))).tolist()
        else:
            clipped = [False] * 4
        # The SISO models hold near the trim only (nonlinear plant): farther out, the samples are
        # kept from the estimator.
        invalid = not linear and float(np.abs(omega - omega_trim).max()) > (
            est.rotor_spread_max * omega_trim)

        # Plant.
        ground = False
        wx, wy, wz = float(wind_zup[0]), float(wind_zup[1]), float(wind_zup[2])
        tau = quad.motor_tau_s
        if linear:
            u_motor = self._lag("u_motor", u, tau)  # the estimator keeps seeing the commands
            rz = wz - vz
            drag = (0.5 * quad.air_density_kg_per_m3 * quad.drag_area_m2
                    * math.sqrt(wx * wx + wy * wy + rz * rz) / mass)
            accel = K * u_motor
            accel[3] += drag * rz
            h, v = float(self.y[3]), float(self.ydot[3])
            self.y, self.ydot = step_channels(self.y, self.ydot, accel, T)
            if clipped[3]:
                # The rotors pinned at their limits lift a fixed thrust while the weight grows
                # with h: u = sum(omega) - 4 omega_h(m), K = c omega_h / m, omega_h ~ sqrt(m),
                # so -d(K u)/dh = rho K (u/2 + 2 omega_h) / m.
                kappa = rho * K[3] * (0.5 * u_motor[3] + 2.0 * omega_trim) / mass
                self.y[3], self.ydot[3] = step_pinned_altitude(h, v, float(accel[3]), kappa, T)
            if self.y[3] < 0.0:
                self.y[3] = 0.0
                self.ydot[3] = max(self.ydot[3], 0.0)
                ground = True
        else:
            omega = self._lag("rotor", omega, tau)
            cable = self._step_cable(omega, (wx, -wy, -wz)) if self._cable else {}
            p = with_wind(self._plant_static, (wx, -wy, -wz), **cable)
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
        band_hit = self.band_hit
        if any(band_hit):
            fault |= FAULT_BAND

        self.freeze_left = [
            self.hold_steps if c else max(f - 1, 0) for f, c in zip(frozen, clipped, strict=True)
        ]
        if ground:
            self.freeze_left[3] = self.hold_steps
        if invalid:
            self.freeze_left = [self.hold_steps] * 4
        self.clipped_prev = clipped
        self.u_last = u
        self.k += 1

        # The frame is filled by field name; the order is telemetry.FLIGHT_FIELDS' alone.
        rec = [math.nan] * N_FLIGHT_FIELDS
        rec[F_MASS], rec[F_LENGTH], rec[F_RHO] = mass, length, rho
        rec[F_FORCE] = pull
        yt, rf, ym, uu = y_true.tolist(), refs.tolist(), y_meas.tolist(), u.tolist()
        th = self.theta.tolist()
        b1m = model_b1(K, T).tolist()
        Ms = self.M.tolist()
        Mi = (1.0 / K).tolist()
        trP = np.trace(self.P, axis1=1, axis2=2).tolist()
        res = self.residual.tolist()
        for c, f in enumerate(CHANNEL_INDEX):
            tc = th[c]
            rec[f["y"]], rec[f["ref"]], rec[f["meas"]], rec[f["u"]] = yt[c], rf[c], ym[c], uu[c]
            rec[f["a1"]], rec[f["a2"]], rec[f["b1"]], rec[f["b2"]] = -tc[0], -tc[1], tc[2], tc[3]
            rec[f["b1_model"]], rec[f["M"]], rec[f["M_ideal"]] = b1m[c], Ms[c], Mi[c]
            rec[f["trace_P"]], rec[f["residual"]] = trP[c], res[c]
            rec[f["band_hit"]], rec[f["frozen"]] = float(band_hit[c]), float(not active_list[c])
        for i, w in zip(F_OMEGA, omega.tolist(), strict=True):
            rec[i] = w
        for i, v in zip(F_GEOMETRY, (px, py, pz, vx, vy, vz, wx, wy, wz), strict=True):
            rec[i] = v
        rec[F_FAULT] = float(fault)
        out += rec


class _StepDraws:
    """The three random streams of one seed, drawn one step at a time (the engine draws them in
    blocks: the values must be the same)."""

    def __init__(self, seed: int) -> None:
        self._noise_rng, self.wind_rng, self._dither_rng = random_streams(seed)
        self._sign = np.zeros(4)
        self._left = 0

    def noise(self) -> np.ndarray:
        return self._noise_rng.uniform(-1.0, 1.0, size=4)

    def dither(self, config: SimConfig) -> np.ndarray:
        if self._left <= 0:
            self._sign = np.where(self._dither_rng.random(4) < 0.5, -1.0, 1.0)
            self._left = max(1, round(config.dither.period_s / config.sample_time_s))
        self._left -= 1
        return self._sign * dither_amplitudes(config)


class ReferenceSimulation:
    """The reference of :class:`sim_core.Simulation`: ``step_row()`` returns one telemetry frame.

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

    def reset(self, seed: int | None = None) -> None:
        """Back to t = 0 at rest on the ground; a new ``seed`` replaces the old one."""
        if seed is not None:
            self.seed = int(seed)
        # The random streams are the engine's own (they are the environment, not the physics).
        self._draws = _StepDraws(self.seed)
        self.wind = Wind(self._config.wind, self._config.sample_time_s, self._draws.wind_rng)
        self._set_noise_scale()
        self.k = 0
        self.t_s = 0.0
        self.flight = ReferenceFlight(self._config)
        self.twin = ReferenceFlight(self._config.twin_config()) if self._config.twin else None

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
            # The twin starts from the adaptive flight's present state (its own copy of it),
            # then flies its own control.
            self.twin = copy.deepcopy(self.flight)
        elif not new.twin:
            self.twin = None
        if self.twin is not None:
            self.twin.configure(new.twin_config())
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
        refs = refs + self._draws.dither(cfg)
        noise = self._draws.noise() * self._noise_scale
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
        self._noise_scale = noise_amplitudes(self._config)


# ------------------------------------------------------------------------------------------------
# The batch's reference: one ReferenceSimulation per member, summarised.
# ------------------------------------------------------------------------------------------------

def _fill_row(out: dict[str, np.ndarray], row: int, block: dict, fault: np.ndarray) -> None:
    """One flight's summary block and fault column into row ``row``."""
    for ch in CHANNELS:
        for m in ("rms_error", "median_M_rel_error"):
            v = block[ch][m]
            out[f"{m}_{ch}"][row] = np.nan if v is None else v
    bits = np.where(np.isfinite(fault), fault, 0.0).astype(np.int64)
    out["fault_frames"][row] = np.count_nonzero(bits)
    out["saturated_frames"][row] = np.count_nonzero(bits & FAULT_SATURATION)
    out["diverged"][row] = bool(np.any(bits & (FAULT_NAN | FAULT_ATTITUDE)))
    v = block["final_mass_kg"]
    out["final_mass_kg"][row] = np.nan if v is None else v


def _trace(columns: dict[str, np.ndarray]) -> np.ndarray:
    """A down-sampled trace of one member: shape (2, len(TRACE_SIGNALS) + 1, steps)."""
    t = columns["t_s"][::TRACE_EVERY]
    return np.stack([
        np.vstack([t, *(columns[p + s][::TRACE_EVERY] for s in TRACE_SIGNALS)])
        for p in ("", TWIN_PREFIX)])


def _pack_traces(traces: list[np.ndarray]) -> np.ndarray:
    return np.stack(traces) if traces else np.zeros((0, 2, len(TRACE_SIGNALS) + 1, 0))


def fly_metrics_reference(configs: Sequence[SimConfig], seeds: Sequence[int], n_steps: int,
                          keep_traces: int) -> dict[str, np.ndarray]:
    """The plain reference of :func:`sim_core.batch.fly_metrics`: one ReferenceSimulation per
    member, run for ``n_steps`` steps and summarised by :func:`~sim_core.summary.summarize`."""
    out = _empty_columns(2 * len(configs))
    traces = []
    for i, (config, seed) in enumerate(zip(configs, seeds, strict=True)):
        cfg = member_config(config)
        sim = ReferenceSimulation(cfg, seed=int(seed))
        data = sim.run(n_steps)
        columns = dict(zip(sim.field_names, data.T, strict=True))
        summary = summarize(columns, cfg)
        _fill_row(out, 2 * i, summary, columns["fault"])
        _fill_row(out, 2 * i + 1, summary["fixed"], columns[TWIN_PREFIX + "fault"])
        if i < keep_traces:
            traces.append(_trace(columns))
    if keep_traces:
        out["traces"] = _pack_traces(traces)
    return out
