"""A minimal Python client speaking viser's websocket protocol, for tests.

Protocol of the installed viser (checked against ``viser/infra/_infra.py`` and the client's
``WebsocketClientWorker.ts``):

* subprotocol ``viser-v<viser.__version__>``; the server closes with 1002 on a mismatch;
* server -> client, one binary frame per message window: ``uint64le`` decompressed size,
  ``uint64le`` compressed size, zstd-compressed msgpack ``{"messages": [...], "timestampSec",
  "binaryBufferLengths": [...]}``, then the raw binary buffers, each aligned to 8 bytes. numpy
  arrays inside messages are placeholders ``{"__binary_index": i, "dtype": "<f4"}``;
* client -> server, one binary frame per message: plain (uncompressed) msgpack of the message
  dict, ``type`` = class name, e.g. ``{"type": "GuiUpdateMessage", "uuid": ..., "updates":
  {"value": 0.7}}`` (what the browser sends when a slider moves);
* viser only registers a client (``on_client_connect``, per-client GUI) after its first
  ``ViewerCameraMessage``;
* the server moves a client's camera with ``SetCameraPositionMessage`` (the look-at point moves
  along), ``SetCameraLookAtMessage`` and ``SetCameraUpDirectionMessage`` (field ``position``);
  a browser then reports its new pose in a ``ViewerCameraMessage`` (:meth:`ViserTestClient.echo_camera`).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np
import viser
import zstandard
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

SUBPROTOCOL = f"viser-v{viser.__version__}"


def _aligned_offsets(lengths: list[int], start: int) -> list[int]:
    offsets, pos = [], start
    for n in lengths:
        pos += (8 - pos % 8) % 8
        offsets.append(pos)
        pos += n
    return offsets


def _replace_placeholders(obj: Any, data: bytes, offsets: list[int], lengths: list[int]) -> Any:
    if isinstance(obj, dict):
        if "__binary_index" in obj and "dtype" in obj:
            i = obj["__binary_index"]
            dtype = np.dtype(obj["dtype"])
            return np.frombuffer(data, dtype=dtype, count=lengths[i] // dtype.itemsize,
                                 offset=offsets[i])
        return {k: _replace_placeholders(v, data, offsets, lengths) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_replace_placeholders(v, data, offsets, lengths) for v in obj]
    return obj


def decode_frame(data: bytes) -> list[dict[str, Any]]:
    """The messages of one server->client frame, numpy arrays restored."""
    raw_size = int.from_bytes(data[0:8], "little")
    compressed_size = int.from_bytes(data[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(data[16:16 + compressed_size],
                                                    max_output_size=raw_size)
    payload = msgspec.msgpack.decode(inner)
    lengths = list(payload.get("binaryBufferLengths") or [])
    messages = payload["messages"]
    if lengths:
        offsets = _aligned_offsets(lengths, 16 + compressed_size)
        messages = [_replace_placeholders(m, data, offsets, lengths) for m in messages]
    return messages


def encode_message(message: dict[str, Any]) -> bytes:
    """One client->server frame."""
    return msgspec.msgpack.encode(message)


@dataclass
class Node:
    """What the client knows of one scene node."""

    type: str
    props: dict[str, Any]
    position: tuple[float, ...] | None = None
    wxyz: tuple[float, ...] | None = None
    visible: bool | None = None
    positions: list[tuple[float, ...]] = field(default_factory=list)


@dataclass
class Gui:
    """What the client knows of one GUI element."""

    type: str
    uuid: str
    value: Any
    props: dict[str, Any]

    @property
    def label(self) -> str | None:
        return self.props.get("label")


class ViserTestClient:
    """Connects, decodes every frame on a reader thread, and keeps the scene and GUI it saw."""

    def __init__(self, url: str, *, subprotocols: list[str] | None = None,
                 additional_headers: dict[str, str] | None = None,
                 open_timeout: float = 10.0, record: bool = False) -> None:
        self.url = url
        #: Every message received, as decoded (only with ``record``).
        self.raw: list[dict[str, Any]] = []
        self._record = record
        self.nodes: dict[str, Node] = {}
        self.gui: dict[str, Gui] = {}
        self.gui_updates: list[tuple[str, dict[str, Any]]] = []
        self.message_types: list[str] = []
        self.theme: dict[str, Any] | None = None
        #: The camera as the server has set it (what a browser would show), world frame.
        self.camera: dict[str, Any] = dict(INITIAL_CAMERA)
        self.camera_moves: list[tuple[float, str]] = []  # (monotonic time, message type)
        self.closed: ConnectionClosed | None = None
        self._cond = threading.Condition()
        self._ws: ClientConnection = connect(
            url, subprotocols=[SUBPROTOCOL] if subprotocols is None else subprotocols,
            additional_headers=additional_headers, open_timeout=open_timeout, max_size=None)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    @property
    def subprotocol(self) -> str | None:
        return self._ws.subprotocol

    # -- receiving ------------------------------------------------------------------------------
    def _read(self) -> None:
        try:
            while True:
                data = self._ws.recv()
                if isinstance(data, bytes):
                    messages = decode_frame(data)
                    with self._cond:
                        for message in messages:
                            self._apply(message)
                        self._cond.notify_all()
        except ConnectionClosed as exc:  # raised for normal closes too
            with self._cond:
                self.closed = exc
                self._cond.notify_all()

    def _apply(self, m: dict[str, Any]) -> None:
        kind = m.get("type", "")
        self.message_types.append(kind)
        if self._record:
            self.raw.append(m)
        name = m.get("name")
        if kind == "RemoveSceneNodeMessage":
            self.nodes.pop(name, None)
        elif kind == "SetPositionMessage" and name in self.nodes:
            pos = tuple(float(v) for v in m["position"])
            self.nodes[name].position = pos
            self.nodes[name].positions.append(pos)
        elif kind == "SetOrientationMessage" and name in self.nodes:
            self.nodes[name].wxyz = tuple(float(v) for v in m["wxyz"])
        elif kind == "SetSceneNodeVisibilityMessage" and name in self.nodes:
            self.nodes[name].visible = bool(m["visible"])
        elif kind == "SceneNodeUpdateMessage" and name in self.nodes:
            self.nodes[name].props.update(m["updates"])
        elif kind == "GuiUpdateMessage":
            self.gui_updates.append((m["uuid"], dict(m["updates"])))
            gui = self.gui.get(m["uuid"])
            if gui is not None:
                for key, value in m["updates"].items():
                    if key == "value":
                        gui.value = value
                    else:
                        gui.props[key] = value
        elif kind in CAMERA_FIELDS and not m.get("initial"):
            value = np.asarray(m[CAMERA_FIELDS[kind][1]], dtype=float)
            if kind == "SetCameraPositionMessage":  # the browser's orbit target moves along
                offset = value - self.camera["position"]
                self.camera["look_at"] = self.camera["look_at"] + offset
            self.camera[CAMERA_FIELDS[kind][0]] = value
            self.camera_moves.append((time.monotonic(), kind))
        elif kind == "GuiRemoveMessage":
            self.gui.pop(m["uuid"], None)
        elif kind == "ThemeConfigurationMessage":
            self.theme = m
        elif name is not None and isinstance(m.get("props"), dict) and kind.endswith("Message"):
            self.nodes[name] = Node(type=kind, props=dict(m["props"]))
        elif "uuid" in m and "container_uuid" in m and isinstance(m.get("props"), dict):
            self.gui[m["uuid"]] = Gui(type=kind, uuid=m["uuid"], value=m.get("value"),
                                      props=dict(m["props"]))

    def wait_for(self, predicate: Callable[[ViserTestClient], Any], timeout: float = 10.0) -> Any:
        """Wait until ``predicate(self)`` is truthy (evaluated under the lock); return its value."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                result = predicate(self)
                if result:
                    return result
                remaining = deadline - time.monotonic()
                if remaining <= 0 or (self.closed is not None and not result):
                    return result
                self._cond.wait(min(remaining, 0.1))

    def gui_by_label(self, label: str) -> Gui | None:
        with self._cond:
            for gui in self.gui.values():
                if gui.label == label:
                    return gui
        return None

    # -- sending --------------------------------------------------------------------------------
    def send(self, message: dict[str, Any]) -> None:
        self._ws.send(encode_message(message))

    def send_camera(self, position: Any = None, look_at: Any = None) -> None:
        """A camera message as a browser sends it: the first makes viser register this client;
        later ones report a pose (the user's own move, or :meth:`echo_camera`)."""
        c = self.camera
        self.send({
            "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0],
            "position": [float(v) for v in (c["position"] if position is None else position)],
            "fov": c["fov"], "near": 0.01, "far": 1000.0,
            "image_height": c["image_height"], "image_width": c["image_width"],
            "look_at": [float(v) for v in (c["look_at"] if look_at is None else look_at)],
            "up_direction": [float(v) for v in c["up_direction"]],
        })

    def echo_camera(self) -> None:
        """Report the pose the server set, as a browser does after applying it."""
        with self._cond:
            position, look_at = self.camera["position"].copy(), self.camera["look_at"].copy()
        self.send_camera(position, look_at)

    def sees(self, point: Any, margin: float = 1.0) -> bool:
        """Whether ``point`` (world frame) is inside this camera's view frustum (``margin``: the
        share of the half-angles it may use), with the pose the server set."""
        with self._cond:
            c = {k: np.asarray(v, dtype=float) if k in ("position", "look_at", "up_direction")
                 else v for k, v in self.camera.items()}
        forward = c["look_at"] - c["position"]
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, c["up_direction"])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        rel = np.asarray(point, dtype=float) - c["position"]
        depth = float(rel @ forward)
        tan_v = math.tan(0.5 * c["fov"]) * margin
        tan_h = tan_v * c["image_width"] / c["image_height"]
        return depth > 0 and abs(float(rel @ up)) <= depth * tan_v and abs(
            float(rel @ right)) <= depth * tan_h

    def set_gui_value(self, uuid: str, value: Any) -> None:
        """What the browser sends when a slider, dropdown or checkbox changes (or a button)."""
        self.send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}})

    def close(self) -> None:
        self._ws.close()
        self._reader.join(timeout=5.0)

    def __enter__(self) -> ViserTestClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: The pose :meth:`ViserTestClient.send_camera` reports first (a 640 x 480 view, 1 rad high).
INITIAL_CAMERA: dict[str, Any] = {
    "position": np.array((10.0, -10.0, 8.0)), "look_at": np.zeros(3),
    "up_direction": np.array((0.0, 0.0, 1.0)), "fov": 1.0, "image_width": 640,
    "image_height": 480,
}
#: Camera messages from the server: message type -> (camera key, message field).
CAMERA_FIELDS: dict[str, tuple[str, str]] = {
    "SetCameraPositionMessage": ("position", "position"),
    "SetCameraLookAtMessage": ("look_at", "look_at"),
    "SetCameraUpDirectionMessage": ("up_direction", "position"),
}


def wait_gui(client: ViserTestClient, label: str) -> Gui:
    """The GUI element labelled ``label``, once the server has sent it."""
    gui = client.wait_for(lambda c: next((g for g in c.gui.values() if g.label == label), None))
    assert gui is not None, f"no GUI element labelled {label!r}"
    return gui
