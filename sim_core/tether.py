"""The tether: the mass law of eq. 24 and the straight-tether geometry."""

from __future__ import annotations

import math


def carried_mass_kg(mass0_kg: float, density_kg_per_m: float, length_m: float) -> float:
    """Eq. 24, m = m0 + rho h: the quad carries the whole paid-out tether."""
    return mass0_kg + density_kg_per_m * max(length_m, 0.0)


def tether_length_m(dx_m: float, dy_m: float, height_m: float) -> float:
    """Straight-line length from the anchor to the quad (the tether never goes slack here)."""
    return math.sqrt(dx_m * dx_m + dy_m * dy_m + max(height_m, 0.0) ** 2)


def tether_force_N(density_kg_per_m: float, length_m: float, g_mps2: float) -> float:
    """Magnitude of the tether's pull on the quad: its whole weight, rho g l."""
    return density_kg_per_m * g_mps2 * length_m
