"""Hostile websocket clients against the real server (in this process, tiny backend): broken, truncated,
oversized (10 MB) and out-of-order viser messages, 200 connections opened and closed in a loop, and a
client that disconnects in the middle of an answer. Afterwards the server still serves the page, a
question on a fresh tab is answered, no tab is left behind and memory stays bounded."""

from __future__ import annotations

import contextlib
import random
import sys
import threading
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_concurrency import rss_bytes
from test_session import YES_NO_Q, TinySplit, make_backend, write_tiny_split
from viewer_server import Served, serve_viewer, wait_until

from app.session import Backend

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from viser_client import CAMERA_MESSAGE, ViewerTab, ViserClient, encode  # noqa: E402

pytestmark = pytest.mark.slow

MB = 2**20
LOOPS = 200
SETTLE_S = 600.0  # for the server to finish building and closing tabs on a busy 2-core machine
RSS_BOUND_MB = 300  # what a leak of one tab per connection, or a kept 10 MB message, would pass


@pytest.fixture(scope="module")
def split(tmp_path_factory) -> TinySplit:
    return write_tiny_split(tmp_path_factory.mktemp("hostile_split"), scenes=1, samples_per_scene=2)


@pytest.fixture(scope="module")
def backend(split) -> Iterator[Backend]:
    b = make_backend(split)
    yield b
    b.close()


@pytest.fixture()
def served(backend) -> Iterator[Served]:
    with serve_viewer(backend) as s:
        yield s


@contextlib.contextmanager
def held_answer(backend: Backend) -> Iterator[tuple[threading.Event, threading.Event]]:
    """(entered, release): the next model forward blocks, inside the worker, until ``release`` is set."""
    entered, release = threading.Event(), threading.Event()

    def hold(_module, _inputs, _output) -> None:
        entered.set()
        release.wait(timeout=SETTLE_S)

    handle = backend.models.llm.model.model.norm.register_forward_hook(hold)
    try:
        yield entered, release
    finally:
        handle.remove()
        release.set()


def still_serves(served: Served) -> None:
    """The page loads, a fresh tab answers a question, and every tab closed so far is gone."""
    with urllib.request.urlopen(served.url, timeout=60) as response:
        assert response.status == 200 and b"<html" in response.read().lower()
    with ViewerTab(served.ws_url) as tab:
        reply = tab.ask(YES_NO_Q)
        assert reply.ok, reply.status
        assert reply.question_shown == YES_NO_Q and reply.ground_truth == "Yes."
    wait_until(lambda: not served.tabs, SETTLE_S, "every closed tab dropped")


def attempt(served: Served, payload: bytes | str, camera_first: bool = True) -> str:
    """Send ``payload`` on a connection of its own; how the server took it ("closed" or "kept")."""
    client = ViserClient(served.ws_url, send_camera=camera_first)
    try:
        client.send_raw(payload)
        try:  # a later message shows whether the connection survived
            client.send(CAMERA_MESSAGE)
            client.wait(lambda: client.closed_reason is not None, 2.0, "a close")
        except (TimeoutError, ConnectionError):
            pass
        except Exception:  # the send itself failed: the server had already closed it
            return "closed"
        return "kept" if client.closed_reason is None else "closed"
    finally:
        client.close()


BROKEN: dict[str, bytes | str] = {
    "never-used-byte": b"\xc1",
    "garbage": random.Random(0).randbytes(4096),
    "text-frame": "not msgpack at all",
    "truncated": encode(CAMERA_MESSAGE)[:-7],
    "not-a-dict": encode([1, 2, 3]),
    "no-type": encode({"uuid": "x"}),
    "unknown-type": encode({"type": "NoSuchMessage"}),
    "missing-fields": encode({"type": "GuiUpdateMessage"}),
    "wrong-types": encode({**CAMERA_MESSAGE, "wxyz": "abc", "fov": [1, 2]}),
    "wrong-update": encode({"type": "GuiUpdateMessage", "uuid": 5, "updates": "x"}),
    "server-to-client-type": encode({"type": "GuiRemoveMessage", "uuid": "whatever"}),
}


def test_broken_messages_cost_only_their_own_connection(served):
    outcomes = {name: attempt(served, payload) for name, payload in BROKEN.items()}
    # viser drops a connection whose message it cannot decode; every other one is harmless.
    assert outcomes["garbage"] == "closed" and outcomes["truncated"] == "closed", outcomes
    still_serves(served)


