#!/bin/sh
# The image's entrypoint: give numba a writable copy of the engine compiled at build time, then
# run the command ("tetherlab serve ...", "dask scheduler", "dask worker ...").
#
# numba loads a cache only from a directory it can also write (it creates a temporary file there
# first); the build's cache in /opt/tetherlab/numba-cache belongs to root and is read-only to the
# server's user, whatever its uid (10001, or an arbitrary one as OpenShift runs images), and with
# --read-only. Its index is keyed by the sources' content hashes, not by file times, so a copy
# (about 3 MB, a few milliseconds) is as good as the original. /tmp is writable in a container's
# own layer and is a tmpfs under --read-only (`--read-only --tmpfs /tmp`).
#
# NUMBA_CACHE_DIR set by the caller wins (e.g. a volume that keeps a cache of its own).
# A command run without this entrypoint (podman exec) finds the copy too: sim_core._jit falls
# back to $TMPDIR/tetherlab-numba-cache where the package's own directory is not writable.
set -eu

SEED=/opt/tetherlab/numba-cache
if [ -z "${NUMBA_CACHE_DIR:-}" ] && [ -d "$SEED" ]; then
    for dir in "${TMPDIR:-/tmp}" "${HOME:-/nonexistent}"; do
        target="$dir/tetherlab-numba-cache"
        if mkdir -p "$target" 2>/dev/null && cp -R "$SEED/." "$target/" 2>/dev/null; then
            NUMBA_CACHE_DIR=$target
            export NUMBA_CACHE_DIR
            break
        fi
    done
    if [ -z "${NUMBA_CACHE_DIR:-}" ]; then
        echo "tetherlab: no writable directory for numba's cache (tried ${TMPDIR:-/tmp} and" \
             "\$HOME); with --read-only, mount a tmpfs at /tmp" >&2
        exit 1
    fi
fi
exec "$@"
