"""A raw websocket client of the viewer's page: it speaks viser's protocol the way the browser does,
so benches and tests can drive many tabs (or send broken messages) without a browser.

Wire format (viser 1.1.1): the client opens ``ws://HOST:PORT`` with the subprotocol
``viser-v<version>`` and sends msgpack dicts carrying a ``"type"``; nothing happens for it until its
first ``ViewerCameraMessage``. The server sends frames of [8-byte inner size][8-byte compressed size]
[zstd-compressed msgpack {"messages": [...]}][binary buffers]. GUI elements arrive as ``Gui*Message``
creations (uuid, props with the label, value) and change by ``GuiUpdateMessage``.

:class:`ViewerTab` knows the viewer's own widgets (``app/panels.py``): it picks a key frame and a
model, asks a question and waits for the chat to show the answer, or for the status line to say why
there is none.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import msgspec
import viser
import websockets.exceptions
import websockets.sync.client
import zstandard

from app.chat import escape_markdown

SUBPROTOCOL = f"viser-v{viser.__version__}"
CAMERA_MESSAGE = {
    "type": "ViewerCameraMessage",
    "wxyz": [1.0, 0.0, 0.0, 0.0],
    "position": [-22.0, 0.0, 18.0],
    "fov": 1.3,
    "near": 0.01,
    "far": 1000.0,
    "image_height": 720,
    "image_width": 1280,
    "look_at": [12.0, 0.0, 0.0],
    "up_direction": [0.0, 0.0, 1.0],
}
EMPTY_CHAT = "_Ask a question about this scene._"  # app.chat.Conversation with no turns


@dataclass
class GuiElement:
    uuid: str
    kind: str  # the creating message's type, e.g. "GuiTextMessage"
    props: dict
    value: object = None

    @property
    def label(self) -> str | None:
        return self.props.get("label")

    @property
    def markdown(self) -> str:
        return str(self.props.get("_markdown", ""))


def encode(message: dict) -> bytes:
    """A client-to-server message as the page sends it: one msgpack dict."""
    return msgspec.msgpack.encode(message)


def decode_frame(frame: bytes) -> list[dict]:
    """The messages of one server frame."""
    inner_size = int.from_bytes(frame[:8], "little")
    compressed_size = int.from_bytes(frame[8:16], "little")
    compressed = frame[16 : 16 + compressed_size]
    inner = zstandard.ZstdDecompressor().decompress(compressed, max_output_size=inner_size)
    return list(msgspec.msgpack.decode(inner)["messages"])


class ViserClient:
    """One websocket connection; a reader thread keeps the GUI state it was sent."""

    def __init__(self, url: str, open_timeout: float = 60.0, send_camera: bool = True) -> None:
        self.url = url
        self.ws = websockets.sync.client.connect(
            url, subprotocols=[SUBPROTOCOL], max_size=None, compression=None, open_timeout=open_timeout
        )
        self.elements: dict[str, GuiElement] = {}  # uuid -> element, in creation order
        self.closed_reason: str | None = None
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, name="viser-client", daemon=True)
        self._reader.start()
        if send_camera:
            self.send(CAMERA_MESSAGE)

    def send(self, message: dict) -> None:
        self.ws.send(encode(message))

    def send_raw(self, data: bytes | str) -> None:
        self.ws.send(data)

    def close(self) -> None:
        self.ws.close()
        self._reader.join(timeout=30)

    def __enter__(self) -> ViserClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait(self, condition: Callable[[], bool], timeout: float, what: str) -> None:
        """Block until ``condition()`` (run under the state lock) holds; TimeoutError naming ``what``."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not condition():
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"{what}: not seen within {timeout:.0f} s")
                if self.closed_reason is not None:
                    raise ConnectionError(f"{what}: the connection closed ({self.closed_reason})")
                self._cond.wait(timeout=min(left, 0.5))

    def find(self, label: str, kind: str | None = None) -> GuiElement | None:
        with self._cond:
            for element in self.elements.values():
                if element.label == label and (kind is None or element.kind == kind):
                    return element
        return None

    def element(self, label: str, kind: str | None = None, timeout: float = 120.0) -> GuiElement:
        self.wait(lambda: self.find(label, kind) is not None, timeout, f"GUI element {label!r}")
        element = self.find(label, kind)
        assert element is not None
        return element

    def set_value(self, element: GuiElement, value: object) -> None:
        """What the page sends when the user edits a widget (or clicks a button: ``value=True``)."""
        self.send({"type": "GuiUpdateMessage", "uuid": element.uuid, "updates": {"value": value}})

    def _read(self) -> None:
        try:
            for frame in self.ws:
                if isinstance(frame, bytes):
                    self._apply(decode_frame(frame))
        except websockets.exceptions.ConnectionClosed as e:
            reason = f"code {e.rcvd.code if e.rcvd else 'none'}"
        else:
            reason = "closed"
        with self._cond:
            self.closed_reason = reason
            self._cond.notify_all()

    def _apply(self, messages: list[dict]) -> None:
        with self._cond:
            for m in messages:
                kind = m.get("type", "")
                if kind == "GuiUpdateMessage":
                    element = self.elements.get(m["uuid"])
                    if element is not None:
                        for key, value in m["updates"].items():
                            if key == "value":
                                element.value = value
                            else:
                                element.props[key] = value
                elif kind == "GuiRemoveMessage":
                    self.elements.pop(m["uuid"], None)
                elif kind.startswith("Gui") and "uuid" in m and isinstance(m.get("props"), dict):
                    self.elements[m["uuid"]] = GuiElement(m["uuid"], kind, dict(m["props"]), m.get("value"))
            self._cond.notify_all()


