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
  ``ViewerCameraMessage``.
"""

from __future__ import annotations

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
                 open_timeout: float = 10.0) -> None:
        self.url = url
        self.nodes: dict[str, Node] = {}
        self.gui: dict[str, Gui] = {}
        self.gui_updates: list[tuple[str, dict[str, Any]]] = []
        self.message_types: list[str] = []
        self.theme: dict[str, Any] | None = None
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

    def send_camera(self) -> None:
        """The camera message a browser sends first: it makes viser register this client."""
        self.send({
            "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0],
            "position": [10.0, -10.0, 8.0], "fov": 1.0, "near": 0.01, "far": 1000.0,
            "image_height": 480, "image_width": 640, "look_at": [0.0, 0.0, 0.0],
            "up_direction": [0.0, 0.0, 1.0],
        })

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


def wait_gui(client: ViserTestClient, label: str) -> Gui:
    """The GUI element labelled ``label``, once the server has sent it."""
    gui = client.wait_for(lambda c: next((g for g in c.gui.values() if g.label == label), None))
    assert gui is not None, f"no GUI element labelled {label!r}"
    return gui
