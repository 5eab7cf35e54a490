"""Fixed-step integration: the classical RK4 with the input held over the step.

:func:`rk4` integrates any compiled ``f(src, so, u, p, w, out, oo) -> bool`` of the engine's
contract (:func:`sim_core.quadrotor.derivative`): the state at ``src[so:so + n]``, the held input
``u``, the parameters ``p`` and the environment ``w``, the derivative written to
``out[oo:oo + n]``, False where there is none.
"""

from __future__ import annotations

import numpy as np

from ._jit import jit_inline
from .layout import FLIGHT_STATE
from .quadrotor import derivative as f

#: The state's size, a constant so that the compiler unrolls the stage loops.
N = FLIGHT_STATE.sizes.x


@jit_inline
def rk4(x: np.ndarray, u: np.ndarray, p: np.ndarray, w: np.ndarray, h_s: float, n_sub: int,
        ws: np.ndarray) -> bool:
    """``n_sub`` classical RK4 steps of the dynamics of size ``h_s`` on ``x``, in place.

    Parameters
    ----------
    x : numpy.ndarray, shape (12,)
        The state; advanced in place.
    u, p, w : numpy.ndarray
        Passed to ``f``: the input held over the steps, the parameters, the environment.
    h_s : float
        The step, s.
    n_sub : int
        The number of steps.
    ws : numpy.ndarray, shape (>= 5 n,)
        Scratch space: the stages k1..k4 at 0, n, 2n, 3n, the stage state at 4n (n = 12).

    Returns
    -------
    bool
        False where ``f`` has no derivative (``x`` is then partly advanced).
    """
    n, s = N, 4 * N
    for _ in range(n_sub):
        for stage in range(4):
            # One call site with the offsets known at run time: four call sites of constant
            # offsets compile four copies of f.
            src, so = (x, 0) if stage == 0 else (ws, s)
            if not f(src, so, u, p, w, ws, n * stage):
                return False
            if stage < 3:
                c = 1.0 if stage == 2 else 0.5
                for i in range(n):
                    ws[s + i] = x[i] + c * h_s * ws[n * stage + i]
        for i in range(n):
            x[i] = x[i] + h_s / 6.0 * (ws[i] + 2.0 * ws[n + i] + 2.0 * ws[2 * n + i] + ws[3 * n + i])
    return True


__all__ = ["rk4"]
