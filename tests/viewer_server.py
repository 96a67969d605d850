"""The viewer served in this process for tests that connect to it as browsers or raw websocket clients:
a viser server on a free loopback port with ``app.panels.attach`` on a backend, and a helper that waits
for what a browser-driven callback does on viser's thread pool."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import viser

from app.panels import TabUi, attach
from app.session import Backend


@dataclass(frozen=True, eq=False)
class Served:
    server: viser.ViserServer
    backend: Backend
    tabs: dict[int, TabUi]  # the live tabs, by viser client id (attach keeps it up to date)

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"


@contextlib.contextmanager
def serve_viewer(backend: Backend, show_world: bool = True) -> Iterator[Served]:
    """Serve ``backend``'s viewer until the block ends; then close every tab and stop the server (the
    backend stays the caller's)."""
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    tabs = attach(server, backend, show_world)
    try:
        yield Served(server, backend, tabs)
    finally:
        for tab in list(tabs.values()):
            tab.close(wait=True)
        server.stop()


def wait_until(condition: Callable[[], bool], timeout: float, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.05)
    raise AssertionError(f"{what} not reached within {timeout:.0f} s")
