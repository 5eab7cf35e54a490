"""Shared dependencies of the routers: the lab, the lab token and the origin check.

Access rules (see :class:`app.settings.Settings`):

* no token configured (loopback, no ``TETHERLAB_TOKEN``): every client may control;
* a token configured: a request controls only if it carries the token as
  ``Authorization: Bearer <t>``, ``X-Tetherlab-Token: <t>``, ``?token=<t>`` or the
  ``tetherlab_token`` cookie (set by any HTTP answer to a request with a valid ``?token=``).
  Without it the client is a read-only viewer: it reads everything, streams ``/ws`` and the 3D
  view, and every change is refused (``403`` over REST, an ``error`` message on ``/ws``);
* a browser ``Origin`` (websocket handshakes and changing requests) must be this server's own
  (same scheme, host and port as the request: ``http`` with the ``Host`` header) or one of
  ``TETHERLAB_ALLOWED_ORIGINS``; a request without ``Origin`` (scripts, tests) is accepted;
* in open mode (no token) the ``Host`` header itself must name the loopback lab (see
  :class:`app.main.HostGuardMiddleware`), so a page whose name rebinds to 127.0.0.1 is refused
  before any of this.
"""

from __future__ import annotations

import secrets
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request
from starlette.requests import HTTPConnection

from ..lab import Lab
from ..schemas import parse_json
from ..settings import DEFAULT_PORTS, Settings, origin_parts, split_host

#: Cookie that carries the token after one request with a valid ``?token=``.
TOKEN_COOKIE = "tetherlab_token"
#: Header that carries the token (besides ``Authorization: Bearer``).
TOKEN_HEADER = "x-tetherlab-token"
#: Query parameter that carries the token.
TOKEN_QUERY = "token"
#: The refusal text of every control attempt without the token (REST, websocket, viser).
CONTROL_REFUSED = "token: control needs the lab token"
ORIGIN_REFUSED = "origin: not allowed"

#: Body of the 403 answer to a changing request without the token.
FORBIDDEN_DETAIL: list[dict[str, Any]] = [
    {"loc": ["header", "authorization"], "msg": CONTROL_REFUSED, "type": "forbidden"}]
ORIGIN_FORBIDDEN_DETAIL: list[dict[str, Any]] = [
    {"loc": ["header", "origin"], "msg": ORIGIN_REFUSED, "type": "forbidden"}]
UNAVAILABLE_DETAIL: list[dict[str, Any]] = [
    {"loc": ["server"], "msg": "server: the simulation loop is not running",
     "type": "unavailable"}]


def get_lab(request: Request) -> Lab:
    """The application's :class:`~app.lab.Lab` (503 before startup or after shutdown)."""
    lab: Lab | None = getattr(request.app.state, "lab", None)
    if lab is None or not lab.alive:
        raise HTTPException(status_code=503, detail=UNAVAILABLE_DETAIL)
    return lab


def _settings(conn: HTTPConnection) -> Settings | None:
    return getattr(conn.app.state, "settings", None)


def lab_token(conn: HTTPConnection) -> str | None:
    """The token this server requires for control, or None if everyone may control."""
    settings = _settings(conn)
    return (settings.token or None) if settings is not None else None


def token_matches(given: str | None, expected: str) -> bool:
    """Constant-time comparison of a presented token with the lab token."""
    if not given:
        return False
    return secrets.compare_digest(given.encode("utf-8", "surrogatepass"),
                                  expected.encode("utf-8", "surrogatepass"))


def presented_tokens(conn: HTTPConnection) -> list[str]:
    """Every token the request carries: Bearer header, ``X-Tetherlab-Token``, query, cookie."""
    found: list[str] = []
    auth = conn.headers.get("authorization", "")
    scheme, _, value = auth.partition(" ")
    if scheme.lower() == "bearer" and value.strip():
        found.append(value.strip())
    header = conn.headers.get(TOKEN_HEADER, "").strip()
    if header:
        found.append(header)
    query = conn.query_params.get(TOKEN_QUERY, "")
    if query:
        found.append(query)
    cookie = conn.cookies.get(TOKEN_COOKIE, "")
    if cookie:
        found.append(cookie)
    return found


