"""The map card's Enlarge map window in Debian's Chromium driven by Playwright: ask about an object by its
c-tag, press Enlarge map, and the window shows the map far larger than the panel does (the window's
style widens viser's fixed-size modal), with its caption; Close removes it. Saves
``artifacts/browser_enlarged_map.png`` and fails on JavaScript errors."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from test_browser import ARTIFACTS, CHROMIUM, CHROMIUM_ARGS, QUESTION_INPUT, open_page
from test_session import make_backend, write_tiny_split
from viewer_server import Served, serve_viewer, wait_until

from app.probes import box_tag, object_question

pytestmark = pytest.mark.slow

VIEWPORT = (1280, 900)  # a laptop: the map column is about 440 px wide there


@pytest.fixture(scope="module")
def served(tmp_path_factory) -> Iterator[Served]:
    backend = make_backend(write_tiny_split(tmp_path_factory.mktemp("maps_split"), scenes=1))
    with serve_viewer(backend) as served:
        yield served
    backend.close()


def _widths(locator) -> tuple[int, float]:
    """(natural, shown) width in pixels of the image ``locator`` points at."""
    natural, shown = locator.evaluate("img => [img.naturalWidth, img.getBoundingClientRect().width]")
    return int(natural), float(shown)


def test_enlarge_map_shows_the_named_object_map_large_in_chromium(served):
    if not CHROMIUM.is_file():
        pytest.fail(f"{CHROMIUM} is missing: apt-get install -y chromium")
    from playwright.sync_api import sync_playwright

    errors: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page, tab = open_page(browser, served.url, served.tabs, VIEWPORT, errors)
            sample = tab.session.view().sample
            car = min(sample.boxes, key=lambda b: b.distance)
            question = object_question(0, box_tag(sample, car))
            box = page.locator(f"xpath={QUESTION_INPUT}").first
            box.click()
            box.fill(question)
            page.get_by_role("button", name="Ask", exact=True).click()
            enlarge = page.get_by_role("button", name="Enlarge map")
            enlarge.wait_for(timeout=180_000)  # shown with the first map
            wait_until(lambda: tab.enlarge_button.visible and tab._map_view is not None, 120, "the map")
            panel_widths = [
                float(w)
                for w in page.locator("img").evaluate_all(
                    "imgs => imgs.map(i => i.getBoundingClientRect().width)"
                )
            ]

            enlarge.click()
            dialog = page.get_by_role("dialog")
            dialog.get_by_text("Marked in yellow: c1").first.wait_for(timeout=60_000)
            image = dialog.locator("img").first
            image.wait_for(timeout=60_000)
            wait_until(lambda: _widths(image)[0] > 0, 60, "the enlarged image to load")
            natural, shown = _widths(image)
            page.wait_for_timeout(500)  # let the modal's opening transition end before the screenshot
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "browser_enlarged_map.png"))
            dialog_width = dialog.bounding_box()["width"]
            assert natural == tab.enlarged.image.image.shape[1]
            # Wider than viser's 440 px modal, and the map far larger than anything in the panel.
            assert dialog_width > 700, dialog_width
            assert shown > 1.5 * max(panel_widths), (shown, panel_widths)
            assert "What is the moving status of object" in dialog.inner_text()

            dialog.get_by_role("button", name="Close").click()
            dialog.wait_for(state="detached", timeout=30_000)
            assert tab.enlarged is None
        finally:
            browser.close()
    assert not errors, "JavaScript errors:\n" + "\n".join(errors)
