"""The container image: built with podman from the Dockerfile and run with ``podman run``.

``scripts/container_check.sh`` lints the Dockerfile, builds the image on a debootstrapped Debian
base, checks its config (non-root user, only port 8000, a healthcheck), runs it with its writable
layer, read-only with a tmpfs ``/tmp``, and read-only as an arbitrary uid, each until
``/api/health`` answers and each with the engine loaded from the build's numba cache (never
compiled at start), probes the first from outside (health, dashboard, ``/ws`` frames,
``/viser/``, token-protected control), and brings up ``compose.yaml`` (dashboard, Dask scheduler,
two workers) to run a sweep on that cluster. It prints each start's time; it asserts behaviour,
not times. It needs root, apt and the network to the package registries; a cold run takes
several minutes (the build compiles the engine), a warm one about a minute.

It runs in CI (``CI`` set), when selected by marker (``pytest -m container``) or with
``TETHERLAB_CONTAINER_TEST=1``; a plain local ``pytest`` skips it, so a developer's test run does
not rebuild the image. ``pytest -m "not container"`` leaves it out everywhere.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
from pathlib import Path

import pytest

pytestmark = pytest.mark.container

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "container_check.sh"
TIMEOUT_S = 1200.0


def _skip_reason(config: pytest.Config) -> str | None:
    wanted = (os.environ.get("CI", "").lower() not in ("", "0", "false")
              or os.environ.get("TETHERLAB_CONTAINER_TEST") == "1"
              or "container" in (config.getoption("markexpr", "") or "").replace(
                  "not container", ""))
    if not wanted:
        return ("opt-in outside CI: pytest -m container, or TETHERLAB_CONTAINER_TEST=1 "
                "(about 2 min cold, seconds warm)")
    if os.name != "posix" or not hasattr(os, "geteuid"):
        return "needs Linux"
    if os.geteuid() != 0:
        return "needs root (installs packages, mounts the image's file system, chroots)"
    if shutil.which("podman") is None and shutil.which("apt-get") is None:
        return "needs podman, or apt-get to install it"
    return None


def _tail(text: str, lines: int = 150) -> str:
    rows = text.splitlines()
    return "\n".join(rows[-lines:])


def test_image_builds_and_serves(pytestconfig: pytest.Config) -> None:
    reason = _skip_reason(pytestconfig)
    if reason:
        pytest.skip(reason)
    # Own session and process group: on a timeout the whole group gets SIGTERM first, so the
    # script's trap stops the server and unmounts before anything is killed.
    proc = subprocess.Popen(
        ["bash", str(SCRIPT)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL, text=True, start_new_session=True,
    )
    try:
        output, _ = proc.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            output, _ = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            output, _ = proc.communicate()
        pytest.fail(f"container_check.sh did not finish within {TIMEOUT_S:g} s; its output:\n"
                    + _tail(output or ""))
    assert proc.returncode == 0, (
        f"container_check.sh exited with status {proc.returncode}; its output:\n"
        + _tail(output)
    )
    assert "container probe:" in output and "0 failed" in output, _tail(output)
    for mode in ("writable", "read-only", "read-only-uid-123456"):
        assert f"{mode}: healthy after" in output, _tail(output)
    assert output.count("engine from the build's cache") == 3, _tail(output)
    if os.environ.get("TETHERLAB_CHECK_COMPOSE", "1") != "0":
        assert "the sweep ran on tcp://scheduler:8786" in output, _tail(output)
