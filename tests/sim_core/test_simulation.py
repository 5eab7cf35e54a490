"""The simulation as a whole: determinism, lockstep twin, invariants, the paper's adaptation."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from sim_core import Simulation, apply_changes, field_names, scenarios
from sim_core.telemetry import FAULT_NAN, FLIGHT_NAMES


def _columns(sim: Simulation, n: int) -> dict[str, np.ndarray]:
    data = sim.run(n)
    return {name: data[:, i] for i, name in enumerate(sim.field_names)}


def test_importing_sim_core_loads_no_web_framework():
    code = (
        "import sys, sim_core; bad = [m for m in ('fastapi', 'starlette', 'pydantic', 'uvicorn',"
        " 'viser', 'plotly') if m in sys.modules]; print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_frames_follow_the_schema():
    sim = Simulation(replace(scenarios.get("paper"), twin=True), seed=0)
    frame = sim.step()
    assert tuple(frame) == field_names(True) == sim.field_names
    assert frame["t_s"] == 0.0 and sim.step()["t_s"] == pytest.approx(0.02)
    assert {f"twin_{n}" for n in FLIGHT_NAMES} <= set(frame)
    assert all(type(v) is float for v in frame.values())  # plain floats, as printed


def test_step_row_is_a_new_array_of_the_frame_that_step_gives():
    cfg = replace(scenarios.get("paper"), twin=True)
    a, b = Simulation(cfg, seed=3), Simulation(cfg, seed=3)
    rows = [a.step_row() for _ in range(3)]
    frames = [b.step() for _ in range(3)]
    for row, frame in zip(rows, frames, strict=True):
        assert row.dtype == np.float64 and row.shape == (len(a.field_names),)
        np.testing.assert_array_equal(row, np.array(list(frame.values())))
    assert [r[0] for r in rows] == [0.0, 0.02, 0.04]  # earlier rows kept their values


@pytest.mark.parametrize("plant", ["linear", "nonlinear"])
def test_same_seed_and_history_give_bit_identical_telemetry(plant):
    cfg = apply_changes(scenarios.get("paper"), {"plant": plant, "turbulence": "moderate",
                                                 "wind_speed_mps": 3.0, "twin": True})
    a, b = Simulation(cfg, seed=7), Simulation(cfg, seed=7)
    # The same history of steps and parameter changes: plain step_row() loop against run().
    ra = [a.step_row() for _ in range(100)]
    a.set_params(tether_density_kg_per_m=0.3)
    ra += [a.step_row() for _ in range(100)]
    ra = np.array(ra)
    rb = b.run(100).tolist()
    b.set_params(tether_density_kg_per_m=0.3)
    rb = np.array(rb + [b.step_row() for _ in range(50)] + b.run(50).tolist())
    assert np.array_equal(ra[:100], rb[:100])
    assert np.array_equal(ra, rb)
    assert not np.array_equal(ra[150:], Simulation(cfg, seed=7).run(200)[150:])
    # Different seed, different noise.
    c = Simulation(cfg, seed=8)
    assert not np.array_equal(c.run(100), ra[:100])


def test_reset_reproduces_the_run_and_accepts_a_new_seed():
    sim = Simulation(scenarios.get("paper"), seed=3)
    first = sim.run(50)
    sim.reset()
    assert np.array_equal(sim.run(50), first)
    sim.reset(seed=4)
    assert sim.seed == 4 and not np.array_equal(sim.run(50), first)


def test_twin_meets_identical_disturbances_and_matches_when_adaptation_is_off():
    cfg = apply_changes(scenarios.get("paper"), {"twin": True, "turbulence": "light",
                                                 "wind_speed_mps": 2.0, "adaptive": False})
    c = _columns(Simulation(cfg, seed=1), 300)
    for name in FLIGHT_NAMES:
        assert np.array_equal(c[name], c[f"twin_{name}"], equal_nan=True), name
    cfg = apply_changes(cfg, {"adaptive": True})
    c = _columns(Simulation(cfg, seed=1), 300)
    assert np.array_equal(c["wind_x_mps"], c["twin_wind_x_mps"])
    assert np.allclose(c["roll_meas"] - c["roll"], c["twin_roll_meas"] - c["twin_roll"],
                       rtol=0, atol=1e-12)
    assert not np.array_equal(c["M_roll"], c["twin_M_roll"])


def test_invalid_parameters_raise_naming_the_field_and_change_nothing():
    sim = Simulation(scenarios.get("paper"), seed=0)
    sim.run(10)
    before = sim.config
    cases = {
        "tether_density_kg_per_m": -1.0,
        "noise_deg": math.nan,
        "forgetting": math.inf,
        "turbulence": "hurricane",
        "adaptive": "yes",
        "plant": 3,
        "roll_amp_rad": "1",
    }
    for name, value in cases.items():
        with pytest.raises(ValueError, match=rf"^{name}"):
            sim.set_params(**{name: value})
        assert sim.config is before
    # Unknown names and bad values are never echoed back (they may be hostile markup).
    with pytest.raises(ValueError, match=r"^params: unknown parameter name$"):
        sim.set_params(no_such_param=1.0)
    for name, value in {"adaptive": "<b>x</b>", "turbulence": "<b>x</b>",
                        "wind_speed_mps": 10**400, "physics_substeps": 10**400}.items():
        with pytest.raises(ValueError, match=rf"^{name}: ") as info:
            sim.set_params(**{name: value})
        assert "<b>" not in str(info.value) and "0000" not in str(info.value)
        assert sim.config is before
    # A batch with one bad value applies none of them.
    with pytest.raises(ValueError, match=r"^forgetting"):
        sim.set_params(noise_deg=0.1, forgetting=2.0)
    assert sim.config is before
    # Then the flight carries on exactly as an untouched twin.
    ref = Simulation(scenarios.get("paper"), seed=0)
    ref.run(10)
    assert np.array_equal(sim.run(20), ref.run(20))


def test_faults_are_flags_not_exceptions():
    sim = Simulation(scenarios.get("nonlinear-climb"), seed=0)
    sim.run(5)
    sim.flight.x[6] = math.nan
    frames = [sim.step() for _ in range(5)]
    assert all(int(f["fault"]) & FAULT_NAN for f in frames)


def test_mass_follows_eq_24_and_tether_pulls_its_weight():
    c = _columns(Simulation(scenarios.get("paper"), seed=0), 3500)
    assert np.allclose(c["mass_kg"], 2.0 + 0.2 * c["alt"])
    assert c["mass_kg"][-1] == pytest.approx(4.0, abs=0.05)
    assert np.allclose(c["tether_force_N"], 0.2 * 9.81 * c["tether_length_m"])
    assert np.allclose(c["b1_model_alt"], 0.0002 / c["M_ideal_alt"])


def test_paper_scenario_adaptive_gain_moves_toward_the_ideal_as_the_mass_grows():
    c = _columns(Simulation(scenarios.get("paper"), seed=0), 4000)
    t = c["t_s"]
    # Roll and pitch are excited by their sinusoids; yaw (a constant set-point) and altitude (a
    # ramp) are excited only by noise, and their estimates are not expected to follow the mass.
    for ch in ("roll", "pitch"):
        M, M_star = c[f"M_{ch}"], c[f"M_ideal_{ch}"]
        M_nominal = M_star[0]
        late = t > 60.0
        # M* changes by a factor sqrt(2) as the mass doubles; the adaptive M follows it, so it ends
        # closer to M* than the fixed nominal gain is ...
        err_adaptive = np.median(np.abs(M[late] / M_star[late] - 1))
        err_fixed = np.median(np.abs(M_nominal / M_star[late] - 1))
        assert err_adaptive < 0.75 * err_fixed, ch
        # ... and moves the same way as M* does.
        assert np.sign(np.median(M[late]) - M_nominal) == np.sign(M_star[-1] - M_nominal), ch


def test_paper_scenario_tracks_its_references():
    c = _columns(Simulation(scenarios.get("paper"), seed=0), 4000)
    after = c["t_s"] > 5.0
    for ch, tol in (("roll", 0.1), ("pitch", 0.05), ("yaw", 0.02), ("alt", 0.02)):
        e = (c[ch] - c[f"{ch}_ref"])[after]
        assert np.sqrt(np.mean(e**2)) < tol, ch
    assert np.mean((c["fault"].astype(int) & 2) > 0) < 0.05


def test_physics_step_is_converged():
    """Halving the RK4 step changes a 20 s nonlinear trajectory by less than 0.1 %."""
    base = apply_changes(scenarios.get("nonlinear-climb"), {"noise_deg": 0.0, "noise_alt_m": 0.0})
    n = 1000
    coarse = _columns(Simulation(base, seed=0), n)
    fine = _columns(Simulation(apply_changes(base, {"physics_substeps": 2 * base.physics_substeps}),
                               seed=0), n)
    for name in ("x_m", "y_m", "z_m", "roll", "pitch", "yaw"):
        scale = np.max(np.abs(fine[name])) + 1e-12
        assert np.max(np.abs(coarse[name] - fine[name])) / scale < 1e-3, name


def test_plant_switch_mid_flight_is_continuous():
    sim = Simulation(scenarios.get("nonlinear-climb"), seed=0)
    sim.run(500)
    before = sim.flight.outputs()
    sim.set_params(plant="linear")
    assert np.allclose(sim.flight.outputs(), before)
    sim.set_params(plant="nonlinear")
    assert np.allclose(sim.flight.outputs(), before)
    frames = sim.run(200)
    assert np.all(np.isfinite(frames))


def test_every_telemetry_field_is_filled_by_the_step() -> None:
    """The step fills frames by name; a field of the schema it forgot would stay NaN."""
    sim = Simulation(dataclasses.replace(scenarios.get("windy-climb"), twin=True), seed=1)
    rows = sim.run(300)
    assert rows.shape[1] == len(sim.field_names) == len(sim.schema())
    assert np.isfinite(rows).all()
