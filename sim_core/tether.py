"""The tether: the paper's mass law (eq. 24), the straight tether's geometry and its pull.

The straight tether runs from the anchor on the ground to the quad. The quad carries the weight
rho g l of the paid-out length l, which pulls along the tether toward the anchor, and the
paid-out tether moves with the quad, so the translational mass is m = m0 + rho l (eq. 24 with
l = h right over the anchor). Each function is the engine's compiled step of that concern.
"""

from __future__ import annotations

import math

from ._jit import jit_inline


@jit_inline
def straight_length_m(dx_m: float, dy_m: float, h_m: float) -> float:
    """Length of the straight tether from the anchor to a quad ``dx_m``, ``dy_m`` away
    horizontally at height ``h_m`` (a quad below ground level counts as on the ground)."""
    h = max(h_m, 0.0)
    return math.sqrt(dx_m * dx_m + dy_m * dy_m + h * h)


@jit_inline
def carried_mass_kg(m0_kg: float, rho_kg_per_m: float, length_m: float) -> float:
    """Eq. 24: the quad's mass m0 and the tether's paid out ``length_m`` (m = m0 + rho l)."""
    return m0_kg + rho_kg_per_m * max(length_m, 0.0)


@jit_inline
def straight_pull_N(rho_kg_per_m: float, g_mps2: float, dx_m: float, dy_m: float,
                    dz_m: float) -> tuple[float, float, float]:
    """The straight tether's force on the quad at ``(dx, dy, dz)`` from the anchor (any
    right-handed frame): its weight rho g l along the tether toward the anchor, -rho g d.

    Zero at the anchor itself, where the direction is undefined.
    """
    if dx_m * dx_m + dy_m * dy_m + dz_m * dz_m <= 1e-18:
        return 0.0, 0.0, 0.0
    pull = -rho_kg_per_m * g_mps2
    return pull * dx_m, pull * dy_m, pull * dz_m


__all__ = ["carried_mass_kg", "straight_length_m", "straight_pull_N"]
