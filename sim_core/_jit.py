"""The engine's compiler: numba's settings and a cache keyed by every compiled source file.

numba's cache checks a cached function against its own source file only, while the engine's
loop inlines functions from several modules (the dynamics, the mixer, the estimator rows) and
freezes the layouts' offsets into its code. The cache therefore lives in a directory named by a
hash of all those files: a change in any of them compiles the engine afresh instead of loading
a stale one.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numba
from numba import njit

HERE = Path(__file__).resolve().parent
#: The files whose code or constants end up in the compiled engine.
SOURCES: tuple[str, ...] = (
    "_jit.py", "layout.py", "telemetry.py", "params.py", "quadrotor.py", "integrators.py",
    "tether.py", "references.py", "wind.py", "controller.py", "linear_plant.py",
    "estimator_rows.py", "cable.py", "engine.py")


def source_hash() -> str:
    """A short hash of :data:`SOURCES`' contents."""
    h = hashlib.sha256()
    for name in SOURCES:
        h.update((HERE / name).read_bytes())
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    """Where the engine's compiled code is cached: ``$NUMBA_CACHE_DIR`` (or the package's
    ``__pycache__/numba``), in a subdirectory named by :func:`source_hash`."""
    base = os.environ.get("NUMBA_CACHE_DIR") or str(HERE / "__pycache__" / "numba")
    return Path(base) / f"tetherlab-{source_hash()}"


numba.config.CACHE_DIR = str(cache_dir())  # read when each function below is decorated


def jit(fn):
    """Compile ``fn`` as every engine function is: cached on disk, without the GIL, and with
    numpy's floating-point semantics (a division by zero gives inf, not an exception)."""
    return njit(cache=True, nogil=True, error_model="numpy")(fn)


def jit_inline(fn):
    """:func:`jit`, inlined into its callers by numba itself: a step of the engine's loop. Each
    call of a compiled function that takes arrays costs their reference counts (atomic
    operations), which LLVM's inlining leaves in place; numba's does not."""
    return njit(cache=True, nogil=True, error_model="numpy", inline="always")(fn)


__all__ = ["SOURCES", "cache_dir", "jit", "jit_inline", "source_hash"]
