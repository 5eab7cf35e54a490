"""The lumped-mass cable (sim_core.cable) against closed forms.

Each test states its tolerance and where it comes from: the lumping (half segments at the ends,
chords for arcs), the elastic stretch, or the integrator. Geometry is NED: z down, the ground at
z = 0, heights are -z.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from sim_core.cable import (
    CABLE_PARAMS,
    CP,
    CW,
    attached_mass_kg,
    attachment_moment_body,
    cable_energy,
    cable_init,
    cable_params_row,
    cable_step,
    cable_work,
    ground_contact,
    node_forces,
    segment_drag,
    segment_geometry,
    winch_length_m,
    winch_resample,
)
from sim_core.rotations import R_world_body

T_S = 0.02  # the flight's step
G = 9.81
ZERO3 = np.zeros(3)


class Cable:
    """A cable and its state for a test: ``step`` advances it like the engine will."""

    def __init__(self, n_nodes: int, quad_pos: tuple[float, float, float],
                 paid_out_m: float | None = None, **params: float) -> None:
        self.n = n_nodes
        self.cp = cable_params_row(params)
        self.pos = np.zeros((n_nodes + 1, 3))
        self.vel = np.zeros((n_nodes + 1, 3))
        self.work = cable_work(n_nodes)
        self.quad_pos = np.array(quad_pos, dtype=float)
        self.quad_vel = np.zeros(3)
        laid = cable_init(self.pos, self.vel, n_nodes, self.cp, self.quad_pos)
        self.paid_out_m = laid if paid_out_m is None else paid_out_m
        self.force = np.zeros(3)
        self.substeps = 0

    def step(self, wind: np.ndarray = ZERO3, n_sub: int = 2, mass_kg: float = 0.0,
             acc: np.ndarray = ZERO3, dt_s: float = T_S) -> float:
        """One step with the quad where it is; returns the tension at the quad (N)."""
        fx, fy, fz, tension, self.paid_out_m, self.substeps = cable_step(
            self.pos, self.vel, self.n, self.cp, self.quad_pos, self.quad_vel, wind, dt_s,
            n_sub, self.paid_out_m, mass_kg, acc, self.work)
        self.force[:] = fx, fy, fz
        return tension

    def relax(self, seconds: float, wind: np.ndarray = ZERO3, quench: float = 0.97) -> float:
        """Dynamic relaxation to the static shape: each step's node velocities scaled by
        ``quench`` (the static state is the same, only the way there is damped)."""
        tension = 0.0
        for _ in range(round(seconds / T_S)):
            tension = self.step(wind)
            self.vel *= quench
        return tension

    def energy(self) -> float:
        return float(sum(cable_energy(self.pos, self.vel, self.n, self.cp, self.paid_out_m)))

    def anchor_force(self) -> np.ndarray:
        """The cable's force on the anchor (N): the first segment's tension and the weight and
        drag of the half segment lumped there, from the last substep."""
        u = self.work[0, CW.unit:CW.unit + 3]
        return self.work[0, CW.tension_N] * u + self.work[0, CW.force_N:CW.force_N + 3]


#: Still air and no internal damping: for the closed forms of the free motion.
LOSSLESS = {"air_density_kg_per_m3": 0.0, "damping_ratio": 0.0}
#: A winch that holds its length.
HELD = {"winch_speed_mps": 0.0}


# --- pure functions ------------------------------------------------------------------------

def test_parameters_are_validated_by_name() -> None:
    with pytest.raises(ValueError, match=r"cable_params\.EA_N: must be positive"):
        cable_params_row({"EA_N": 0.0})
    with pytest.raises(ValueError, match=r"cable_params\.winch_slack: must not be negative"):
        cable_params_row({"winch_slack": -0.1})
    with pytest.raises(ValueError, match=r"cable_params\.diameter_m: must be finite"):
        cable_params_row({"diameter_m": math.nan})
    with pytest.raises(KeyError, match="not a cable parameter"):
        cable_params_row({"stiffness": 1.0})
    with pytest.raises(ValueError, match="n_nodes"):
        cable_work(1)
    row = cable_params_row({"anchor_x_m": -3.0})
    assert row.shape == (CABLE_PARAMS.size,) and row[CP.anchor_x_m] == -3.0


def test_segment_drag_normal_and_tangential() -> None:
    """0.5 rho Cd_n d l U_n^2 across, 0.5 rho Cd_t pi d l U_t^2 along (MoorDyn's split)."""
    cp = cable_params_row({"air_density_kg_per_m3": 1.2, "diameter_m": 0.01, "Cd_normal": 1.1,
                           "Cd_tangential": 0.02})
    q = 0.5 * 1.2 * 0.01 * 2.0  # 0.5 rho d l for l = 2 m
    across = segment_drag(1.0, 0.0, 0.0, 2.0, 0.0, 8.0, 0.0, cp)
    np.testing.assert_allclose(across, (0.0, q * 1.1 * 64.0, 0.0), rtol=1e-12)
    along = segment_drag(1.0, 0.0, 0.0, 2.0, -8.0, 0.0, 0.0, cp)
    np.testing.assert_allclose(along, (-q * 0.02 * math.pi * 64.0, 0.0, 0.0), rtol=1e-12)
    c = math.sqrt(0.5)  # 45 degrees: each part sees U^2 / 2
    oblique = segment_drag(c, 0.0, c, 2.0, 8.0, 0.0, 0.0, cp)
    normal = q * 1.1 * 32.0 * np.array([c, 0.0, -c])
    tangential = q * 0.02 * math.pi * 32.0 * np.array([c, 0.0, c])
    np.testing.assert_allclose(oblique, normal + tangential, rtol=1e-12)


def test_node_forces_lump_gravity_and_split_drag() -> None:
    """Interior nodes weigh rho l0, the ends rho l0 / 2; a segment's drag goes half to each."""
    n, l0 = 4, 2.5
    cp = cable_params_row({"density_kg_per_m": 0.3})
    pos = np.array([[0.0, 0.0, -i * l0] for i in range(n + 1)])
    vel = np.zeros((n + 1, 3))
    work = cable_work(n)
    segment_geometry(pos, n, work)
    node_forces(vel, n, cp, l0, np.array([6.0, 0.0, 0.0]), work)
    f = work[:, CW.force_N:CW.force_N + 3]
    weight = 0.3 * l0 * G
    np.testing.assert_allclose(f[:, 2], [weight / 2, weight, weight, weight, weight / 2])
    drag = segment_drag(0.0, 0.0, -1.0, l0, 6.0, 0.0, 0.0, cp)[0]
    np.testing.assert_allclose(f[:, 0], [drag / 2, drag, drag, drag, drag / 2])
    assert drag > 0.0


def test_winch_rule_tracks_the_distance_rate_limited() -> None:
    cp = cable_params_row({"winch_slack": 0.1, "winch_speed_mps": 2.0, "min_length_m": 0.5})
    assert winch_length_m(10.0, 10.0, cp, 0.02) == pytest.approx(10.04)  # pays out at 2 m/s
    assert winch_length_m(11.03, 10.0, cp, 0.02) == pytest.approx(11.0)  # reaches 1.1 d
    assert winch_length_m(12.0, 10.0, cp, 0.02) == pytest.approx(11.96)  # reels in at 2 m/s
    assert winch_length_m(0.51, 0.0, cp, 0.02) == pytest.approx(0.5)  # never below the minimum


def test_winch_resample_keeps_a_straight_cable_straight_and_its_strain() -> None:
    """Paying out on a taut straight line: the nodes stay on the line, evenly spaced, and the
    spacing scales with the segment length (the strain is kept)."""
    n = 8
    pos = np.array([[0.0, 0.0, -1.01 * i] for i in range(n + 1)])  # l0 = 1 stretched 1 %
    vel = np.zeros((n + 1, 3))
    winch_resample(pos, vel, n, 1.0, 1.05)
    spacing = np.diff(pos[1:, 2])  # the free nodes and the attachment
    np.testing.assert_allclose(spacing, -1.01 * 1.05, rtol=1e-12)
    assert pos[n, 2] == -1.01 * n  # the material at the quad stays
    winch_resample(pos, vel, n, 1.05, 1.0)
    np.testing.assert_allclose(pos[:, 2], [-1.01 * i for i in range(n + 1)], rtol=1e-12)


def test_attachment_moment_is_r_cross_the_body_force() -> None:
    F, r = np.array([3.0, -1.0, 12.0]), np.array([0.02, -0.01, 0.08])
    phi, theta, psi = 0.3, -0.2, 1.1
    expected = np.cross(r, R_world_body(phi, theta, psi).T @ F)
    got = attachment_moment_body(*F, phi, theta, psi, *r)
    np.testing.assert_allclose(got, expected, rtol=1e-12)


# --- statics against closed forms ----------------------------------------------------------

def _catenary(span_m: float, rise_m: float, length_m: float) -> tuple[float, float]:
    """Parameter a and vertex abscissa x0 of y = a cosh((x - x0) / a) + c through (0, 0) and
    (span, rise) with the given length: sqrt(L^2 - rise^2) = 2 a sinh(span / (2 a))."""
    chord = math.sqrt(length_m ** 2 - rise_m ** 2)
    a = brentq(lambda a: 2.0 * a * math.sinh(span_m / (2.0 * a)) - chord, 0.1, 1e4)
    x0 = span_m / 2.0 - a * math.atanh(rise_m / length_m)
    return a, x0


def test_static_catenary_shape_and_end_tensions() -> None:
    """A cable of 14.5 m from the anchor to a fixed point 10 m out and 10 m up, relaxed: node
    heights on the catenary, the horizontal tension rho g a in every segment, the end tensions
    rho g a cosh((x - x0) / a). Stiff (EA 1e7: strain 3e-6), so the inextensible closed form
    holds; 20 nodes put the chords within 1 cm of the curve and the lumped end tensions within
    1 %."""
    n, rho, span, rise, length = 20, 0.2, 10.0, 10.0, 14.5
    cable = Cable(n, (span, 0.0, -rise), length, EA_N=1e7, **HELD)
    cable.relax(40.0)
    a, x0 = _catenary(span, rise, length)
    c = -a * math.cosh(x0 / a)
    heights = -cable.pos[:, 2]
    curve = a * np.cosh((cable.pos[:, 0] - x0) / a) + c
    np.testing.assert_allclose(heights, curve, atol=0.01)
    assert np.max(np.abs(cable.pos[:, 1])) < 1e-9
    tension = cable.work[:n, CW.tension_N]
    horizontal = tension * cable.work[:n, CW.unit]
    np.testing.assert_allclose(horizontal, rho * G * a, rtol=0.01)
    top = rho * G * a * math.cosh((span - x0) / a)
    bottom = rho * G * a * math.cosh(x0 / a)
    assert np.linalg.norm(cable.force) == pytest.approx(top, rel=0.01)
    assert np.linalg.norm(cable.anchor_force()) == pytest.approx(bottom, rel=0.01)
    assert np.max(cable.pos[:, 2]) <= 0.0  # above the ground throughout


@pytest.mark.parametrize("n", [10, 20, 40])
def test_vertical_cable_top_tension(n: int) -> None:
    """A 10 m cable hung from a fixed point 10 m above the anchor: the top force is the weight of
    all but the half segment the anchor carries, rho g (L - l0 / 2), so rho g L to within
    1 / (2 n) (5 % at 10 nodes, 1.25 % at 40); the elastic stretch (1 mm) leaves the bottom
    segment slack."""
    rho, length = 0.2, 10.0
    cable = Cable(n, (0.0, 0.0, -length), length, **HELD)
    top = cable.relax(5.0)
    assert top == pytest.approx(rho * G * (length - length / n / 2.0), rel=1e-3)
    assert abs(top / (rho * G * length) - 1.0) <= 1.0 / (2 * n) + 1e-3
    assert cable.force[0] == cable.force[1] == 0.0 and cable.force[2] > 0.0  # pulls down


def test_cross_flow_drag_on_a_taut_cable() -> None:
    """No gravity, a cable held taut (100 N) between the anchor and a point 10 m above, a 10 m/s
    cross wind: at rest the ends share the drag 0.5 rho Cd_n d L U^2 equally. The cable bows by
    about 1.5 degrees at the ends, which changes the normal flow by cos^2 < 0.1 %."""
    length, ea, tension, wind = 10.0, 1e5, 100.0, 10.0
    paid = length / (1.0 + tension / ea)
    cable = Cable(20, (0.0, 0.0, -length), paid, EA_N=ea, g_mps2=0.0, **HELD)
    cable.relax(10.0, wind=np.array([0.0, wind, 0.0]))
    cp = cable.cp
    drag = 0.5 * cp[CP.air_density_kg_per_m3] * cp[CP.Cd_normal] * cp[CP.diameter_m] * paid * wind ** 2
    assert cable.force[1] == pytest.approx(drag / 2.0, rel=0.005)
    assert cable.anchor_force()[1] == pytest.approx(drag / 2.0, rel=0.005)


def test_tension_at_the_quad_converges_with_the_nodes() -> None:
    """A quad held 5 m out and 10 m up in a 6 m/s cross wind, the winch's 5 % slack partly on
    the ground: doubling the nodes moves the tension at the quad by less than 3 %."""
    wind = np.array([0.0, 6.0, 0.0])
    tensions = []
    for n in (10, 20, 40):
        cable = Cable(n, (5.0, 0.0, -10.0))
        tensions.append(cable.relax(30.0, wind=wind))
    t10, t20, t40 = tensions
    assert abs(t20 / t10 - 1.0) < 0.03
    assert abs(t40 / t20 - 1.0) < 0.03
    assert abs(t40 / t20 - 1.0) < abs(t20 / t10 - 1.0)  # and it converges


# --- dynamics ------------------------------------------------------------------------------

def _zero_crossings(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Times where x crosses zero upward, linearly interpolated."""
    i = np.nonzero((x[:-1] < 0.0) & (x[1:] >= 0.0))[0]
    return t[i] - x[i] * (t[i + 1] - t[i]) / (x[i + 1] - x[i])


def test_transverse_wave_fundamental_is_sqrt_T_over_mu() -> None:
    """No gravity or losses, 100 N of tension over 10 m, plucked in its first mode: the
    mid-node swings at f1 = sqrt(T / mu) / (2 L) with mu the mass per stretched metre. The
    20-node chain's f1 is (2 n / pi) sin(pi / (2 n)) = 0.9990 of that; the pluck's own stretch
    adds 0.05 %; 1 % is left for the integrator at the flight's step, whose substeps the wave
    limit sets (2)."""
    n, length, ea, tension, rho = 20, 10.0, 1e4, 100.0, 0.2
    paid = length / (1.0 + tension / ea)
    cable = Cable(n, (0.0, 0.0, -length), paid, EA_N=ea, g_mps2=0.0, **LOSSLESS, **HELD)
    s = np.arange(n + 1) / n
    cable.pos[:, 0] = 0.02 * np.sin(np.pi * s)
    t, x = [], []
    for k in range(500):
        cable.step(n_sub=1)
        t.append((k + 1) * T_S)
        x.append(cable.pos[n // 2, 0])
    crossings = _zero_crossings(np.array(t), np.array(x))
    f_measured = (len(crossings) - 1) / (crossings[-1] - crossings[0])
    mu = rho * paid / length
    f1 = math.sqrt(tension / mu) / (2.0 * length)
    assert len(crossings) >= 9
    assert f_measured == pytest.approx(f1, rel=0.01)
    assert cable.substeps == 2  # the wave limit: h omega < 2 COURANT with omega = 2 c / l


def _swinging_catenary(n: int = 20) -> Cable:
    """The relaxed catenary of the shape test, set swinging out of its plane."""
    cable = Cable(n, (10.0, 0.0, -10.0), 14.5, **HELD)
    cable.relax(30.0)
    cable.cp[:] = cable_params_row({**HELD, **LOSSLESS})
    s = np.arange(n + 1) / n
    cable.vel[:, 1] = 2.0 * np.sin(np.pi * s)
    return cable


def _energy_loss(n_sub: int, seconds: float = 10.0) -> tuple[float, float]:
    """The swing's largest loss and largest gain of energy over ``seconds``, in units of its
    initial kinetic energy."""
    cable = _swinging_catenary()
    e0 = cable.energy()
    ke0 = cable_energy(cable.pos, cable.vel, cable.n, cable.cp, cable.paid_out_m)[0]
    drift = []
    for _ in range(round(seconds / T_S)):
        cable.step(n_sub=n_sub)
        drift.append(cable.energy() - e0)
    assert ke0 > 0.5
    return -min(drift) / ke0, max(drift) / ke0


def test_energy_is_conserved_without_drag_and_damping() -> None:
    """A catenary swinging out of its plane (2 m/s at mid-span), no drag and no internal
    damping: with 16 substeps of the 0.02 s step, kinetic + gravity + elastic energy stays
    within 2.5 % of the swing's initial kinetic energy over 10 s. What it loses is the implicit
    tensions' numerical damping of the stretch the swing excites, first order in the substep:
    4 substeps lose more than 1.5 times as much (at the flight's 2 substeps about 7 %, where
    the air's drag would take about 30 %)."""
    loss_16, gain_16 = _energy_loss(16)
    loss_4, _ = _energy_loss(4)
    assert loss_16 < 0.025 and gain_16 < 0.01
    assert loss_4 > 1.5 * loss_16


def test_stable_at_the_flight_step_for_a_minute() -> None:
    """The same swing for 60 s at T = 0.02 s with the default 2 substeps: the energy never rises
    more than 2 % of the swing's kinetic energy above its start (no numerical instability feeds
    it), and more than half the swing is still there."""
    cable = _swinging_catenary()
    e0 = cable.energy()
    ke0 = cable_energy(cable.pos, cable.vel, cable.n, cable.cp, cable.paid_out_m)[0]
    peak = e0
    for _ in range(3000):
        cable.step()
        peak = max(peak, cable.energy())
    assert np.all(np.isfinite(cable.pos))
    assert peak - e0 < 0.02 * ke0
    assert cable.energy() - (e0 - ke0) > 0.5 * ke0  # not damped away either


class PointQuad:
    """A point-mass quad of ``m0_kg`` integrated as the engine does: its mass with the half
    segment at the attachment, the cable's mean force held over the step, exact for a constant
    acceleration."""

    def __init__(self, cable: Cable, m0_kg: float = 2.0) -> None:
        self.cable, self.m0 = cable, m0_kg

    @property
    def m(self) -> float:
        c = self.cable
        return attached_mass_kg(self.m0, c.n, c.cp, c.paid_out_m)

    def step(self, thrust_N: np.ndarray) -> None:
        c, m = self.cable, self.m
        other = (thrust_N + np.array([0.0, 0.0, self.m0 * c.cp[CP.g_mps2]])) / m
        c.step(mass_kg=m, acc=other)
        a = other + c.force / m
        c.quad_pos += T_S * c.quad_vel + 0.5 * T_S * T_S * a
        c.quad_vel += T_S * a


def test_slack_cable_lets_a_dropped_quad_fall_freely() -> None:
    """A quad hovering 5 m up, 0.5 m from the anchor, its cable slack (the winch's 5 %), cut
    loose: it falls 0.5 g t^2 (within 1 % after 0.8 s) and keeps no horizontal velocity
    (< 2 cm/s), because the cable falls with it; the straight tether would pull it sideways.
    The hanging weight (10 N) lets go within three steps, as the implicit tensions damp the
    stretch's axial rebound (within two with 3 substeps or more); after that the cable's force
    is the weight of the half segment that falls with the quad, but for a pull of at most 3 % of
    the hanging weight for two steps as the nodes near the anchor land (the contact and the
    active set at 2 substeps; physically nothing)."""
    cable = Cable(10, (0.5, 0.0, -5.0))
    hanging = cable.relax(10.0)
    quad = PointQuad(cable)
    z0 = cable.quad_pos[2]
    excess = []  # the cable's force beyond the weight of the quad's own half segment
    for _ in range(40):
        half = (quad.m - quad.m0) * G
        quad.step(np.zeros(3))
        excess.append(np.linalg.norm(cable.force - np.array([0.0, 0.0, half])))
    t = 40 * T_S
    assert hanging == pytest.approx(0.2 * G * 5.0, rel=0.05)
    assert cable.quad_pos[2] - z0 == pytest.approx(0.5 * G * t * t, rel=0.01)
    assert np.linalg.norm(cable.quad_vel[:2]) < 0.02
    assert max(excess[3:]) < 0.03 * hanging
    assert np.mean(excess[3:]) < 0.005 * hanging
    assert sum(e > 0.001 * hanging for e in excess[3:]) <= 3


@pytest.mark.parametrize("offset_m", [0.0, 2.0])
def test_paper_law_is_the_limit_of_the_vertical_cable(offset_m: float) -> None:
    """A quad climbing from the anchor at the paper's 10/65 m/s to 10 m, the winch paying out,
    calm. Right over the anchor the tension at the quad is rho g h within 10 % at every 5 s
    of the climb and the hold (the lumped half segment at the bottom: 0.25 %), so the carried
    mass is m0 + rho h (eq. 24). From 2 m off the cable sags toward the anchor and pulls a
    little more (it also pulls sideways); held at 10 m that is still within 10 %. The second
    after the sudden stop at 65 s (an axial wave in the cable) is not checked."""
    rho, climb = 0.2, 10.0 / 65.0
    cable = Cable(10, (offset_m, 0.0, 0.0))
    cable.quad_vel[2] = -climb
    checks = [*range(250, 3250, 250), 3500, 3750] if offset_m == 0.0 else [3500, 3750, 4000]
    for k in range(1, int(80.0 / T_S) + 1):
        tension = cable.step()
        cable.quad_pos += T_S * cable.quad_vel
        if cable.quad_pos[2] <= -10.0:
            cable.quad_pos[2], cable.quad_vel[2] = -10.0, 0.0
        if k in checks:
            h = -cable.quad_pos[2]
            assert tension == pytest.approx(rho * G * h, rel=0.10), h
            checks.remove(k)
    assert not checks
    assert cable.paid_out_m == pytest.approx(1.05 * math.hypot(offset_m, 10.0), rel=1e-6)


def test_heavy_stiff_tether_with_a_light_quad_is_stable() -> None:
    """3 kg/m and EA 1e6 under a 2 kg quad holding 10 m with a PD, the cable integrated with
    the quad's mass: the tension settles at the hanging weight (about 320 N) with a spread of a
    few % and the quad holds within 10 cm. (With a kinematic attachment the same flight
    diverges, docs/cable.md: the axial impedance sqrt(EA rho) = 1700 N s/m on 2 kg is far past
    2 m / T.)"""
    cable = Cable(10, (3.0, 0.0, -10.0), density_kg_per_m=3.0, EA_N=1e6)
    quad = PointQuad(cable)
    target, integral = cable.quad_pos.copy(), np.zeros(3)
    tensions = []
    for _ in range(int(40.0 / T_S)):
        e = cable.quad_pos - target
        integral += e * T_S
        thrust = (-quad.m * (4.0 * e + 4.0 * cable.quad_vel + integral)
                  - np.array([0.0, 0.0, quad.m0 * G]) - cable.force)
        quad.step(thrust)
        tensions.append(np.linalg.norm(cable.force))
    late = np.array(tensions[len(tensions) // 2:])
    assert np.all(np.isfinite(late))
    assert late.mean() == pytest.approx(3.0 * G * 10.5, rel=0.1)
    assert late.std() < 0.03 * late.mean()
    assert np.linalg.norm(cable.quad_pos - target) < 0.1


# --- the ground ----------------------------------------------------------------------------

def test_nodes_do_not_sink_into_the_ground() -> None:
    """A 20 m cable between the anchor and a point 2 m up, 10 m out, dropped from the straight
    line: half of it lands on the ground, and no node ever goes below it."""
    cable = Cable(20, (10.0, 0.0, -2.0), 20.0, **HELD)
    deepest = -np.inf
    for _ in range(int(10.0 / T_S)):
        cable.step()
        deepest = max(deepest, float(np.max(cable.pos[:, 2])))
    assert deepest <= 0.0
    on_ground = np.sum(cable.pos[1:-1, 2] > -1e-9)
    assert on_ground >= 5


def test_ground_contact_is_coulomb_friction() -> None:
    """The contact's impulse: a node resting on the ground with a horizontal velocity below
    mu times the downward velocity removed stops; above, it loses exactly mu times it."""
    vel = np.array([[0.0, 0.0, 0.0], [0.03, 0.04, 0.2]])
    ground_contact(vel, 1, 0.0, 0.01, 0.5)  # |v_h| 0.05 < 0.5 * 0.2
    np.testing.assert_allclose(vel[1], 0.0)
    vel = np.array([[0.0, 0.0, 0.0], [0.3, 0.4, 0.2]])
    ground_contact(vel, 1, 0.0, 0.01, 0.5)  # slides: |v_h| 0.5 - 0.1
    np.testing.assert_allclose(vel[1], [0.24, 0.32, 0.0])
    vel = np.array([[0.0, 0.0, 0.0], [0.3, 0.4, 2.0]])
    ground_contact(vel, 1, -0.01, 0.01, 0.5)  # lands within the substep: ends on the ground
    np.testing.assert_allclose(vel[1], [0.0, 0.0, 1.0])


@pytest.mark.parametrize(("wind_mps", "holds"), [(10.0, True), (16.0, False)])
def test_friction_holds_a_grounded_cable_in_a_light_wind(wind_mps: float, holds: bool) -> None:
    """A cable lying on the ground across the wind: its drag per metre 0.5 rho Cd d U^2 is
    0.59 N/m at 10 m/s, below mu rho g = 0.98 N/m, and the cable stays put; at 16 m/s
    (1.5 N/m) it slides."""
    n = 10
    cable = Cable(n, (10.0, 0.0, 0.0), 10.0, **HELD)
    start = cable.pos.copy()
    for _ in range(int(3.0 / T_S)):
        cable.step(np.array([0.0, wind_mps, 0.0]))
    moved = float(np.max(np.abs(cable.pos - start)))
    assert np.max(cable.pos[:, 2]) <= 0.0
    if holds:
        assert moved < 1e-6
    else:
        assert moved > 0.1