def test_oversized_messages(served):
    rss_before = rss_bytes()
    assert attempt(served, random.Random(1).randbytes(10 * MB)) == "closed"  # 10 MB of noise
    assert attempt(served, b"\x00" * (60 * MB)) == "closed"  # over viser's 50 MB frame limit
    with ViewerTab(served.ws_url) as tab:
        refused = tab.ask("x" * (10 * MB))  # a well-formed 10 MB question
        assert not refused.ok and "limit" in refused.status, refused.status[:300]
        assert tab.ask(YES_NO_Q).ok  # the same tab goes on
    still_serves(served)
    growth = (rss_bytes() - rss_before) / MB
    assert growth < RSS_BOUND_MB, f"RSS grew {growth:.0f} MB"


def test_out_of_order_and_nonsense_updates(served, backend):
    with ViserClient(served.ws_url, send_camera=False) as early:
        # Before the camera message the tab does not exist: updates to made-up elements go nowhere.
        early.send({"type": "GuiUpdateMessage", "uuid": "no-such-element", "updates": {"value": True}})
        early.send(CAMERA_MESSAGE)
        early.element("Ask", "GuiButtonMessage")
    with ViewerTab(served.ws_url) as tab:
        first = tab.ask("")  # Ask with nothing typed
        assert not first.ok and "type a question" in first.status
        for value in (99, -3, "abc", None):
            tab.set_value(tab.key_frame, value)
        for value in ("../../etc/passwd", "BOTH", 7):
            tab.set_value(tab.model, value)
        tab.send({"type": "GuiUpdateMessage", "uuid": tab.ask_button.uuid, "updates": {"no_such_prop": 1}})
        tab.set_value(tab.model, "both")
        with held_answer(backend) as (entered, release):
            tab.set_value(tab.question, YES_NO_Q)
            tab.set_value(tab.ask_button, True)
            assert entered.wait(timeout=300)
            tab.set_value(tab.ask_button, True)  # a second click while the first is answered
            tab.wait(lambda: "still answering" in tab.status.markdown, SETTLE_S, "the page saying so")
            for _ in range(3):
                tab.send(CAMERA_MESSAGE)  # the camera moves mid-answer
            release.set()
            tab.wait(lambda: tab.turns() == 1, SETTLE_S, "the first click's answer")
        reply = tab.ask(YES_NO_Q)
        assert reply.ok and set(reply.replies) == {"baseline", "distilled"}, reply
        assert tab.turns() == 2  # two answers for three clicks
    with ViewerTab(served.ws_url) as own_goal:
        # A client may break its own widgets (viser applies any property it is sent), not another tab's.
        own_goal.send(
            {"type": "GuiUpdateMessage", "uuid": own_goal.ask_button.uuid, "updates": {"update_cb": 5}}
        )
        own_goal.set_value(own_goal.ask_button, True)  # its own Ask no longer works ...
        with ViewerTab(served.ws_url) as other:  # ... while another tab's does
            assert other.ask(YES_NO_Q).ok
    still_serves(served)


def test_two_hundred_connections_opened_and_closed(served):
    still_serves(served)  # warm: the first tab pays for imports and caches
    rss_before, threads_before = rss_bytes(), threading.active_count()
    for n in range(LOOPS):
        client = ViserClient(served.ws_url)
        if n % 2:  # every other one stays until its tab is built; the rest leave while it is built
            client.element("Ask", "GuiButtonMessage")
        client.close()
    wait_until(lambda: not served.tabs, SETTLE_S, "every closed tab dropped")
    still_serves(served)
    growth = (rss_bytes() - rss_before) / MB
    assert growth < RSS_BOUND_MB, f"RSS grew {growth:.0f} MB over {LOOPS} connections"
    wait_until(lambda: threading.active_count() <= threads_before + 8, 120, "the tabs' threads ended")


def test_disconnect_in_the_middle_of_an_answer(served, backend):
    with held_answer(backend) as (entered, release):
        leaving = ViewerTab(served.ws_url)
        leaving.set_value(leaving.question, YES_NO_Q)
        leaving.set_value(leaving.ask_button, True)
        assert entered.wait(timeout=300)  # the answer is running when the client goes
        leaving.close()
        wait_until(lambda: not served.tabs, SETTLE_S, "the closed tab dropped")
        release.set()
    still_serves(served)
