"""The engine's compiler helpers (sim_core._jit): the tuple loader, uncounted views, the cache's
directory."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from numba import njit
from numba.core.errors import TypingError

from sim_core import _jit
from sim_core._jit import borrowed, fixed_tuple


@njit
def _tuple_of_94(a):
    return fixed_tuple(a, 94)


@njit
def _tuple_of_3(a):
    return fixed_tuple(a, 3)


@njit
def _scale_through_borrowed(a, factor, times):
    """Scale ``a`` in place through an uncounted view and a slice of it, ``times`` times."""
    total = 0.0
    for _ in range(times):
        b = borrowed(a)
        head = b[: b.shape[0] // 2]
        for i in range(b.shape[0]):
            b[i] *= factor
        total += head[0]
    return total


@njit
def _rows_of_borrowed(a):
    b = borrowed(a)
    out = 0.0
    for f in range(b.shape[0]):
        row = b[f]
        out += row[0] * 10.0 ** f
    return out


def test_fixed_tuple_is_the_leading_elements_in_order():
    rng = np.random.default_rng(0)
    a = rng.normal(size=100)
    assert _tuple_of_94(a) == tuple(a[:94])
    assert _tuple_of_3(np.arange(7, dtype=np.int64)) == (0, 1, 2)


def test_fixed_tuple_needs_a_constant_length():
    @njit
    def variable(a, n):
        return fixed_tuple(a, n)

    with pytest.raises(TypingError, match="compile-time constant"):
        variable(np.zeros(4), 4)


def test_borrowed_view_reads_and_writes_the_owners_memory():
    a = np.arange(1.0, 9.0)
    head = _scale_through_borrowed(a, 2.0, 3)
    np.testing.assert_array_equal(a, np.arange(1.0, 9.0) * 8.0)
    assert head == 2.0 + 4.0 + 8.0  # the slice of the view saw each write
    b = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    assert _rows_of_borrowed(b) == 1.0 + 30.0 + 500.0


def test_borrowed_views_leave_the_owner_alive_and_its_count_alone():
    """A million uncounted views neither free the owner's memory nor leak references to it."""
    a = np.ones(16)
    before = sys.getrefcount(a)
    _scale_through_borrowed(a, 1.0, 1_000_000)
    assert sys.getrefcount(a) == before
    np.testing.assert_array_equal(a, np.ones(16))
    a[:] = 3.0  # the memory is still the owner's to write
    assert _scale_through_borrowed(a, 1.0, 1) == 3.0


def test_borrowed_takes_arrays_only():
    @njit
    def scalar(x):
        return borrowed(x)

    with pytest.raises(TypingError, match="must be an array"):
        scalar(1.0)


def test_cache_directory_is_named_by_every_compiled_source(tmp_path, monkeypatch):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    here = _jit.cache_dir()
    assert here.parent == tmp_path
    assert here.name == f"tetherlab-{_jit.source_hash()}"
    assert "engine.py" in _jit.SOURCES and "cable.py" in _jit.SOURCES


def test_source_hash_changes_with_any_compiled_source(tmp_path, monkeypatch):
    for name in _jit.SOURCES:
        (tmp_path / name).write_text(f"# {name}\n")
    monkeypatch.setattr(_jit, "HERE", tmp_path)
    first = _jit.source_hash()
    (tmp_path / "cable.py").write_text("# changed\n")
    assert _jit.source_hash() != first


def test_unwritable_package_cache_falls_back_to_the_temporary_directory(tmp_path, monkeypatch):
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setattr(_jit, "_writable", lambda path: False)
    monkeypatch.setattr(_jit.tempfile, "gettempdir", lambda: str(tmp_path))
    assert _jit.cache_dir().parent == tmp_path / "tetherlab-numba-cache"


def test_with_frame_room_returns_and_raises_what_the_call_does():
    assert _jit.with_frame_room(lambda: 42) == 42

    def deep(n):
        return 0 if n == 0 else 1 + deep(n - 1)

    assert _jit.with_frame_room(lambda: deep(500)) == 500
    with pytest.raises(ZeroDivisionError):
        _jit.with_frame_room(lambda: 1 / 0)
