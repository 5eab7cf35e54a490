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

A controller's ``set`` messages are coalesced: those that arrive within one tick (20 ms) are
checked one by one as they arrive (a bad one gets its ``error`` at once and changes nothing) and
then applied together, the latest value per name winning, at most once per tick. Each connection
may send :data:`MESSAGE_RATE_PER_S` messages a second on average (bursts of
:data:`MESSAGE_BURST`); the excess is refused unread with :data:`RATE_REFUSED`, and the connection
stays open. So no client, however fast it sends, costs the 50 Hz loop more than one parameter
change per tick.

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
import time
from collections.abc import Callable
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import ValidationError

from ..hub import Client
from ..lab import Lab, LabUnavailableError
from ..schemas import (
    MAX_BODY_BYTES,
    ControlRequest,
    PresetRequest,
    check_speed,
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
#: Messages a connection may send per second on average (a slider dragged in the dashboard sends
#: one per animation frame, at most 60 a second).
MESSAGE_RATE_PER_S: float = 100.0
#: Messages a connection may send at once above that rate.
MESSAGE_BURST: int = 200
#: The refusal of a message over the rate (it is not read).
RATE_REFUSED = (f"message: more than {MESSAGE_RATE_PER_S:g} messages per second on this "
                "connection; not applied")
#: A connection's ``set`` messages are applied together at most this often: one tick.
SET_INTERVAL_S: float = 0.02


__all__ = ["SetCoalescer", "TokenBucket", "handle_message", "origin_ok", "router"]


class TokenBucket:
    """At most ``rate_per_s`` events a second on average, ``burst`` at once.

    Parameters
    ----------
    rate_per_s : float
        Tokens added per second.
    burst : int
        Capacity (and the initial fill).
    clock : callable
        Monotonic seconds (a test passes its own).
    """

    def __init__(self, rate_per_s: float, burst: int,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.rate_per_s = rate_per_s
        self.burst = float(burst)
        self.clock = clock
        self.tokens = float(burst)
        self.last = clock()

    def take(self) -> bool:
        """Spend one token if there is one (True), else False."""
        now = self.clock()
        self.tokens = min(self.burst, self.tokens + (now - self.last) * self.rate_per_s)
        self.last = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class SetCoalescer:
    """One connection's checked ``set`` changes, applied together at most once per interval.

    :meth:`add` merges a change (later values of a name replace earlier ones); the merged change
    is applied at once when the last application is at least ``interval_s`` ago, else when that
    interval ends. A change that fails when applied (e.g. the lab went into a replay meanwhile)
    is reported to the connection with the id of the last message merged into it.

    Parameters
    ----------
    lab : Lab
        The live lab.
    reply : callable
        ``reply(message)``: queues an ``error`` message for the connection.
    interval_s : float
        Shortest time between two applications.
    """

    def __init__(self, lab: Lab, reply: Callable[[dict[str, Any]], None],
                 interval_s: float = SET_INTERVAL_S) -> None:
        self.lab = lab
        self.reply = reply
        self.interval_s = interval_s
        self.pending: dict[str, Any] = {}
        self.pending_id: str | int | None = None
        self.merged = 0
        self.applied = 0
        self._last_apply = -float("inf")
        self._timer: asyncio.TimerHandle | None = None

    def add(self, params: dict[str, Any], req_id: str | int | None) -> None:
        """Merge one checked change; apply now or at the end of the current interval."""
        self.pending.update(params)
        self.pending_id = req_id
        self.merged += 1
        if self._timer is not None:
            return
        wait = self._last_apply + self.interval_s - time.monotonic()
        if wait <= 0:
            self.flush()
        else:
            self._timer = asyncio.get_running_loop().call_later(wait, self.flush)

    def flush(self) -> None:
        """Apply the merged change now (nothing to do if none is pending)."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if not self.pending:
            return
        changes, req_id = self.pending, self.pending_id
        self.pending, self.pending_id = {}, None
        self._last_apply = time.monotonic()
        self.applied += 1
        try:
            self.lab.update_params(changes)
        except (ValueError, LabUnavailableError) as exc:
            reply: dict[str, Any] = {"type": "error", "error": without_echo(str(exc))}
            if req_id is not None:
                reply["id"] = req_id
            self.reply(reply)
        except Exception:  # a defect must cost one reply, not the loop
            log.exception("applying coalesced websocket changes failed")
            self.reply({"type": "error", "error": "message: could not be handled"})

    def close(self) -> None:
        """The connection is gone: apply what it sent last (nothing is lost), stop the timer."""
        self.flush()


def check_set(lab: Lab, params: dict[str, Any]) -> None:
    """Validate one ``set`` change against the flight's current parameters, changing nothing.

    The same rules as applying it (``sim_core.params.apply_changes`` and the speed's range),
    without rebuilding the engine: a flood of changes costs their checks, and one application
    per tick.

    Raises
    ------
    ValueError
        ``"<field>: <reason>"``, never echoing the value.
    """
    from sim_core.params import apply_changes

    changes = dict(params)
    if "speed" in changes:
        check_speed(changes.pop("speed"))
    if not changes:
        return
    sim = getattr(getattr(lab, "control", None), "sim", None)
    config = getattr(sim, "config", None)
    if config is None:
        return  # the application checks it
    try:
        apply_changes(config, changes)
    except ValueError as exc:
        raise ValueError(without_echo(str(exc))) from None
    except TypeError:  # a name that is not a valid keyword (e.g. a lone surrogate)
        raise ValueError("params: unknown parameter name") from None


async def handle_message(lab: Lab, data: str | bytes | None, *,
                         can_control: bool = True,
                         sets: SetCoalescer | None = None) -> dict[str, Any] | None:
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
    sets : SetCoalescer, optional
        The connection's coalescer: a ``set`` is checked here and applied with the others of its
        tick (None: applied at once). A ``control`` or ``preset`` applies the pending sets first.

    Returns
    -------
    dict or None
        An ``error`` message for the sender (always JSON-encodable, ``"<field>: <reason>"``
        without the input), or None on success. It never raises.
    """
    try:
        return await _handle(lab, data, can_control, sets)
    except LabUnavailableError as exc:
        return {"type": "error", "error": without_echo(str(exc))}
    except Exception:  # a defect must cost one reply, not the connection
        log.exception("websocket message handling failed")
        return {"type": "error", "error": "message: could not be handled"}


async def _handle(lab: Lab, data: str | bytes | None, can_control: bool,
                  sets: SetCoalescer | None) -> dict[str, Any] | None:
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
            if sets is None:
                lab.update_params(params)
            else:
                check_set(lab, params)
                sets.add(params, req_id)
        elif kind == "control":
            control = ControlRequest.model_validate(fields)
            if sets is not None:
                sets.flush()  # in the order sent: the pending changes before the action
            lab.run_control(control.action, control.seed)
        else:
            preset = PresetRequest.model_validate(fields)
            if sets is not None:
                sets.flush()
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
    bucket = TokenBucket(MESSAGE_RATE_PER_S, MESSAGE_BURST)
    sets = SetCoalescer(lab, lambda reply: lab.hub.send_to(client, reply))
    try:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            if not bucket.take():
                lab.hub.send_to(client, {"type": "error", "error": RATE_REFUSED})
            else:
                data = message.get("text")
                if data is None:
                    data = message.get("bytes")
                reply = await handle_message(lab, data, can_control=can_control, sets=sets)
                if reply is not None:
                    lab.hub.send_to(client, reply)
            # Messages already received are returned without suspending: give the loop (the
            # 50 Hz tick, the other clients) its turn after each one.
            await asyncio.sleep(0)
    finally:
        sets.close()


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