def token_ok(conn: HTTPConnection) -> bool:
    """True if this client may control: no token is configured, or the request carries it.

    Parameters
    ----------
    conn : starlette.requests.HTTPConnection
        An HTTP request or a websocket.
    """
    expected = lab_token(conn)
    if not expected:
        return True
    # Every candidate is compared (no early exit on the first match's position).
    results = [token_matches(given, expected) for given in presented_tokens(conn)]
    return any(results)


def own_origin(conn: HTTPConnection) -> tuple[str, str, int] | None:
    """``(scheme, host, port)`` this request was addressed to (``ws``/``wss`` as ``http(s)``)."""
    scheme = {"ws": "http", "wss": "https"}.get(conn.url.scheme, conn.url.scheme)
    if scheme not in DEFAULT_PORTS:
        return None
    host = split_host(conn.headers.get("host", ""), DEFAULT_PORTS[scheme])
    if host is None or host[1] is None:
        return None
    return scheme, host[0], host[1]


def origin_ok(conn: HTTPConnection) -> bool:
    """A browser's ``Origin`` must be this server or an allowed origin; none is accepted.

    Same origin means equal scheme, host and port (a missing port is the scheme's default), the
    request's own being ``http`` (``https`` behind TLS) and its ``Host`` header. Others are accepted
    only if listed in ``TETHERLAB_ALLOWED_ORIGINS``. ``Origin: null`` is refused.
    """
    origin = conn.headers.get("origin")
    if origin is None:
        return True
    given = origin_parts(origin)
    if given is None:
        return False
    own = own_origin(conn)
    if own is not None and given == own:
        return True
    settings = _settings(conn)
    allowed = settings.allowed_origins if settings is not None else []
    return any(origin_parts(entry) == given for entry in allowed)


def access(conn: HTTPConnection) -> dict[str, bool]:
    """``{"control": may this client control, "token_required": is a token configured}``."""
    return {"control": token_ok(conn), "token_required": bool(lab_token(conn))}


def require_token(request: Request) -> None:
    """Dependency of every changing endpoint: 403 from a foreign origin or without the token."""
    if not origin_ok(request):
        raise HTTPException(status_code=403, detail=ORIGIN_FORBIDDEN_DETAIL)
    if not token_ok(request):
        raise HTTPException(status_code=403, detail=FORBIDDEN_DETAIL)


UNSUPPORTED_MEDIA_DETAIL: list[dict[str, Any]] = [
    {"loc": ["header", "content-type"], "msg": "content-type: must be application/json",
     "type": "unsupported_media_type"}]


def is_json_content_type(value: str | None) -> bool:
    """True for ``application/json`` (any parameters) and ``application/*+json``."""
    if not value:
        return False
    mime = value.split(";", 1)[0].strip().lower()
    return mime == "application/json" or (mime.startswith("application/")
                                          and mime.endswith("+json"))


async def read_json_object(request: Request, what: str = "") -> dict[str, Any]:
    """The request body as a JSON object, read only now (after the token check).

    Raises
    ------
    HTTPException
        415 unless the body is declared ``application/json``.
    ValueError
        ``"body: ..."`` for malformed JSON, a bad encoding or a body that is not an object
        (``"body: must be a JSON object"``, then what the object holds, ``what``, if given).
    """
    if not is_json_content_type(request.headers.get("content-type")):
        raise HTTPException(status_code=415, detail=UNSUPPORTED_MEDIA_DETAIL)
    data = parse_json(await request.body())
    if not isinstance(data, dict):
        raise ValueError(f"body: must be a JSON object {what}".rstrip())
    return data


#: ``lab: LabDep`` in a route's signature injects the lab.
LabDep = Annotated[Lab, Depends(get_lab)]
