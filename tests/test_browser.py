"""The real page in a real browser: Debian's Chromium driven by Playwright against an
in-process viser server with the tiny backend. Opens the page, waits for the scene, types a question,
clicks Ask, waits for the answer, saves ``artifacts/browser.png``, and fails on JavaScript errors."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import viser
from test_session import TinySplit, make_backend

from app.config import resolve_dataset
from app.panels import attach
from app.session import Backend
from model.data.world.generate import default_config, generate_split

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
QUESTION_INPUT = (
    '//label[normalize-space()="Question"]/ancestor::div[.//textarea or .//input][1]'
    "//*[self::textarea or self::input]"
)

QUESTION = "What are objects to the front of the ego car?"

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def served(tmp_path_factory) -> Iterator[tuple[str, Backend, dict]]:
    # A tiny generated world (one scene, two key frames, 320x180 cameras): rendered scenes, real boxes
    # and DriveLM questions, in a few seconds.
    root = tmp_path_factory.mktemp("browser_world")
    generate_split(root, default_config("demo", scenes=1, seconds=1.0, scale=0.2, workers=1), progress=False)
    split = TinySplit(resolve_dataset(root, None, None), [], [])
    backend = make_backend(split)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    tabs = attach(server, backend)
    yield f"http://127.0.0.1:{server.get_port()}", backend, tabs
    for tab in list(tabs.values()):
        tab.close(wait=True)
    server.stop()
    backend.close()


def test_page_asks_and_answers_in_chromium(served):
    if not CHROMIUM.is_file():
        pytest.fail(f"{CHROMIUM} is missing: apt-get install -y chromium")
    from playwright.sync_api import sync_playwright

    url, _backend, tabs = served
    errors: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.on(
                "console",
                lambda m: errors.append(f"console.{m.type}: {m.text}") if m.type == "error" else None,
            )
            page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
            page.goto(url)
            page.wait_for_selector("canvas", timeout=30_000)
            page.get_by_role("button", name="Ask").wait_for(timeout=30_000)
            # The tab's widgets are built on connect; the mosaic shows once the first sample is drawn.
            _wait(lambda: len(tabs) == 1, 30)
            tab = next(iter(tabs.values()))
            page.locator("img").first.wait_for(timeout=30_000)

            box = page.locator(f"xpath={QUESTION_INPUT}").first
            box.click()
            box.fill(QUESTION)  # the first perception question of every generated key frame
            page.get_by_role("button", name="Ask").click()
            page.get_by_text("ground truth").first.wait_for(timeout=180_000)
            _wait(lambda: tab.scene_view.heatmap.visible, 120)
            page.wait_for_timeout(1500)  # let the last image updates paint
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "browser.png"))
            assert "distilled:" in page.inner_text("body")
        finally:
            browser.close()
    assert not errors, "JavaScript errors:\n" + "\n".join(errors)


def _wait(condition, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.05)
    raise AssertionError("condition not reached in time")
