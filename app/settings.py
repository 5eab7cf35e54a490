"""Deployment settings of the web server, read from ``TETHERLAB_*`` environment variables.

Only where and how the server listens, who may control it and whether the 3D view runs live here;
every physical parameter belongs to :mod:`sim_core.params` and changes through the params API.

Examples
--------
::

    TETHERLAB_PORT=8001 TETHERLAB_TOKEN=s3cret tetherlab serve
    TETHERLAB_ALLOWED_ORIGINS=https://lab.example.org tetherlab serve --host 0.0.0.0
    TETHERLAB_VISER=0 tetherlab serve          # no 3D view (/viser/ is not served)
"""

from __future__ import annotations

import ipaddress
import secrets
from typing import Annotated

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
    """

    model_config = SettingsConfigDict(env_prefix="TETHERLAB_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    token: str | None = Field(default=None, repr=False)
    allowed_origins: Annotated[list[str], NoDecode] = Field(default_factory=list)
    viser: bool = True
    viser_port: int = Field(default=0, ge=0, le=65535)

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
