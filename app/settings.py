"""Deployment settings of the web server, read from ``TETHERLAB_*`` environment variables.

Only where and how the server listens, who may control it and whether the 3D view runs live here;
every physical parameter belongs to :mod:`sim_core.params` and changes through the params API.

Examples
--------
::

    TETHERLAB_PORT=8001 TETHERLAB_TOKEN=s3cret tetherlab serve
    TETHERLAB_ALLOWED_ORIGINS=https://lab.example.org tetherlab serve --host 0.0.0.0
    TETHERLAB_VISER=0 tetherlab serve          # no 3D view (/viser/ is not served)
    TETHERLAB_ALLOWED_HOSTS=lab.local:8000 tetherlab serve   # a name for the open loopback lab
"""

from __future__ import annotations

import ipaddress
import logging
import secrets
import threading
import time
from pathlib import Path
from typing import Annotated
from urllib.parse import urlsplit

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict


def is_loopback(host: str) -> bool:
    """True for ``localhost``, 127.0.0.0/8 and ``::1`` (brackets allowed); false otherwise.

    Anything else, including ``0.0.0.0``, ``::``, the empty string (all interfaces) and every
    other host name, counts as exposed.
    """
    name = host.strip().strip("[]").lower()
    if name == "localhost":
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


def normalize_origin(origin: str) -> str:
    """``scheme://host[:port]`` in lower case without a trailing slash (the form browsers send)."""
    return origin.strip().rstrip("/").lower()


DEFAULT_PORTS: dict[str, int] = {"http": 80, "ws": 80, "https": 443, "wss": 443}


def split_host(value: str, default_port: int | None = None) -> tuple[str, int | None] | None:
    """``"Host"`` header text -> ``(name, port)``: lower case, IPv6 in brackets; None if malformed.

    ``default_port`` stands in for a missing port (browsers omit ``:80`` for ``http``).

    Examples
    --------
    >>> split_host("LocalHost:8000")
    ('localhost', 8000)
    >>> split_host("[::1]:8000")
    ('[::1]', 8000)
    >>> split_host("127.0.0.1", 80)
    ('127.0.0.1', 80)
    """
    text = value.strip().lower()
    if not text or len(text) > 300 or any(c <= " " or c in "/?#@\\" or c > "~" for c in text):
        return None
    try:
        parts = urlsplit("//" + text)
        name, port = parts.hostname, parts.port
    except ValueError:
        return None
    if not name:
        return None
    if ":" in name:
        name = f"[{name}]"
    return name, (port if port is not None else default_port)


def origin_parts(origin: str) -> tuple[str, str, int] | None:
    """``Origin`` -> ``(scheme, host, port)`` with the scheme's default port filled in."""
    text = normalize_origin(origin)
    try:
        parts = urlsplit(text)
    except ValueError:
        return None
    scheme = parts.scheme
    if scheme not in ("http", "https") or parts.path or parts.query or parts.fragment:
        return None
    host = split_host(parts.netloc, DEFAULT_PORTS[scheme])
    if host is None or host[1] is None:
        return None
    return scheme, host[0], host[1]


#: Host names of an open (loopback, no token) lab, besides ``TETHERLAB_ALLOWED_HOSTS``.
LOOPBACK_NAMES: tuple[str, ...] = ("127.0.0.1", "localhost", "[::1]")


