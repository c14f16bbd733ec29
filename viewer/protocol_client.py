"""A headless viser client for protocol-level tests and benchmarks (viser has no test client).

:class:`ProtocolClient` speaks viser's websocket protocol: it connects with the version
subprotocol, sends the first camera message (a browser counts as connected only after it),
decodes every server window (zstd-compressed msgpack, docs in ``viser.infra._infra``), and
sends the messages a browser would: GUI value updates, button clicks and scene-node clicks.
It keeps the latest value and props of every GUI element it has seen.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import msgspec
import zstandard

CAMERA = {
    "wxyz": (1.0, 0.0, 0.0, 0.0),
    "position": (0.0, -10.0, 10.0),
    "fov": 1.0,
    "near": 0.01,
    "far": 1000.0,
    "image_height": 600,
    "image_width": 800,
    "look_at": (0.0, 0.0, 0.0),
    "up_direction": (0.0, 0.0, 1.0),
}


class ProtocolClient:
    """One fake browser connected to a viser server on ``127.0.0.1:port``."""

    def __init__(self, port: int, host: str = "127.0.0.1", timeout: float = 10.0) -> None:
        import viser
        from viser import _messages
        from websockets.sync.client import connect

        self._messages_mod = _messages
        self.ws = connect(
            f"ws://{host}:{port}",
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            max_size=None,
            open_timeout=timeout,
        )
        self.messages: list[dict[str, Any]] = []
        self.gui: dict[str, dict[str, Any]] = {}
        self.scene: dict[str, dict[str, Any]] = {}
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._receive, name="viser-test-client", daemon=True)
        self._thread.start()
        self.send("ViewerCameraMessage", **CAMERA)

    # -- receiving -----------------------------------------------------------------------

    def _receive(self) -> None:
        dz = zstandard.ZstdDecompressor()
        while True:
            try:
                raw = self.ws.recv()
            except Exception:
                return
            if not isinstance(raw, bytes | bytearray):
                continue
            n = int.from_bytes(raw[:8], "little")
            c = int.from_bytes(raw[8:16], "little")
            window = msgspec.msgpack.decode(dz.decompress(raw[16 : 16 + c], max_output_size=n))
            with self._lock:
                for m in window["messages"]:
                    self.messages.append(m)
                    self._track(m)

    def _track(self, m: dict[str, Any]) -> None:
        t = m.get("type", "")
        if t.startswith("Gui") and "uuid" in m:
            entry = self.gui.setdefault(m["uuid"], {"type": t, "props": {}, "value": None})
            if t == "GuiUpdateMessage":
                for k, v in m["updates"].items():
                    if k == "value":
                        entry["value"] = v
                    else:
                        entry["props"][k] = v
            elif t.endswith("Message") and "props" in m:
                entry["type"] = t
                entry["props"].update(m["props"])
                if "value" in m:
                    entry["value"] = m["value"]
            elif t == "GuiRemoveMessage":
                self.gui.pop(m["uuid"], None)
        elif "name" in m and "props" in m:
            self.scene[m["name"]] = m
        elif t == "SceneNodeUpdateMessage" and m.get("name") in self.scene:
            self.scene[m["name"]]["props"].update(m["updates"])

    # -- queries -------------------------------------------------------------------------

    def wait_for(self, predicate: Callable[[], Any], timeout: float = 15.0) -> Any:
        """Poll ``predicate`` until it returns something truthy (returned) or time out."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._lock:
                out = predicate()
            if out:
                return out
            time.sleep(0.02)
        raise TimeoutError("the viewer did not send what was expected in time")

    def element(self, label: str, type_: str | None = None) -> str:
        """The uuid of the GUI element labelled ``label`` (the first one sent)."""

        def find() -> str | None:
            for uuid, e in self.gui.items():
                if e["props"].get("label") == label and (type_ is None or e["type"] == type_):
                    return uuid
            return None

        return self.wait_for(find)

    def html_containing(self, text: str, timeout: float = 15.0) -> str:
        """The content of an HTML element that contains ``text`` (waits for it)."""

        def find() -> str | None:
            for e in self.gui.values():
                content = e["props"].get("content")
                if isinstance(content, str) and text in content:
                    return content
            return None

        return self.wait_for(find, timeout)

    def value(self, uuid: str) -> Any:
        with self._lock:
            return self.gui[uuid]["value"]

    def props(self, uuid: str) -> dict[str, Any]:
        with self._lock:
            return dict(self.gui[uuid]["props"])

    def scene_owner(self, name: str) -> str:
        """The scope a scene node belongs to (echoed in clicks)."""
        node = self.wait_for(lambda: self.scene.get(name))
        return str(node.get("owner", ""))

    # -- sending -------------------------------------------------------------------------

    def send(self, type_name: str, **fields: Any) -> None:
        cls = getattr(self._messages_mod, type_name)
        msg = cls(**fields)
        self.ws.send(msgspec.msgpack.encode(msg.as_serializable_dict()))

    def set_value(self, uuid: str, value: Any) -> None:
        """What a browser sends when the user changes an input."""
        self.send("GuiUpdateMessage", uuid=uuid, updates={"value": value})

    def click_button(self, uuid: str, value: Any = True) -> None:
        """A button (``value=True``) or a button group option (``value=option``)."""
        self.send("GuiUpdateMessage", uuid=uuid, updates={"value": value})

    def click_node(
        self,
        name: str,
        instance_index: int | None = None,
        ray_origin: tuple[float, float, float] = (0.0, 0.0, 1000.0),
        ray_direction: tuple[float, float, float] = (0.0, 0.0, -1.0),
    ) -> None:
        """A click on scene node ``name`` (instance ``instance_index`` of a batched mesh)
        along the pick ray ``ray_origin + s * ray_direction``."""
        self.send(
            "SceneNodeClickMessage",
            name=name,
            instance_index=instance_index,
            ray_origin=tuple(float(v) for v in ray_origin),
            ray_direction=tuple(float(v) for v in ray_direction),
            screen_pos=(0.5, 0.5),
            modifier=None,
            owner=self.scene_owner(name),
        )

    def close(self) -> None:
        try:
            self.ws.close()
        finally:
            self._thread.join(2.0)

    def __enter__(self) -> ProtocolClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def scrub_timings(handle: Any, frames: list[int], settle: bool = True) -> list[float]:
    """Server-side milliseconds to apply each scrub to ``frames`` (one at a time, waiting for
    each to be drawn), measured by the session's render worker for a headless client."""
    n0 = len(handle.app.sessions)
    with ProtocolClient(handle.port) as c:
        session = handle.app.wait_for_clients(n0 + 1)[-1]
        session.worker.idle(60.0)
        slider = c.element("Frame")
        out: list[float] = []
        for f in frames:
            before = len(session.render_ms)
            c.set_value(slider, int(f))
            end = time.monotonic() + 30.0
            while time.monotonic() < end:
                if len(session.render_ms) > before and session.worker.drawn == int(f):
                    break
                time.sleep(0.001)
            out.append(session.render_ms[-1])
            if settle:
                session.worker.idle(10.0)
        return out
