"""What the browser tests share: the browser they drive, how it is launched, small helpers.

Not a test module. The browser tests import it as ``browser_support`` (pytest puts this folder,
which has no ``__init__.py``, on ``sys.path``).

The tests drive Debian's chromium (``/usr/bin/chromium``) through Playwright. When Playwright or
chromium is missing they are skipped, except under CI (``CI`` set to anything but ``""``, ``0`` or
``false``), where that is a failure: see :func:`browser_problem` and ``conftest.py`` here.
"""

from __future__ import annotations

import json
import os
import time
import urllib.request
from pathlib import Path
from typing import Any

import pytest

try:
    from playwright import sync_api
except ImportError:  # reported by browser_problem()
    sync_api = None

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = "/usr/bin/chromium"
_COMMON_ARGS = [
    "--no-sandbox",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
#: The charts need no GPU (plotly draws SVG); without one the 3D view cannot get WebGL.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", *_COMMON_ARGS[1:]]
#: WebGL through SwiftShader (the CPU), for the 3D view. Never with ``--disable-gpu``.
WEBGL_ARGS = [
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
    *_COMMON_ARGS[1:],
]
LOOPBACK = {"127.0.0.1", "localhost", "::1", "[::1]"}


# The time axis's range of every chart drawn against time: {chart id: [lo, hi]}.
TIME_AXES_JS = """() => Object.fromEntries([...document.querySelectorAll('.js-plotly-plot')]
  .filter((gd) => Object.keys(gd._fullLayout || {}).some((k) => /^xaxis\\d*$/.test(k)
    && gd._fullLayout[k].title?.text === 't (s)'))
  .map((gd) => [gd.id, gd._fullLayout.xaxis.range]))"""


def in_ci() -> bool:
    """True under CI: ``CI`` set to anything but ``""``, ``0`` or ``false``."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false")


def browser_problem() -> str | None:
    """Why the browser tests cannot run here (None: they can)."""
    if sync_api is None:
        return "playwright is not installed (pip install -e '.[dev]')"
    if not Path(CHROMIUM).exists():
        return f"{CHROMIUM} is not installed (bash scripts/ensure_chromium.sh)"
    return None


def require_browser() -> None:
    """Skip the calling test when the browser is missing; under CI, fail it instead."""
    problem = browser_problem()
    if problem is None:
        return
    if in_ci():
        pytest.fail(f"browser tests cannot run under CI: {problem}", pytrace=False)
    pytest.skip(problem)


def rest(base: str, method: str, path: str, body: dict[str, Any] | None = None) -> Any:
    """A JSON request to the server at ``base``; its answer. The 60 s bound is for a loaded
    machine (a sweep's request waits for its flights)."""
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, method=method,
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=60) as resp:
        return json.loads(resp.read())


def wait_for(predicate, timeout_s: float, what: str, interval_s: float = 0.05):
    """Poll ``predicate`` until it returns something truthy; fail naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(interval_s)


def block_external(context: Any, blocked: list[str]) -> None:
    """Abort (and record in ``blocked``) every request of ``context`` that leaves the loopback."""
    from urllib.parse import urlsplit

    def guard(route: Any) -> None:
        url = route.request.url
        host = urlsplit(url).hostname or ""
        if url.startswith(("http://", "https://", "ws://", "wss://")) and host not in LOOPBACK:
            blocked.append(url)
            route.abort()
        else:
            route.continue_()

    context.route("**/*", guard)


def decode_png(data: bytes):
    """A PNG (as Playwright's screenshots are) as an ``(h, w, 3)`` int16 numpy array of RGB.

    Pillow decodes it when installed (viser brings it in through imageio); otherwise a minimal
    decoder handles what Chromium writes: 8-bit greyscale, RGB or RGBA, not interlaced.
    """
    import numpy as np

    try:
        from PIL import Image
    except ImportError:
        return _decode_png_plain(data).astype(np.int16)
    import io

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), dtype=np.int16)


def _decode_png_plain(data: bytes):
    import struct
    import zlib

    import numpy as np

    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError("not a PNG")
    pos, idat, header = 8, [], None
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + length]
        pos += 12 + length
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
    if header is None:
        raise ValueError("PNG without IHDR")
    width, height, depth, colour, _, _, interlace = header
    channels = {0: 1, 2: 3, 6: 4}.get(colour)
    if depth != 8 or channels is None or interlace:
        raise ValueError(f"unsupported PNG: depth {depth}, colour type {colour}, "
                         f"interlace {interlace}")
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), dtype=np.uint8)
    stride = width * channels
    rows = raw.reshape(height, stride + 1)
    out = np.zeros((height, stride), dtype=np.uint8)
    prev = np.zeros(stride, dtype=np.int32)
    for y in range(height):
        kind, line = rows[y, 0], rows[y, 1:].astype(np.int32)
        if kind == 0:
            cur = line
        elif kind == 1:  # sub: a running sum along the row, per channel
            cur = (np.cumsum(line.reshape(-1, channels), axis=0) & 0xFF).reshape(-1)
        elif kind == 2:
            cur = (line + prev) & 0xFF
        else:  # average and Paeth depend on the decoded pixel to the left: one at a time
            cur = np.zeros(stride, dtype=np.int32)
            for x in range(stride):
                a = cur[x - channels] if x >= channels else 0
                b = prev[x]
                c = prev[x - channels] if x >= channels else 0
                if kind == 3:
                    pred = (a + b) >> 1
                elif kind == 4:
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                else:
                    raise ValueError(f"bad PNG filter {kind}")
                cur[x] = (line[x] + pred) & 0xFF
        out[y] = cur
        prev = cur
    img = out.reshape(height, width, channels)
    if channels == 1:
        img = np.repeat(img, 3, axis=2)
    return img[:, :, :3]
