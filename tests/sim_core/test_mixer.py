"""The priority mixer (``mix_with_priority``) against its invariants: speeds always within the
limits, and the speeds it returns realise exactly the roll, pitch and yaw inputs it says it
applied, up to one collective speed common to all rotors (omega = collective + MIX u_applied);
each input is scaled by a factor in [0, 1]; inside the limits the speeds are trim + MIX u and ``u``
itself comes back; roll and pitch are served before altitude and yaw.
"""

from __future__ import annotations

import numpy as np
import pytest
from compiled import mix_with_priority

from sim_core.quadrotor import MIX

LO, HI = 0.0, 1300.0


def _check_mix(trim: float, u: np.ndarray, lo: float = LO, hi: float = HI) -> np.ndarray:
    omega, applied = mix_with_priority(trim, u, lo, hi)
    assert omega.shape == (4,) and applied.shape == (4,)
    assert np.all(omega >= lo - 1e-9) and np.all(omega <= hi + 1e-9), omega
    # Roll, pitch and yaw as reported; whatever is left is one collective speed on every rotor.
    att = MIX[:, :3] @ applied[:3]
    collective = omega - att
    assert np.ptp(collective) < 1e-9 * max(1.0, hi), (omega, applied)
    # The reported altitude input is the collective the rotors deliver, relative to the trim
    # (a collective moved to make room for roll and pitch is altitude input given up).
    assert applied[3] == pytest.approx(4.0 * (collective[0] - trim), abs=1e-6 * max(1.0, hi))
    with np.errstate(divide="ignore", invalid="ignore"):
        factor = np.where(u != 0, applied / u, 1.0)
    assert np.all(factor[:3] >= -1e-12) and np.all(factor[:3] <= 1 + 1e-12), factor
    free = trim + MIX @ u
    if lo <= free.min() and free.max() <= hi:
        assert applied is u
        np.testing.assert_allclose(omega, free, rtol=1e-12, atol=1e-9)
    return factor


def test_the_mixer_respects_the_limits_and_realises_what_it_reports() -> None:
    rng = np.random.default_rng(21)
    for _ in range(400):
        trim = float(rng.choice([715.0, 1010.0, HI - 0.2, LO + 0.3, 1250.0, 60.0]))
        u = rng.normal(size=4) * rng.choice([1.0, 50.0, 400.0, 3000.0])
        _check_mix(trim, u)


@pytest.mark.parametrize("rotor", range(4))
@pytest.mark.parametrize("side", ["low", "high"])
def test_one_rotor_alone_past_a_limit_is_desaturated(rotor: int, side: str) -> None:
    # A command that pushes exactly one rotor past one limit (every other one well inside).
    direction = MIX[rotor] / np.dot(MIX[rotor], MIX[rotor])
    trim = 650.0
    target = (LO - 30.0) if side == "low" else (HI + 30.0)
    u = direction * (target - trim)
    omega_free = trim + MIX @ u
    others = [i for i in range(4) if i != rotor]
    assert np.all((omega_free[others] > LO) & (omega_free[others] < HI))
    omega, _ = mix_with_priority(trim, u, LO, HI)
    assert np.all(omega >= LO - 1e-9) and np.all(omega <= HI + 1e-9)
    _check_mix(trim, u)


def test_small_commands_next_to_a_limit_are_realised_not_clipped() -> None:
    for trim, u in ((HI - 0.2, np.array([1.0, 0.0, 0.0, 0.0])),
                    (HI - 0.2, np.array([0.0, -0.8, 0.0, 0.0])),
                    (LO + 0.1, np.array([0.0, 0.0, 0.0, -0.9])),
                    (HI - 0.05, np.array([0.0, 0.0, 0.3, 0.0]))):
        _check_mix(trim, u)


def test_a_command_inside_the_limits_returns_u_itself_and_a_trim_beyond_them_is_reported() -> None:
    u = np.array([10.0, -20.0, 5.0, 30.0])
    omega, applied = mix_with_priority(715.0, u, LO, HI)
    assert applied is u
    # A trim beyond the limit with no command: every rotor at the limit, and the altitude input
    # the rotors cannot deliver is reported (4 x the shortfall on each rotor).
    zero = np.zeros(4)
    omega, applied = mix_with_priority(HI + 10.0, zero, LO, HI)
    assert omega.tolist() == [HI] * 4 and applied.tolist() == [0.0, 0.0, 0.0, -40.0]
    omega, applied = mix_with_priority(LO - 5.0, zero, LO, HI)
    assert omega.tolist() == [LO] * 4 and applied.tolist() == [0.0, 0.0, 0.0, 20.0]


def test_roll_and_pitch_are_served_before_altitude_and_yaw() -> None:
    u = np.array([200.0, 0.0, 3000.0, 3000.0])  # yaw and altitude far beyond what is left
    _omega, applied = mix_with_priority(1000.0, u, LO, HI)
    assert applied[0] == pytest.approx(200.0)
    assert abs(applied[2]) < 3000.0 and abs(applied[3]) < 3000.0
    _check_mix(1000.0, u)
