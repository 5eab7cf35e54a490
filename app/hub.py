"""The fan-out: websocket clients and local subscribers (the 3D view), bounded and never blocking.

* :meth:`Hub.publish` encodes a message once (only if a websocket client is connected) and queues
  the same text to every client; local subscribers get the message itself.
* A client's queue holds at most :data:`CLIENT_QUEUE_MAX` messages and
  :data:`CLIENT_QUEUE_MAX_BYTES`; when full it drops its oldest ``frames`` (or, if it holds none,
  its oldest message but ``hello`` and ``schema``, which name the fields of the rows to come), so
  a stalled client costs bounded memory and never delays anyone.
* The clients are split into phases (:meth:`Hub.set_phases`); a stream published to each phase
  in turn, one per tick, spreads its sends over the ticks instead of bunching them after one.
* ``state`` and ``params`` are coalesced: :meth:`Hub.mark` asks for one, :meth:`Hub.flush` sends
  at most one per :data:`MIN_BROADCAST_INTERVAL_S`, built by the builder given at construction.
  It goes to the controllers (and the local subscribers) at once and to the viewers phase by
  phase: ``flush(phases)`` gives the waiting broadcasts to those phases' viewers, so called with
  each tick's phase the viewers get it beside their own frames.
* Clients are capped per role (``viewer``, ``controller``).
* A local subscriber (:class:`Subscriber`, e.g. :class:`app.view_bridge.ViewSubscriber`) also gets
  the ``frame`` kind: the newest frame once per tick, which websocket clients never see. Its errors
  are logged (the first, then every :data:`SUBSCRIBER_ERROR_LOG_EVERY`) and never propagate.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from collections.abc import Awaitable, Callable, Iterable, Mapping
from typing import Any, Protocol

from .schemas import dumps

log = logging.getLogger(__name__)

#: Messages a client's send queue holds before it drops its oldest frames.
CLIENT_QUEUE_MAX: int = 50
#: Bytes a client's send queue holds at most (the oldest frames go first beyond it).
CLIENT_QUEUE_MAX_BYTES: int = 1024 * 1024
#: Websocket clients served at once per role by default; more are refused (close 1013).
MAX_CLIENTS: int = 200
#: Client roles: ``viewer`` (no control) and ``controller``; each has its own cap.
ROLES: tuple[str, ...] = ("viewer", "controller")
#: ``state`` and ``params`` broadcasts are coalesced to at most one per this interval.
MIN_BROADCAST_INTERVAL_S: float = 0.1
#: A failing subscriber is logged on its first error and then every this many errors.
SUBSCRIBER_ERROR_LOG_EVERY: int = 1000
#: Kinds that are coalesced.
COALESCED: tuple[str, ...] = ("params", "state")
#: Kinds a full queue drops last: they carry the field names of the rows that follow.
KEPT: tuple[str, ...] = ("hello", "schema")

Sender = Callable[[str], Awaitable[None]]


def encode(obj: Any) -> str:
    """One outgoing message as JSON text (NaN and infinities as ``null``)."""
    return dumps(obj).decode()


class Subscriber(Protocol):
    """A local consumer of the hub's messages (called on the loop's thread; must be quick)."""

    def deliver(self, kind: str, message: Mapping[str, Any]) -> None:
        """``kind``: ``frame`` (newest frame, field name -> value), ``frames`` (rows only),
        ``params``, ``state`` or ``schema`` (the websocket message)."""


class Client:
    """A websocket client's bounded outgoing queue and the coroutine that drains it.

    Parameters
    ----------
    send : callable
        ``await send(text)`` delivers one message (the websocket's ``send_text``).
    maxsize, maxbytes : int
        Queue bounds; beyond either the oldest ``frames`` message goes first.
    role : str
        ``viewer`` or ``controller``.
    """

    def __init__(self, send: Sender, maxsize: int = CLIENT_QUEUE_MAX,
                 maxbytes: int = CLIENT_QUEUE_MAX_BYTES, role: str = "controller") -> None:
        self._send = send
        self._items: deque[tuple[str, str]] = deque()
        # What the pump awaits while the queue is empty (a bare future: an Event per client
        # costs a waiter list, a flag and a clear per message, for 200 clients 25 times a second).
        self._waiter: asyncio.Future[None] | None = None
        self.maxsize = maxsize
        self.maxbytes = maxbytes
        self.queued_bytes = 0
        self.dropped = 0
        self.sent = 0
        self.role = role
        # Error replies: at most one waits in the queue; refusals meanwhile are counted and
        # reported in one "N messages refused: <reason>" message after it is sent.
        self._error_waiting = False
        self._refused = 0
        self._refused_last = ""
        self.refused_total = 0
        #: The client's phase of the fan-out (see :meth:`Hub.set_phases`).
        self.phase = 0
        #: Coalesced broadcasts built before the client connected (its hello is newer).
        self.joined_after = 0

    def __len__(self) -> int:
        return len(self._items)

    def queued(self) -> list[str]:
        """The texts waiting, oldest first."""
        return [text for _, text in self._items]

    def offer(self, kind: str, text: str) -> bool:
        """Queue one message without ever waiting; True if an older one had to be dropped."""
        dropped = False
        while self._items and (len(self._items) >= self.maxsize
                               or self.queued_bytes + len(text) > self.maxbytes):
            self._drop_one()
            dropped = True
        self._items.append((kind, text))
        self.queued_bytes += len(text)
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)
        return dropped

    def refuse(self, message: Mapping[str, Any]) -> None:
        """Queue an ``error`` reply; while one is still waiting, count this one instead.

        A flood of bad messages thus gets every refusal accounted for: the waiting reply, then one
        ``{"type": "error", "error": "N messages refused: <last reason>"}`` once it has been sent.
        """
        self.refused_total += 1
        if self._error_waiting:
            self._refused += 1
            self._refused_last = str(message.get("error", ""))
            return
        self._error_waiting = True
        self.offer("error", encode(dict(message)))

    def _after_error_sent(self) -> None:
        self._error_waiting = False
        if self._refused:
            n, self._refused = self._refused, 0
            self.refused_total -= 1  # the summary is not itself a refusal
            self.refuse({"type": "error",
                         "error": f"{n} messages refused: {self._refused_last}"[:300]})

    def _drop_one(self) -> None:
        """Drop the oldest ``frames`` message (see :meth:`_victim`)."""
        i = self._victim()
        kind, text = self._items[i]
        del self._items[i]
        self.queued_bytes -= len(text)
        self.dropped += 1
        if kind == "error":  # only when the queue holds nothing else: counted, not lost
            self._error_waiting = False
            self._refused += 1
            self._refused_last = self._refused_last or "message refused"

    def _victim(self) -> int:
        """Index of the message to drop: the oldest ``frames``; if there is none, the oldest one
        not in :data:`KEPT` (``hello`` and ``schema`` name the fields of the rows to come); else
        the oldest."""
        fallback = None
        for i, (kind, _) in enumerate(self._items):
            if kind == "frames":
                return i
            if fallback is None and kind not in KEPT:
                fallback = i
        return 0 if fallback is None else fallback

    async def pump(self) -> None:
        """Send queued messages in order, forever (cancel to stop; send errors propagate)."""
        loop = asyncio.get_running_loop()
        while True:
            while not self._items:
                self._waiter = loop.create_future()
                await self._waiter
            kind, text = self._items.popleft()
            self.queued_bytes -= len(text)
            await self._send(text)
            self.sent += 1
            if kind == "error":
                self._after_error_sent()


class Hub:
    """Every consumer of the live stream.

    Parameters
    ----------
    builders : mapping
        ``kind -> callable`` building the coalesced ``params`` / ``state`` messages when due.
    client_queue : int
        Per-client queue length.
    on_change : callable, optional
        Called when a coalesced broadcast is wanted (to wake a paused loop).
    clock : callable
        ``time.monotonic`` unless a test gives its own.
    """

    def __init__(self, builders: Mapping[str, Callable[[], dict[str, Any]]] | None = None, *,
                 client_queue: int = CLIENT_QUEUE_MAX,
                 on_change: Callable[[], None] = lambda: None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._builders = dict(builders or {})
        self._client_queue = client_queue
        self._on_change = on_change
        self._clock = clock
        self._clients: set[Client] = set()
        self._subscribers: list[Subscriber] = []
        self._limits: dict[str, int] = dict.fromkeys(ROLES, MAX_CLIENTS)
        self._dirty: set[str] = set()
        self._last_sent: dict[str, float] = dict.fromkeys(COALESCED, -math.inf)
        # Coalesced broadcasts on their way: kind -> (text, its number, phases whose viewers
        # still wait); broadcasts are numbered from 1 as they are built.
        self._waiting: dict[str, tuple[str, int, set[int]]] = {}
        self._broadcasts = 0
        self._phases = 1
        self.dropped = 0
        self.encodings = 0
        self.subscriber_errors = 0

    # -- clients ---------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._clients)

    def set_limits(self, limits: Mapping[str, int]) -> None:
        """Websocket clients served at once, per role."""
        self._limits.update({k: int(v) for k, v in limits.items() if k in ROLES})

    def role_count(self, role: str) -> int:
        """Connected clients of ``role``."""
        return sum(1 for c in self._clients if c.role == role)

    def has_room(self, role: str) -> bool:
        """True while fewer than the cap of ``role`` are connected."""
        return self.role_count(role) < self._limits.get(role, MAX_CLIENTS)

    @property
    def full(self) -> bool:
        """True when no role has room left."""
        return not any(self.has_room(role) for role in ROLES)

    def set_phases(self, n: int) -> None:
        """Split the clients into phases (as even as can be; new clients join the smallest).

        A message published to one phase is sent to its clients only, so a stream published to
        each phase in turn spreads the sends over ``n`` ticks instead of bunching them.

        Parameters
        ----------
        n : int
            Number of phases (at least 1).
        """
        self._deliver(None)  # what waits for the old phases goes now
        self._phases = max(1, int(n))
        for i, client in enumerate(self._clients):
            client.phase = i % self._phases

    def connect(self, send: Sender, hello: Callable[[], dict[str, Any]],
                role: str = "controller") -> Client:
        """Register a client; its queue starts with ``hello()`` (built after it counts)."""
        client = Client(send, self._client_queue, role=role)
        sizes = [0] * self._phases
        for other in self._clients:
            sizes[other.phase] += 1
        client.phase = sizes.index(min(sizes))
        # Its hello is newer than any broadcast on its way: it is not given those.
        client.joined_after = self._broadcasts
        self._clients.add(client)
        client.offer("hello", encode(hello()))
        self.mark("state")
        return client

    def disconnect(self, client: Client) -> None:
        """Forget a client (idempotent)."""
        if client in self._clients:
            self._clients.discard(client)
            self.mark("state")

    def send_to(self, client: Client, message: dict[str, Any]) -> None:
        """Queue a message for one client only (``error`` replies coalesce, see Client.refuse)."""
        if message.get("type") == "error":
            client.refuse(message)
        elif client.offer(str(message.get("type", "")), encode(message)):
            self.dropped += 1

    # -- local subscribers ------------------------------------------------------------------------
    def subscribe(self, subscriber: Subscriber) -> None:
        """Add a local subscriber (it is not counted as a client)."""
        self._subscribers.append(subscriber)

    def unsubscribe(self, subscriber: Subscriber) -> None:
        """Remove a local subscriber (idempotent)."""
        if subscriber in self._subscribers:
            self._subscribers.remove(subscriber)

    @property
    def has_subscribers(self) -> bool:
        """True if any local subscriber listens (a ``frame`` is then worth building)."""
        return bool(self._subscribers)

    def deliver_to(self, subscriber: Subscriber, kind: str, message: Mapping[str, Any]) -> None:
        """Give one subscriber one message; its errors are logged, never raised."""
        try:
            subscriber.deliver(kind, message)
        except Exception:
            self.subscriber_errors += 1
            if self.subscriber_errors % SUBSCRIBER_ERROR_LOG_EVERY == 1:
                log.exception("subscriber failed on %s (%d errors so far); the loop goes on",
                              kind, self.subscriber_errors)

    # -- publishing ------------------------------------------------------------------------------
    def publish(self, kind: str, message: dict[str, Any], phase: int | None = None) -> None:
        """Send ``message`` to everyone: encoded once for the clients, as is to subscribers.

        With ``phase``, only to the clients of that phase (and to the subscribers if it is 0: a
        stream published to each phase in turn reaches them once).
        """
        clients = () if kind == "frame" else \
            self._clients if phase is None else [c for c in self._clients if c.phase == phase]
        if clients:
            text = encode(message)
            self.encodings += 1
            for client in clients:
                if client.offer(kind, text):
                    self.dropped += 1
        if phase:
            return
        for subscriber in list(self._subscribers):
            self.deliver_to(subscriber, kind, message)

    def mark(self, kind: str) -> None:
        """Ask for a coalesced ``params`` or ``state`` broadcast (sent by :meth:`flush`)."""
        self._dirty.add(kind)
        self._on_change()

    def pending(self) -> bool:
        """True while a coalesced broadcast waits (to be built, or to reach every viewer)."""
        return bool(self._dirty or self._waiting)

    def flush(self, phases: Iterable[int] | None = None) -> None:
        """Build each wanted coalesced broadcast whose interval has passed, and send what waits.

        A new broadcast goes at once to the controllers and the local subscribers, and waits for
        the viewers. A newer broadcast of the same kind takes the place of one still on its way.

        Parameters
        ----------
        phases : iterable of int, optional
            The phases whose viewers are given the waiting broadcasts now; None: every phase.
        """
        if self._dirty:
            now = self._clock()
            for kind in COALESCED:
                if kind in self._dirty and now - self._last_sent[kind] >= MIN_BROADCAST_INTERVAL_S:
                    self._dirty.discard(kind)
                    self._last_sent[kind] = now
                    self._start_broadcast(kind, self._builders[kind]())
        self._deliver(phases)

    def _deliver(self, phases: Iterable[int] | None) -> None:
        """Give the waiting broadcasts to the viewers of ``phases`` (None: every phase) that
        were connected when each was built."""
        if not self._waiting:
            return
        due = set(range(self._phases)) if phases is None else set(phases)
        for kind, (text, number, left) in list(self._waiting.items()):
            now_due = left & due
            if not now_due:
                continue
            for client in self._clients:
                if client.phase in now_due and client.role != "controller" \
                        and client.joined_after < number and client.offer(kind, text):
                    self.dropped += 1
            left -= now_due
            if not left:
                del self._waiting[kind]

    def _start_broadcast(self, kind: str, message: dict[str, Any]) -> None:
        self._waiting.pop(kind, None)
        self._broadcasts += 1
        if self._clients:
            text = encode(message)
            self.encodings += 1
            for client in self._clients:
                if client.role == "controller" and client.offer(kind, text):
                    self.dropped += 1
            self._waiting[kind] = (text, self._broadcasts, set(range(self._phases)))
        for subscriber in list(self._subscribers):
            self.deliver_to(subscriber, kind, message)

    def last_sent(self, kind: str) -> float:
        """Clock time of the last coalesced ``kind`` broadcast (-inf if none)."""
        return self._last_sent[kind]
