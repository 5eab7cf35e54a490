"""The prefilter against its design: the pre-warped bilinear Butterworth (-3 dB exactly at the
cut-off, unit DC gain), started in steady state and equal to its difference equation; a cut-off of
0 rad/s passes the data through."""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest
from reference_models import Prefilter


def _response(f: Prefilter, w: float, T_s: float) -> complex:
    z = cmath.exp(-1j * w * T_s)
    return (f.b0 + f.b1 * z + f.b2 * z * z) / (1.0 + f.a1 * z + f.a2 * z * z)


@pytest.mark.parametrize(("cutoff_radps", "T_s"), [(10.0, 0.02), (40.0, 0.01)])
def test_the_prefilter_is_the_prewarped_butterworth(cutoff_radps: float, T_s: float) -> None:
    f = Prefilter(cutoff_radps, T_s, (1,))
    assert abs(_response(f, 0.0, T_s)) == pytest.approx(1.0, rel=1e-12)
    assert abs(_response(f, cutoff_radps, T_s)) == pytest.approx(1 / math.sqrt(2), rel=1e-12)
    # Butterworth: |H|^2 = 1 / (1 + (tan(wT/2) / tan(wc T/2))^4) at every frequency.
    for w in (0.3 * cutoff_radps, 2.0 * cutoff_radps):
        ratio = math.tan(w * T_s / 2) / math.tan(cutoff_radps * T_s / 2)
        assert abs(_response(f, w, T_s)) ** 2 == pytest.approx(1 / (1 + ratio**4), rel=1e-12)


def test_the_prefilter_starts_in_steady_state_and_follows_its_difference_equation() -> None:
    f = Prefilter(10.0, 0.02, (2,))
    rng = np.random.default_rng(8)
    v = rng.standard_normal((40, 2)) + np.array([3.0, -2.0])
    out = np.array([f(x) for x in v])
    np.testing.assert_allclose(out[0], v[0], rtol=1e-12)
    # Reference: y[n] = b0 v[n] + b1 v[n-1] + b2 v[n-2] - a1 y[n-1] - a2 y[n-2], with the past at
    # the first sample's steady state.
    vp, yp = [v[0], v[0]], [v[0], v[0]]
    for n in range(len(v)):
        y = f.b0 * v[n] + f.b1 * vp[0] + f.b2 * vp[1] - f.a1 * yp[0] - f.a2 * yp[1]
        np.testing.assert_allclose(out[n], y, rtol=1e-9, atol=1e-12)
        vp, yp = [v[n], vp[0]], [y, yp[0]]


def test_a_zero_cutoff_passes_the_data_through() -> None:
    f = Prefilter(0.0, 0.02, (3,))
    v = np.array([1.0, -2.0, 3.0])
    assert f(v) is v and not f.enabled and not f.started
    assert np.array_equal(f.z1, np.zeros(3)) and np.array_equal(f.z2, np.zeros(3))
