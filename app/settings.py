"""Deployment settings of the web server, read from ``TETHERLAB_*`` environment variables.

Only where and how the server listens lives here; every physical parameter belongs to
:mod:`sim_core.params` and changes through the params API.

Examples
--------
::

    TETHERLAB_PORT=8001 TETHERLAB_TOKEN=s3cret tetherlab serve
"""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Where the server binds and whether clients must present a token.

    Attributes
    ----------
    host : str
        Interface to bind; loopback by default, so the dashboard is not reachable from other
        machines unless asked for.
    port : int
        TCP port (0 picks a free one).
    token : str or None
        If set, every request that changes the simulation (``PATCH``/``POST`` under ``/api`` and
        the ``/ws`` websocket) must carry it, as ``Authorization: Bearer <token>`` or as the
        ``token`` query parameter. Reading endpoints stay open.
    """

    model_config = SettingsConfigDict(env_prefix="TETHERLAB_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    token: str | None = None
