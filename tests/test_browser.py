"""The real page in a real browser: Debian's Chromium driven by Playwright against an
in-process viser server with the tiny backend. Opens the page, waits for the scene, types a question,
clicks Ask, waits for the answer, saves ``artifacts/browser.png``, and fails on JavaScript errors."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest
import viser
from test_probes import write_generated_split
from test_session import make_backend
from viewer_server import wait_until

from app.panels import TabUi, attach
from app.session import Backend

if TYPE_CHECKING:
    from playwright.sync_api import Browser, Page

    from model.data.sample import Box3D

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
    backend = make_backend(write_generated_split(tmp_path_factory.mktemp("browser_world")))
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    tabs = attach(server, backend)
    yield f"http://127.0.0.1:{server.get_port()}", backend, tabs
    for tab in list(tabs.values()):
        tab.close(wait=True)
    server.stop()
    backend.close()


def open_page(
    browser: Browser, url: str, tabs: dict[int, TabUi], viewport: tuple[int, int], errors: list[str]
) -> tuple[Page, TabUi]:
    """A new ``viewport`` (width, height) page on the viewer at ``url``, once its tab is built and the
    cameras are shown; ``tabs`` are the viewer's live tabs (as ``attach`` keeps them), and the page's
    console errors and uncaught exceptions go to ``errors``. Returns (page, the page's TabUi)."""
    from test_browser_tabs import watch_errors  # here: test_browser_tabs imports this module

    width, height = viewport
    page = browser.new_page(viewport={"width": width, "height": height})
    watch_errors(page, errors)
    known = set(tabs)
    page.goto(url)
    page.wait_for_selector("canvas", timeout=60_000)
    page.get_by_role("button", name="Ask", exact=True).wait_for(timeout=60_000)
    # The tab's widgets are built on connect (slow on a loaded machine); the cameras show once the first
    # sample is drawn.
    wait_until(lambda: set(tabs) - known, 180, "the page's tab")
    page.locator("img").first.wait_for(timeout=60_000)
    return page, tabs[max(set(tabs) - known)]


def test_page_asks_and_answers_in_chromium(served):
    if not CHROMIUM.is_file():
        pytest.fail(f"{CHROMIUM} is missing: apt-get install -y chromium")
    from playwright.sync_api import sync_playwright

    url, _backend, tabs = served
    errors: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page, tab = open_page(browser, url, tabs, (1600, 1000), errors)
            box = page.locator(f"xpath={QUESTION_INPUT}").first
            box.click()
            box.fill(QUESTION)  # the first perception question of every generated key frame
            page.get_by_role("button", name="Ask", exact=True).click()
            page.get_by_text("ground truth").first.wait_for(timeout=180_000)
            wait_until(lambda: tab.scene_view.heatmap.visible, 120)
            page.wait_for_timeout(1500)  # let the last image updates paint
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "browser.png"))
            assert "distilled:" in page.inner_text("body")
        finally:
            browser.close()
    assert not errors, "JavaScript errors:\n" + "\n".join(errors)


def test_point_edit_and_ask_about_an_object_in_chromium(served):
    """As a user: ask, click a box in the 3D view, Remove object (answers and maps before/after), Restore,
    then Ask about it (the question carries the object's c-tag, drawn on its camera)."""
    if not CHROMIUM.is_file():
        pytest.fail(f"{CHROMIUM} is missing: apt-get install -y chromium")
    from playwright.sync_api import sync_playwright

    from app.probes import box_tag

    url, _backend, tabs = served
    errors: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page, tab = open_page(browser, url, tabs, (1600, 1000), errors)
            box_input = page.locator(f"xpath={QUESTION_INPUT}").first
            box_input.click()
            box_input.fill(QUESTION)
            page.get_by_role("button", name="Ask", exact=True).click()
            wait_until(lambda: tab.session.has_heatmap(), 180)

            sample = tab.session.view().sample
            target = click_nearest_box(page, tab)
            assert tab.session.selected_box.token == target.token

            remove = page.get_by_role("button", name="Remove object")
            wait_until(lambda: remove.is_enabled(), 30)
            remove.click()
            page.get_by_text("after:").first.wait_for(timeout=180_000)
            view = tab.session.counterfactual_view
            assert view is not None and target.token not in {b.token for b in view.sample.boxes}
            assert any(not (a.before_map == a.after_map).all() for a in view.answers)  # the map changed
            assert tab.probe_maps.visible and tab.probe_cameras.visible
            page.get_by_role("button", name="Restore").click()
            wait_until(lambda: tab.session.counterfactual_view is None, 30)

            page.get_by_role("button", name="Ask about it").click()
            page.get_by_text("What is the moving status of object").first.wait_for(timeout=180_000)
            wait_until(lambda: any(link.box_token == target.token for link in tab.session.ctags()), 120)
            tag = box_tag(sample, target)
            mosaic = tab.mosaic.image  # the selected object's c-tag marker is yellow on its camera
            wait_until(lambda: (tab.mosaic.image == (255, 230, 0)).all(axis=-1).any(), 60)
            assert str(tag) in tab.session.last_turn.question and mosaic is not None
            page.wait_for_timeout(1000)
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "browser_probes.png"))
        finally:
            browser.close()
    assert not errors, "JavaScript errors:\n" + "\n".join(errors)


def click_nearest_box(page: Page, tab: TabUi) -> Box3D:
    """As a user: click the nearest object the cameras see in the 3D view (the tab's 3D camera is
    pointed at it, then the middle of the canvas is clicked). Returns its box once the tab selected one."""
    sample = tab.session.view().sample
    target = next(b for b in sorted(sample.boxes, key=lambda b: b.distance) if _tagged(sample, b))
    x, y, z = (float(v) for v in target.center_ego)
    tab.target.camera.up_direction = (0.0, 0.0, 1.0)
    tab.target.camera.position = (x - 6.0, y, z + 6.0)
    tab.target.camera.look_at = (x, y, z)
    page.wait_for_timeout(1500)
    canvas = page.locator("canvas").first.bounding_box()
    assert canvas is not None
    page.mouse.click(canvas["x"] + canvas["width"] / 2, canvas["y"] + canvas["height"] / 2)
    wait_until(lambda: tab.session.selected_box is not None, 30, "a selected object")
    return target


def _tagged(sample, box) -> bool:
    from app.probes import ProbeError, box_tag

    try:
        box_tag(sample, box)
    except ProbeError:
        return False
    return True
