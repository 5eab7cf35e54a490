"""The websocket ``/ws``: live frames out, the same commands as REST in.

Server to client::

    {"type": "hello", "schema": [...], "schema_id": 0, "params": {...}, "state": {...},
     "presets": [...], "spec": [...], "access": {"control": true, "token_required": false}}
    {"type": "frames", "epoch": 0, "schema_id": 0, "rows": [[...], ...], "sent_wall_s": 1.7e9}
    {"type": "params", "params": {...}}
    {"type": "state", "state": {...}}
    {"type": "schema", "schema": [...], "schema_id": 1}
    {"type": "error", "error": "<field>: <reason>", "id": ...}

A ``frames`` row holds the values of one frame in schema order (NaN and infinities as ``null``),
without names: the names are those of the ``hello`` or ``schema`` message with the same
``schema_id`` (a ``schema`` message comes whenever the fields change, e.g. the twin on or off,
before the first row of the new layout). ``epoch`` counts restarts (reset, preset).

Client to server (each acts exactly like its REST twin, through the same validation)::

    {"type": "set", "params": {"tether_density_kg_per_m": 0.3, "speed": 2}}
    {"type": "control", "action": "start" | "pause" | "step" | "reset", "seed": 7}
    {"type": "preset", "name": "paper", "seed": 7}

A refused message gets an ``error`` reply (with the request's ``id`` if it had one: a short token
of letters, digits and ``_.:-``, or an integer) and the connection stays open, whatever was sent:
any JSON value, any bytes (binary frames), lone surrogates, huge numbers. While one error reply
still waits to be sent, further refusals are counted and reported together as ``"N messages
refused: <last reason>"``: a flood is answered in full, never dropped silently. Success is visible
in the ``params``/``state`` broadcasts to every client.

Clients are capped per role (``TETHERLAB_MAX_VIEWERS``, ``TETHERLAB_MAX_CONTROLLERS``): viewers
have their own cap, so a room full of them never takes the token holder's slot (close 1013 when a
role is full).

Access: a browser ``Origin`` other than this server's (or ``TETHERLAB_ALLOWED_ORIGINS``) is refused
at the handshake (HTTP 403). A client without the lab token, when one is configured, is a viewer:
it receives everything, and its ``set``/``control``/``preset`` get
``{"type": "error", "error": "token: control needs the lab token"}`` (``hello.access.control`` is
false). The token comes from the ``tetherlab_token`` cookie, ``?token=``, ``Authorization: Bearer``
or ``X-Tetherlab-Token`` of the handshake.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import ValidationError

from ..hub import Client
from ..lab import Lab, LabUnavailableError
from ..schemas import (
    MAX_BODY_BYTES,
    ControlRequest,
    PresetRequest,
    error_text,
    parse_json,
    safe_id,
    without_echo,
)
from .deps import CONTROL_REFUSED, access, origin_ok

log = logging.getLogger(__name__)

router = APIRouter()

MESSAGE_TYPES: tuple[str, ...] = ("set", "control", "preset")
#: Close code for a refused handshake (policy violation).
POLICY_VIOLATION = 1008
#: Close code when the client's role (viewer, controller) is at its cap.
TRY_AGAIN_LATER = 1013


__all__ = ["handle_message", "origin_ok", "router"]


async def handle_message(lab: Lab, data: str | bytes | None, *,
                         can_control: bool = True) -> dict[str, Any] | None:
    """Execute one client message.

    Parameters
    ----------
    lab : Lab
        The live lab.
    data : str or bytes
        The message as received.
    can_control : bool
        False for a viewer: well-formed ``set``/``control``/``preset`` messages are refused with
        :data:`~app.routes.deps.CONTROL_REFUSED` and nothing changes.

    Returns
    -------
    dict or None
        An ``error`` message for the sender (always JSON-encodable, ``"<field>: <reason>"``
        without the input), or None on success. It never raises.
    """
    try:
        return await _handle(lab, data, can_control)
    except LabUnavailableError as exc:
        return {"type": "error", "error": without_echo(str(exc))}
    except Exception:  # a defect must cost one reply, not the connection
        log.exception("websocket message handling failed")
        return {"type": "error", "error": "message: could not be handled"}


async def _handle(lab: Lab, data: str | bytes | None,
                  can_control: bool) -> dict[str, Any] | None:
    if data is None:
        return {"type": "error", "error": "message: empty"}
    size = len(data) if isinstance(data, bytes) else len(data.encode("utf-8", "surrogatepass"))
    if size > MAX_BODY_BYTES:
        return {"type": "error",
                "error": f"message: too large ({size} bytes; the limit is {MAX_BODY_BYTES})"}
    try:
        msg = parse_json(data)
    except ValueError as exc:
        return {"type": "error",
                "error": without_echo(str(exc).replace("body:", "message:", 1))}
    if not isinstance(msg, dict):
        return {"type": "error", "error": 'message: must be a JSON object with a "type"'}
    reply: dict[str, Any] = {"type": "error"}
    req_id = safe_id(msg.get("id"))
    if req_id is not None:
        reply["id"] = req_id
    kind = msg.get("type")
    if not isinstance(kind, str) or kind not in MESSAGE_TYPES:
        reply["error"] = f"type: must be one of {', '.join(MESSAGE_TYPES)}"
        return reply
    if not can_control:
        reply["error"] = CONTROL_REFUSED
        return reply
    fields = {k: v for k, v in msg.items() if k not in ("type", "id")}
    try:
        if kind == "set":
            params = msg.get("params")
            if not isinstance(params, dict):
                raise ValueError("params: must be a JSON object mapping parameter names to values")
            lab.update_params(params)
        elif kind == "control":
            control = ControlRequest.model_validate(fields)
            lab.run_control(control.action, control.seed)
        else:
            preset = PresetRequest.model_validate(fields)
            lab.preset(preset.name, preset.seed)
    except ValidationError as exc:
        reply["error"] = error_text(exc.errors())
    except ValueError as exc:
        reply["error"] = without_echo(str(exc))
    except LabUnavailableError as exc:
        reply["error"] = without_echo(str(exc))
    else:
        return None
    return reply


async def _receive_loop(websocket: WebSocket, lab: Lab, client: Client,
                        can_control: bool) -> None:
    while True:
        message = await websocket.receive()
        if message["type"] == "websocket.disconnect":
            return
        data = message.get("text")
        if data is None:
            data = message.get("bytes")
        reply = await handle_message(lab, data, can_control=can_control)
        if reply is not None:
            lab.hub.send_to(client, reply)


@router.websocket("/ws")
async def websocket_endpoint(websocket: WebSocket) -> None:
    """Stream frames to one client and take its commands (see the module docstring)."""
    lab: Lab | None = getattr(websocket.app.state, "lab", None)
    if lab is None or not lab.alive or not origin_ok(websocket):
        await websocket.close(code=POLICY_VIOLATION)  # before accept: HTTP 403
        return
    rights = access(websocket)
    role = "controller" if rights["control"] else "viewer"
    await websocket.accept()
    if not lab.hub.has_room(role):
        warn = getattr(websocket.app.state, "warn", None)
        if warn is not None:
            warn(f"ws-full-{role}", "websocket: %s refused, %ss at their cap", role, role)
        await websocket.close(code=TRY_AGAIN_LATER, reason=f"too many {role}s")
        return
    client = lab.connect(websocket.send_text, hello_extra={"access": rights}, role=role)
    pump = asyncio.create_task(client.pump(), name="ws-pump")
    pump.add_done_callback(_pump_done)
    try:
        await _receive_loop(websocket, lab, client, rights["control"])
    except WebSocketDisconnect:
        pass
    except (OSError, RuntimeError) as exc:  # the peer vanished mid-receive: not an error
        log.debug("websocket client ended: %r", exc)
    except Exception:  # never let one client's connection take anything else down
        log.exception("websocket client error; closing its connection")
    finally:
        lab.hub.disconnect(client)
        pump.cancel()


def _pump_done(task: asyncio.Task[None]) -> None:
    """Log why a client's pump ended (a vanished peer; the receive side then sees a disconnect)."""
    if not task.cancelled() and task.exception() is not None:
        log.debug("websocket send ended: %r", task.exception())
