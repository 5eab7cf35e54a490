"""Synthetic telemetry for metric tests: every schema column of a quiet flight that tracks
perfectly, with M on M*, so that a test sets only the columns its closed form needs."""

from __future__ import annotations

import numpy as np

from sim_core.params import CHANNELS
from sim_core.telemetry import field_names

DT = 0.02


def quiet_columns(twin: bool = False, n: int = 1000,
                  b_model: float | None = None) -> dict[str, np.ndarray]:
    """Columns of ``n`` frames, t_s = 0.02 ... 0.02 n (time advances before a frame is
    recorded), the mass growing from 2 to 4 kg; with ``b_model``, every channel's identified
    b1 and b2 and its model's b1 are that value."""
    cols = {name: np.zeros(n) for name in field_names(twin)}
    cols["t_s"] = DT * np.arange(1, n + 1)
    for p in ("", "twin_") if twin else ("",):
        cols[p + "mass_kg"] = np.linspace(2.0, 4.0, n)
        for ch in CHANNELS:
            cols[f"{p}M_{ch}"] = np.ones(n)
            cols[f"{p}M_ideal_{ch}"] = np.ones(n)
            cols[f"{p}a1_{ch}"] = np.full(n, -2.0)
            cols[f"{p}a2_{ch}"] = np.full(n, 1.0)
            if b_model is not None:
                for b in ("b1_model", "b1", "b2"):
                    cols[f"{p}{b}_{ch}"] = np.full(n, b_model)
    return cols
