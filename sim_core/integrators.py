"""Fixed-step integrators, kept apart from the dynamics they integrate."""

from __future__ import annotations

from collections.abc import Callable, Sequence

Dynamics = Callable[[float, Sequence[float], Sequence[float], object], list[float]]


def rk4_step(
    f: Dynamics, t: float, x: Sequence[float], u: Sequence[float], p: object, h: float
) -> list[float]:
    """One classical Runge-Kutta step of ``xdot = f(t, x, u, p)`` with ``u`` held constant.

    Works on plain float sequences: for a 12-state quad that is several times faster than numpy
    arrays of that size.
    """
    k1 = f(t, x, u, p)
    x2 = [xi + 0.5 * h * ki for xi, ki in zip(x, k1, strict=False)]
    k2 = f(t + 0.5 * h, x2, u, p)
    x3 = [xi + 0.5 * h * ki for xi, ki in zip(x, k2, strict=False)]
    k3 = f(t + 0.5 * h, x3, u, p)
    x4 = [xi + h * ki for xi, ki in zip(x, k3, strict=False)]
    k4 = f(t + h, x4, u, p)
    return [
        xi + h / 6.0 * (a + 2.0 * b + 2.0 * c + d)
        for xi, a, b, c, d in zip(x, k1, k2, k3, k4, strict=False)
    ]


def integrate(
    f: Dynamics, t: float, x: Sequence[float], u: Sequence[float], p: object, h: float, n: int
) -> list[float]:
    """``n`` RK4 steps of size ``h`` from ``(t, x)``; returns the state at ``t + n h``."""
    xs = list(x)
    for i in range(n):
        xs = rk4_step(f, t + i * h, xs, u, p, h)
    return xs