# ---------------------------------------------------------------------------------------------
# The viewer's page


@dataclass(frozen=True)
class Reply:
    """What one question got: the chat's newest turn, or the status line's reason for none."""

    ok: bool
    question_shown: str  # the newest turn's question as the chat shows it ("" without a turn)
    replies: dict[str, str] = field(default_factory=dict)  # model -> answer line
    ground_truth: str | None = None
    status: str = ""  # the status line (a failure or busy reason)
    seconds: float = 0.0  # from the click to the chat (or status) update


_TURN_LINE = re.compile(r"^\*\*(?P<name>[^*]+):\*\* (?P<text>.*)$")


class ViewerTab(ViserClient):
    """The viewer's page over a raw websocket: its widgets found by label once the tab is built."""

    def __init__(self, url: str, timeout: float = 120.0, **kwargs) -> None:
        super().__init__(url, **kwargs)
        self.ask_button = self.element("Ask", "GuiButtonMessage", timeout)
        self.question = self.element("Question", "GuiTextMessage", timeout)
        self.model = self.element("Model", "GuiDropdownMessage", timeout)
        self.scene = self.element("Scene", "GuiDropdownMessage", timeout)
        self.key_frame = self.element("Key frame", "GuiSliderMessage", timeout)
        self.wait(lambda: self._chat() is not None, timeout, "the chat")
        self.chat = self._chat()
        # The widgets arrive before their callbacks are attached (a click then would be lost); the
        # first key frame is drawn after that.
        self.wait(lambda: self._shown() is not None, timeout, "the first key frame")
        self.status = next(e for e in self.elements.values() if e.kind == "GuiMarkdownMessage")  # the first

    def _shown(self) -> GuiElement | None:
        """The sample description ("**scene** · key frame k of n ...")."""
        return next((e for e in self.elements.values() if "** · key frame " in e.markdown), None)

    def _chat(self) -> GuiElement | None:
        return next((e for e in self.elements.values() if e.markdown == EMPTY_CHAT), None)

    def turns(self) -> int:
        with self._cond:
            return self.chat.markdown.count("**Q:** ")

    def select(self, scene: str, key_frame: int, model: str, timeout: float = 120.0) -> None:
        """Scene ``scene``'s key frame ``key_frame`` (1-based) with ``model`` ("baseline", "distilled"
        or "both"), once the page shows it. The scene first: opening one resets the key frame."""
        self.set_value(self.model, model)
        self.set_value(self.scene, scene)
        self._wait_shown(scene, None, timeout)
        self.set_value(self.key_frame, key_frame)
        self._wait_shown(scene, key_frame, timeout)

    def _wait_shown(self, scene: str, key_frame: int | None, timeout: float) -> None:
        info = f"**{escape_markdown(scene)}** · key frame " + (f"{key_frame} of " if key_frame else "")
        shown = lambda: (e := self._shown()) is not None and e.markdown.startswith(info)
        self.wait(shown, timeout, f"{scene} key frame {key_frame or 'any'}")

    def ask(self, question: str, timeout: float = 900.0) -> Reply:
        """Type ``question``, click Ask and wait for a new turn in the chat or a reason in the status line.

        The reason is whatever the status line says first after the click; viser keeps only the latest
        of quick updates to one property (Ask's ``disabled`` going on and off, say), so nothing finer
        tells this question's outcome from a message a background refresh writes meanwhile."""
        before = self.turns()
        with self._cond:
            self.status.props["_markdown"] = ""  # cleared by the page when the question starts
        self.set_value(self.question, question)
        t0 = time.perf_counter()
        self.set_value(self.ask_button, True)
        self.wait(
            lambda: self.chat.markdown.count("**Q:** ") > before or self.status.markdown.startswith("⚠"),
            timeout,
            f"an answer to {question[:60]!r}",
        )
        seconds = time.perf_counter() - t0
        with self._cond:
            chat, status = self.chat.markdown, self.status.markdown
        if chat.count("**Q:** ") == before:
            return Reply(ok=False, question_shown="", status=status, seconds=seconds)
        newest = chat.split("\n\n---", 1)[0]  # newest first
        lines = newest.split("\n\n")
        # A turn may open with its scene and key frame ("_scene-0000 · key frame 3_") above its question.
        first = next((i for i, line in enumerate(lines) if line.startswith("**Q:** ")), 0)
        lines = lines[first:]
        replies: dict[str, str] = {}
        truth = None
        for line in lines[1:]:
            if line.startswith("_ground truth:_ "):
                truth = line.removeprefix("_ground truth:_ ")
            elif (m := _TURN_LINE.match(line)) is not None:
                replies[m["name"]] = m["text"]
        return Reply(
            ok=True,
            question_shown=lines[0].removeprefix("**Q:** "),
            replies=replies,
            ground_truth=truth,
            status=status,
            seconds=seconds,
        )
