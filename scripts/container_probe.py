#!/usr/bin/env python3
"""Probe a running tetherlab server from outside, as a user of the container would.

Usage::

    python scripts/container_probe.py BASE_URL TOKEN [--wait S] [--pid PID] [--ws-timeout S]

Each check prints one ``PASS name: detail`` or ``FAIL name: detail`` line; the closing line is
``container probe: N passed, N failed``. Exit status 0 if every check passed, 1 otherwise, 2 if
the server never became reachable.

Checks (in this order, so that the access-control checks cannot disturb the telemetry check):

- ``health``: ``GET /api/health`` answers 200 with JSON ``status: ok``;
- ``dashboard``: ``GET /`` answers 200 with an HTML page;
- ``dashboard-assets``: every local script and stylesheet the page names answers 200 (proves the
  image's ``static/`` directory and plotly bundle are found at run time);
- ``viser``: ``GET /viser/`` answers 200 with an HTML page, and ``viser-assets``: the page's
  local scripts and stylesheets answer 200 (viser's client build is in the image);
- ``ws-frames``: ``/ws`` (token in the query) sends ``hello`` and then a non-empty ``frames``
  message; if the loop is paused it is started once over the socket;
- ``control-refused-*``: ``PATCH /api/params`` without a token / with a wrong token, and
  ``POST /api/control`` without a token, answer 401 or 403;
- ``control-accepted-*``: ``PATCH /api/params`` (setting one parameter to its current value, so
  nothing changes) with the token as ``Authorization: Bearer``, ``X-Tetherlab-Token`` and
  ``?token=`` answers 200, and ``POST /api/control`` ``start`` with the token answers 200.

Only the standard library and ``websockets`` (a tetherlab dependency) are used.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


@dataclass
class Reply:
    """An HTTP answer: status, headers (lower-case names) and body; status 0 if none came."""

    status: int
    headers: dict[str, str] = field(default_factory=dict)
    body: bytes = b""
    error: str = ""

    def json(self) -> Any:
        return json.loads(self.body.decode("utf-8"))

    def text(self) -> str:
        return self.body.decode("utf-8", "replace")

    def describe(self) -> str:
        if self.status == 0:
            return f"no answer ({self.error})"
        snippet = self.text().strip().replace("\n", " ")[:160]
        return f"HTTP {self.status}" + (f" {snippet!r}" if snippet else "")


def request(method: str, url: str, *, body: Any = None, headers: dict[str, str] | None = None,
            timeout: float = 10.0) -> Reply:
    """One HTTP request; never raises for HTTP errors or refused connections."""
    data = None
    hdrs = dict(headers or {})
    if body is not None:
        data = json.dumps(body).encode("utf-8")
        hdrs.setdefault("Content-Type", "application/json")
    req = urllib.request.Request(url, data=data, method=method, headers=hdrs)
    try:
        with urllib.request.urlopen(req, timeout=timeout) as resp:
            return Reply(resp.status, {k.lower(): v for k, v in resp.headers.items()}, resp.read())
    except urllib.error.HTTPError as exc:
        return Reply(exc.code, {k.lower(): v for k, v in exc.headers.items()}, exc.read())
    except (urllib.error.URLError, OSError, TimeoutError) as exc:
        return Reply(0, error=str(getattr(exc, "reason", exc)))


class Probe:
    """Runs named checks and records PASS/FAIL lines."""

    def __init__(self, base_url: str, token: str) -> None:
        self.base = base_url.rstrip("/")
        self.token = token
        self.passed: list[str] = []
        self.failed: list[str] = []

    def url(self, path: str, **query: str) -> str:
        url = self.base + path
        return url + ("?" + urllib.parse.urlencode(query) if query else "")

    def record(self, name: str, ok: bool, detail: str) -> bool:
        (self.passed if ok else self.failed).append(name)
        print(f"{'PASS' if ok else 'FAIL'} {name}: {detail}", flush=True)
        return ok

    def check(self, name: str, fn: Callable[[], tuple[bool, str]]) -> bool:
        try:
            ok, detail = fn()
        except Exception as exc:
            ok, detail = False, f"{type(exc).__name__}: {exc}"
        return self.record(name, ok, detail)

    # ---------------------------------------------------------------------------------------

    def wait(self, timeout_s: float, pid: int | None) -> bool:
        """Poll /api/health until it answers 200 (False on timeout or if ``pid`` exits)."""
        deadline = time.monotonic() + timeout_s
        last = Reply(0, error="not asked yet")
        while time.monotonic() < deadline:
            if pid is not None and not _alive(pid):
                print(f"server process {pid} exited before /api/health answered "
                      f"(last: {last.describe()})", flush=True)
                return False
            last = request("GET", self.url("/api/health"), timeout=2)
            if last.status == 200:
                return True
            time.sleep(0.25)
        print(f"/api/health did not answer 200 within {timeout_s:g} s (last: {last.describe()})",
              flush=True)
        return False

    def health(self) -> tuple[bool, str]:
        r = request("GET", self.url("/api/health"))
        if r.status != 200:
            return False, r.describe()
        data = r.json()
        return data.get("status") == "ok", f"HTTP 200 {json.dumps(data)}"

    def html_page(self, path: str) -> tuple[bool, str]:
        r = request("GET", self.url(path))
        if r.status != 200:
            return False, f"GET {path}: {r.describe()}"
        ctype = r.headers.get("content-type", "")
        is_html = "text/html" in ctype and re.search(r"<html|<!doctype html", r.text(), re.I)
        return bool(is_html), f"GET {path}: HTTP 200, {ctype}, {len(r.body)} bytes"

    def assets(self, path: str) -> tuple[bool, str]:
        """Every same-origin ``<script src>`` and ``<link href>`` of the page at ``path``."""
        page = request("GET", self.url(path))
        if page.status != 200:
            return False, f"GET {path}: {page.describe()}"
        refs = re.findall(r"<script[^>]*\ssrc=[\"']([^\"']+)[\"']", page.text(), re.I)
        refs += re.findall(r"<link[^>]*\shref=[\"']([^\"']+)[\"']", page.text(), re.I)
        page_url = self.url(path)
        local = []
        for ref in refs:
            absolute = urllib.parse.urljoin(page_url, ref)
            if absolute.startswith(self.base + "/") and absolute not in local:
                local.append(absolute)
        if not local:
            return True, f"{path} names no local scripts or stylesheets"
        bad = []
        for absolute in local:
            r = request("GET", absolute)
            if r.status != 200:
                bad.append(f"{absolute[len(self.base):]} -> {r.describe()}")
        if bad:
            return False, f"{len(bad)} of {len(local)} failed: " + "; ".join(bad)
        shown = ", ".join(a[len(self.base):] for a in local[:6])
        return True, f"{len(local)} loaded ({shown}{', ...' if len(local) > 6 else ''})"

    def ws_frames(self, timeout_s: float) -> tuple[bool, str]:
        from websockets.sync.client import connect

        ws_url = "ws" + self.url("/ws", token=self.token)[len("http"):]
        seen: list[str] = []
        fields: list[str] = []
        started = False
        with connect(ws_url, open_timeout=10, close_timeout=2, max_size=None) as ws:
            deadline = time.monotonic() + timeout_s
            nudge_at = time.monotonic() + min(3.0, timeout_s / 2)
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False, (f"no non-empty 'frames' message within {timeout_s:g} s "
                                   f"(received types: {seen or 'none'})")
                try:
                    raw = ws.recv(timeout=min(left, 1.0))
                except TimeoutError:
                    raw = None
                if raw is not None:
                    msg = json.loads(raw)
                    kind = msg.get("type", "?")
                    seen.append(kind)
                    if kind in ("hello", "schema"):
                        # Names travel once, in hello and schema; frames carry rows only.
                        fields = [f.get("name", "?") for f in msg.get("schema") or []]
                    if kind == "frames" and msg.get("rows"):
                        return True, (f"'frames' after {seen[:-1] or 'nothing'}: "
                                      f"{len(msg['rows'])} rows x {len(fields)} fields")
                if not started and time.monotonic() >= nudge_at:
                    # Paused flight: ask the loop to start, as the dashboard's button would.
                    ws.send(json.dumps({"type": "control", "action": "start"}))
                    started = True

    def control(self) -> None:
        params = request("GET", self.url("/api/params"))
        if params.status != 200:
            self.record("control-params-read", False, f"GET /api/params: {params.describe()}")
            return
        values = params.json()
        name = "speed" if "speed" in values else next(
            (k for k, v in values.items() if isinstance(v, int | float)
             and not isinstance(v, bool)), None)
        if name is None:
            self.record("control-params-read", False, "GET /api/params has no numeric field")
            return
        change = {name: values[name]}
        patch = f"PATCH /api/params {json.dumps(change)}"

        def refused(headers: dict[str, str], query: dict[str, str], what: str):
            def run() -> tuple[bool, str]:
                r = request("PATCH", self.url("/api/params", **query), body=change,
                            headers=headers)
                return r.status in (401, 403), f"{patch} {what}: {r.describe()}"
            return run

        def accepted(headers: dict[str, str], query: dict[str, str], what: str):
            def run() -> tuple[bool, str]:
                r = request("PATCH", self.url("/api/params", **query), body=change,
                            headers=headers)
                return r.status == 200, f"{patch} {what}: {r.describe()[:60]}"
            return run

        wrong = self.token + "-wrong"
        self.check("control-refused-no-token", refused({}, {}, "without a token"))
        self.check("control-refused-wrong-token",
                   refused({"Authorization": f"Bearer {wrong}"}, {}, "with a wrong token"))

        def control_refused() -> tuple[bool, str]:
            r = request("POST", self.url("/api/control"), body={"action": "start"})
            return r.status in (401, 403), f"POST /api/control without a token: {r.describe()}"

        self.check("control-refused-post", control_refused)
        self.check("control-accepted-bearer",
                   accepted({"Authorization": f"Bearer {self.token}"}, {},
                            "with Authorization: Bearer"))
        self.check("control-accepted-x-tetherlab-token",
                   accepted({"X-Tetherlab-Token": self.token}, {}, "with X-Tetherlab-Token"))
        self.check("control-accepted-query", accepted({}, {"token": self.token}, "with ?token="))

        def control_accepted() -> tuple[bool, str]:
            r = request("POST", self.url("/api/control"), body={"action": "start"},
                        headers={"Authorization": f"Bearer {self.token}"})
            return r.status == 200, f"POST /api/control start with the token: {r.describe()[:60]}"

        self.check("control-accepted-post", control_accepted)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie still answers kill(0); look at its state where /proc is available.
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    parser.add_argument("base_url", help="e.g. http://127.0.0.1:8000")
    parser.add_argument("token", help="the TETHERLAB_TOKEN the server was started with")
    parser.add_argument("--wait", type=float, default=60.0, metavar="S",
                        help="seconds to wait for /api/health to answer 200 first (default 60)")
    parser.add_argument("--pid", type=int, help="server process: stop waiting if it exits")
    parser.add_argument("--ws-timeout", type=float, default=20.0, metavar="S",
                        help="seconds to wait for a frames message (default 20)")
    parser.add_argument("--wait-only", action="store_true",
                        help="only wait for /api/health (exit 0 once it answers 200)")
    args = parser.parse_args(argv)

    probe = Probe(args.base_url, args.token)
    t0 = time.monotonic()
    if not probe.wait(args.wait, args.pid):
        print("container probe: 0 passed, 1 failed (server not reachable)", flush=True)
        return 2
    print(f"server healthy after {time.monotonic() - t0:.1f} s at {probe.base}", flush=True)
    if args.wait_only:
        return 0

    probe.check("health", probe.health)
    probe.check("dashboard", lambda: probe.html_page("/"))
    probe.check("dashboard-assets", lambda: probe.assets("/"))
    if probe.check("viser", lambda: probe.html_page("/viser/")):
        probe.check("viser-assets", lambda: probe.assets("/viser/"))
    probe.check("ws-frames", lambda: probe.ws_frames(args.ws_timeout))
    probe.control()

    print(f"container probe: {len(probe.passed)} passed, {len(probe.failed)} failed", flush=True)
    if probe.failed:
        print("failed checks: " + ", ".join(probe.failed), flush=True)
    return 0 if not probe.failed else 1


if __name__ == "__main__":
    sys.exit(main())