class Settings(BaseSettings):
    """Where the server binds, who may control it, and whether the 3D view runs.

    Attributes
    ----------
    host : str
        Interface to bind; loopback by default, so the dashboard is not reachable from other
        machines unless asked for.
    port : int
        TCP port (0 picks a free one).
    token : str or None
        The lab token (``TETHERLAB_TOKEN``). When set, or when ``host`` is not a loopback address
        (then ``tetherlab serve`` generates one if unset), every request that changes the
        simulation must carry it: ``Authorization: Bearer <token>``, ``X-Tetherlab-Token:
        <token>``, the ``token`` query parameter, or the ``tetherlab_token`` cookie that a request
        with a valid ``?token=`` sets. Without it a client is a read-only viewer.
    allowed_origins : list of str
        Browser origins (``scheme://host:port``) accepted on websocket handshakes and changing
        requests besides the server's own (``TETHERLAB_ALLOWED_ORIGINS``, comma-separated), e.g.
        the public address of a reverse proxy that rewrites ``Host``.
    viser : bool
        Run the viser 3D view (``TETHERLAB_VISER``; on by default), served under ``/viser/``.
    viser_port : int
        Internal loopback port of the viser server (0: any free one; a busy one moves to the next).
    allowed_hosts : list of str
        ``Host`` names (``name`` or ``name:port``) an open lab answers besides ``127.0.0.1``,
        ``localhost`` and ``[::1]`` at its own port (``TETHERLAB_ALLOWED_HOSTS``,
        comma-separated). Requests naming any other host are refused (403) in open mode, which
        defeats DNS rebinding; with a token every host is served (the token guards control).
    max_viewers : int
        Websocket clients without control (``/ws`` and the 3D view each) served at once.
    max_controllers : int
        Websocket clients with control served at once; kept apart from the viewers' cap, so the
        token holder always finds a slot. In open mode every client controls and this cap is
        ``max_viewers`` (the loopback lab has one user).
    autostart : bool
        Step the flight as soon as the server starts (``TETHERLAB_AUTOSTART``, ``tetherlab serve
        --autostart``); by default a fresh server waits at t = 0, paused, with the default lesson.
    data_dir : pathlib.Path
        The directory whose ``.parquet`` recordings the dashboard may replay by relative path
        (``TETHERLAB_DATA_DIR``; ``runs`` under the working directory by default).
    """

    model_config = SettingsConfigDict(env_prefix="TETHERLAB_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    token: str | None = Field(default=None, repr=False)
    allowed_origins: Annotated[list[str], NoDecode] = Field(default_factory=list)
    viser: bool = True
    viser_port: int = Field(default=0, ge=0, le=65535)
    allowed_hosts: Annotated[list[str], NoDecode] = Field(default_factory=list)
    max_viewers: int = Field(default=200, ge=1, le=10_000)
    max_controllers: int = Field(default=8, ge=1, le=1000)
    # The live lab's start and its recordings (owner: app/lab.py, app/routes/replay.py).
    autostart: bool = False
    data_dir: Path = Path("runs")

    @field_validator("token", mode="before")
    @classmethod
    def _empty_token_is_none(cls, value: object) -> object:
        if isinstance(value, str) and not value.strip():
            return None
        return value

    @field_validator("allowed_origins", mode="before")
    @classmethod
    def _split_origins(cls, value: object) -> object:
        if isinstance(value, str):
            value = value.split(",")
        if isinstance(value, list | tuple):
            return [normalize_origin(str(v)) for v in value if str(v).strip()]
        return value

    @field_validator("allowed_hosts", mode="before")
    @classmethod
    def _split_hosts(cls, value: object) -> object:
        if isinstance(value, str):
            value = value.split(",")
        if isinstance(value, list | tuple):
            return [str(v).strip().lower() for v in value if str(v).strip()]
        return value

    def host_allowed(self, host_header: str | None, port: int | None, scheme: str = "http"
                     ) -> bool:
        """May an open lab serve a request whose ``Host`` header is ``host_header``?

        True for ``127.0.0.1``, ``localhost`` and ``[::1]`` at ``port`` (the bound port), and for
        every entry of :attr:`allowed_hosts` (a bare name at any port, ``name:port`` at that port).
        Always true when a token is configured.
        """
        if self.token_required:
            return True
        if not host_header:
            return False
        parsed = split_host(host_header, DEFAULT_PORTS.get(scheme, 80))
        if parsed is None:
            return False
        name, given_port = parsed
        if name in LOOPBACK_NAMES and (port is None or given_port == port):
            return True
        for entry in self.allowed_hosts:
            allowed = split_host(entry)
            if allowed is None:
                continue
            if allowed[0] == name and (allowed[1] is None or allowed[1] == given_port):
                return True
        return False

    @property
    def exposed(self) -> bool:
        """True when ``host`` is not a loopback address."""
        return not is_loopback(self.host)

    @property
    def token_required(self) -> bool:
        """Control needs the token: one is configured (explicitly, or generated for an exposed host)."""
        return bool(self.token)


def with_token(settings: Settings) -> tuple[Settings, bool]:
    """``settings`` with a lab token when one is needed: an exposed host and no ``TETHERLAB_TOKEN``.

    Returns
    -------
    settings : Settings
        The same object when nothing had to change, otherwise a copy with a generated token
        (:func:`secrets.token_urlsafe`).
    generated : bool
        True if the token was generated here (the caller should show it to the operator).
    """
    if settings.token or not settings.exposed:
        return settings, False
    return settings.model_copy(update={"token": secrets.token_urlsafe(24)}), True


class RateLimitedLog:
    """Warnings that stay readable under abuse: the first of a kind, then one per interval.

    ``warn(key, fmt, *args)`` logs at once the first time ``key`` is seen, then at most once per
    ``interval_s`` with the number of similar events suppressed meanwhile (``"... (417 more like
    this in the last 10 s)"``). Thread-safe (viser calls in from its own threads).

    Parameters
    ----------
    logger : logging.Logger
        Where the warnings go.
    interval_s : float
        Shortest time between two records of one key.
    """

    def __init__(self, logger: logging.Logger, interval_s: float = 10.0) -> None:
        self.logger = logger
        self.interval_s = interval_s
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self.total: dict[str, int] = {}

    def warn(self, key: str, fmt: str, *args: object, level: int = logging.WARNING) -> None:
        """Count one event of kind ``key``; log it unless one was logged within the interval."""
        now = time.monotonic()
        with self._lock:
            self.total[key] = self.total.get(key, 0) + 1
            last = self._last.get(key)
            if last is not None and now - last < self.interval_s:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return
            if len(self._last) > 1000:  # keys are a fixed vocabulary; never grow without bound
                self._last.clear()
                self._suppressed.clear()
            self._last[key] = now
            more = self._suppressed.pop(key, 0)
        if more:
            fmt += f" ({more} more like this in the last {self.interval_s:g} s)"
        self.logger.log(level, fmt, *args)
