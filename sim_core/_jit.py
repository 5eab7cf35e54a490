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
import tempfile
from pathlib import Path

import numba
from numba import njit, types
from numba.core import cgutils
from numba.core.errors import RequireLiteralValue, TypingError
from numba.extending import intrinsic
from numba.np.arrayobj import load_item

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


def _writable(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(path, os.W_OK)


def cache_dir() -> Path:
    """Where the engine's compiled code is cached: ``$NUMBA_CACHE_DIR``, else the package's
    ``__pycache__/numba`` or, where that is not writable (an installed package, a read-only
    image), ``tetherlab-numba-cache`` in the temporary directory; in a subdirectory named by
    :func:`source_hash`.

    numba loads a cache only from a directory it can write, and given a directory it has no
    fallback: an unwritable one stops the import. The temporary directory is where the
    container's entrypoint puts its copy of the image's cache, so a command run in a container
    without the entrypoint (``podman exec``) finds it there.
    """
    base = os.environ.get("NUMBA_CACHE_DIR")
    if not base:
        base = HERE / "__pycache__" / "numba"
        if not _writable(base):
            base = Path(tempfile.gettempdir()) / "tetherlab-numba-cache"
    return Path(base) / f"tetherlab-{source_hash()}"


numba.config.CACHE_DIR = str(cache_dir())  # read when each function below is decorated


#: Slots of CPython's frame stack that :func:`with_frame_room` reserves (8 bytes each: 2 MiB).
FRAME_ROOM_SLOTS = 1 << 18


def _call(fn):
    return fn()


def with_frame_room(fn):
    """``fn()``, called from a frame that reserves :data:`FRAME_ROOM_SLOTS` of CPython's frame
    stack, so that the deep recursion of a compile under it stays in one chunk of that stack.

    CPython 3.11 keeps the frames in 16 KiB chunks and unmaps a chunk as soon as the stack
    pops back out of it: numba's compile of the engine (type inference recursing through every
    callee) crossed a chunk boundary back and forth about 870,000 times, an mmap and a munmap
    each, 7-8 s of a 55-60 s cold compile. A frame whose code claims a large operand stack gets a
    chunk of its own, twice that size, and the frames of the calls made from it fill the other
    half.
    """
    deep = type(_call)(_call.__code__.replace(co_stacksize=FRAME_ROOM_SLOTS), {})
    return deep(fn)


def jit(fn):
    """Compile ``fn`` as every engine function is: cached on disk, without the GIL, and with
    numpy's floating-point semantics (a division by zero gives inf, not an exception)."""
    return njit(cache=True, nogil=True, error_model="numpy")(fn)


def jit_inline(fn):
    """:func:`jit`, inlined into its callers by numba itself: a step of the engine's loop. Each
    call of a compiled function that takes arrays costs their reference counts (atomic
    operations), which LLVM's inlining leaves in place; numba's does not."""
    return njit(cache=True, nogil=True, error_model="numpy", inline="always")(fn)


@intrinsic
def fixed_tuple(typingctx, array, length):
    """``tuple(array[:length])`` in compiled code, ``length`` a compile-time constant.

    numba's own ``to_fixed_tuple`` fills the tuple in a loop of ``tuple_setitem``, each of which
    copies the whole tuple: for the engine's 94 flight parameters that cost 4.6 us a call, more
    than a live step's whole flight. This loads the elements one after another into the tuple
    (``length`` loads and inserts, about 30 ns).
    """
    if not isinstance(length, types.IntegerLiteral):
        raise RequireLiteralValue("length: must be a compile-time constant")
    if not isinstance(array, types.Array) or array.ndim != 1:
        raise TypingError("array: must be a one-dimensional array")
    n = int(length.literal_value)
    tuple_type = types.UniTuple(array.dtype, n)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, value=args[0])
        shape = cgutils.unpack_tuple(builder, ary.shape, 1)
        strides = cgutils.unpack_tuple(builder, ary.strides, 1)
        out = context.get_constant_undef(tuple_type)
        for i in range(n):
            ptr = cgutils.get_item_pointer2(context, builder, ary.data, shape, strides,
                                            aryty.layout, [context.get_constant(types.intp, i)])
            out = builder.insert_value(out, load_item(context, builder, aryty, ptr), i)
        return out

    return tuple_type(array, length), codegen


@intrinsic
def borrowed(typingctx, array):
    """``array`` itself, without its reference count: a view that compiled code may use while
    the owner of its memory lives, as the engine's loop uses a flight's rows.

    numba counts every array's references with atomic increments and decrements: each inlined
    call, each slice and each variable that holds an array adds a pair, on the few arrays a step
    works on. In the engine's loop they were a third of a step's time. An array without a
    meminfo is not counted (numba's ``NRT_incref`` of a null is a no-op), so views taken from it
    are not either. The caller keeps the owner alive for as long as the view is used, and the
    view never leaves compiled code.
    """
    if not isinstance(array, types.Array):
        raise TypingError("array: must be an array")

    def codegen(context, builder, signature, args):
        src = context.make_array(array)(context, builder, value=args[0])
        out = context.make_array(array)(context, builder)
        for name in ("nitems", "itemsize", "data", "shape", "strides"):
            setattr(out, name, getattr(src, name))
        out.meminfo = cgutils.get_null_value(src.meminfo.type)
        out.parent = cgutils.get_null_value(src.parent.type)
        return out._getvalue()

    return array(array), codegen


__all__ = ["SOURCES", "borrowed", "cache_dir", "fixed_tuple", "jit", "jit_inline",
           "source_hash", "with_frame_room"]
