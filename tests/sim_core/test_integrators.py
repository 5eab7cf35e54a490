"""The fixed-step RK4 integrator: the classical tableau, fourth order, and a time argument that
advances with every step."""

from __future__ import annotations

import math

import numpy as np
from reference_models import integrate, rk4_step


def _harmonic(t: float, x: list[float], u: list[float], p: object) -> list[float]:
    return [x[1], -x[0] + u[0] + math.cos(t)]


def test_rk4_is_fourth_order_and_uses_the_time_argument() -> None:
    # x'' + x = cos t from rest: x = t sin(t) / 2 (a forcing that depends on t).
    def solve(n: int) -> float:
        return integrate(_harmonic, 0.0, [0.0, 0.0], [0.0], None, 2.0 / n, n)[0]

    exact = 1.0 * math.sin(2.0)
    errors = [abs(solve(n) - exact) for n in (20, 40, 80)]
    orders = [math.log2(errors[i] / errors[i + 1]) for i in range(2)]
    assert all(3.8 < o < 4.2 for o in orders), orders
    assert errors[-1] < 1e-7


def test_rk4_step_matches_the_classical_tableau() -> None:
    def f(t: float, x: list[float], u: list[float], p: object) -> list[float]:
        return [x[0] * t + u[0], x[0] - x[1] * x[1]]

    t, x, u, h = 0.3, [1.2, -0.4], [0.5], 0.1
    k1 = np.array(f(t, x, u, None))
    k2 = np.array(f(t + h / 2, list(np.array(x) + h / 2 * k1), u, None))
    k3 = np.array(f(t + h / 2, list(np.array(x) + h / 2 * k2), u, None))
    k4 = np.array(f(t + h, list(np.array(x) + h * k3), u, None))
    want = np.array(x) + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(rk4_step(f, t, x, u, None, h), want, rtol=1e-14)
    # integrate() advances the time argument step by step.
    two = integrate(f, t, x, u, None, h, 2)
    np.testing.assert_allclose(two, rk4_step(f, t + h, rk4_step(f, t, x, u, None, h), u, None, h),
                               rtol=1e-14)
