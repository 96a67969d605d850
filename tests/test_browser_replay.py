"""The closed-loop replay in Debian's Chromium driven by Playwright, on test_replay's backend (tiny
checkpoints with planning heads, 3 s runs on 160x90 renders): open the Closed-loop replay folder, pick a
scenario, press Run scenario, wait for both models' NeuroNCAP scores, and see the planning step's cameras
and planner-saliency map; moving the replay time shows the first step's. Saves
``artifacts/browser_replay.png`` and fails on JavaScript errors."""

from __future__ import annotations

import re

import numpy as np
import pytest
from test_browser import ARTIFACTS
from test_browser_tabs import PAGE_PICTURE_SUMS, browser, watch_errors  # noqa: F401  (browser: a fixture)
from test_replay import backend, llm, split  # noqa: F401  (backend: planning checkpoints; llm, split: its)
from viewer_server import serve_viewer, wait_until

from app.models import BASELINE, DISTILLED
from app.panels import TabUi

pytestmark = pytest.mark.slow

RUN_TIMEOUT_MS = 300_000  # two models, six planning steps each, on a busy 2-core machine


def labelled_input(label: str) -> str:
    """XPath of the input of the control labelled ``label`` (viser puts the label beside it)."""
    return f'//label[normalize-space()="{label}"]/ancestor::div[.//input][1]//input'


def shown_picture(image: np.ndarray) -> tuple[list[int], int]:
    """([w, h], RGB sum) of a picture the server sent: what PAGE_PICTURE_SUMS finds in the page."""
    image = np.asarray(image)
    return [image.shape[1], image.shape[0]], int(image[..., :3].astype(np.int64).sum())


def wait_for_picture(page, image: np.ndarray) -> None:
    """Until the page draws ``image`` (a PNG, so lossless: the same RGB sum)."""
    size, total = shown_picture(image)
    page.wait_for_function(f"s => ({PAGE_PICTURE_SUMS})(s).includes({total})", arg=size, timeout=60_000)


def test_run_scenario_shows_both_scores_and_the_steps_cameras_and_saliency(backend, browser):  # noqa: F811
    errors: list[str] = []
    with serve_viewer(backend) as served:
        page = browser.new_page(viewport={"width": 1600, "height": 1000})
        watch_errors(page, errors)
        try:
            page.goto(served.url)
            page.get_by_role("button", name="Ask", exact=True).wait_for(timeout=120_000)
            wait_until(lambda: len(served.tabs) == 1, 120, "the page's tab")
            tab: TabUi = next(iter(served.tabs.values()))
            page.get_by_text("Closed-loop replay", exact=True).click()
            # side-02 jitter 0: its no-action contact (2.6 s) falls inside test_replay's 3 s runs.
            page.locator(f"xpath={labelled_input('Scenario')}").first.click()
            page.get_by_role("option", name="side", exact=True).click()
            wait_until(lambda: tab.scenario_dropdown.value == "side", 30, "the side scenario")
            variant = page.locator(f"xpath={labelled_input('Variant')}").first
            variant.fill("2")
            variant.press("Enter")
            wait_until(lambda: tab.variant_number.value == 2, 30, "variant 2")

            page.get_by_role("button", name="Run scenario", exact=True).click()
            # The scores are written last: then the paths, the time and the step's pictures are in place.
            page.wait_for_function(
                "() => document.body.innerText.split(' / 5').length - 1 >= 2", timeout=RUN_TIMEOUT_MS
            )
            text = page.inner_text("body")
            scored = re.findall(rf"({BASELINE}|{DISTILLED})\s+\d\.\d\d / 5", text)
            assert sorted(scored) == sorted([BASELINE, DISTILLED]), text
            assert "NeuroNCAP" in text

            # After a run: the baseline's last planning step, its cameras and its saliency card.
            replay = tab.session.scenario_replay
            assert replay is not None
            last = len(replay.runs[BASELINE].steps)
            page.get_by_text(f"planning step {last} of {last}").first.wait_for(timeout=60_000)
            assert "planner saliency" in text
            cameras_size, _ = shown_picture(tab.replay_cameras.image)  # a JPEG: its size, not its sum
            page.wait_for_function(
                """([w, h]) => Array.from(document.images).some(img => img.complete
                    && img.naturalWidth === w && img.naturalHeight === h && img.getClientRects().length)""",
                arg=cameras_size,
                timeout=60_000,
            )
            wait_for_picture(page, tab.replay_saliency.image)
            card_size, _ = shown_picture(tab.replay_saliency.image)
            page.evaluate(  # the panel scrolls: bring the step's pictures into the screenshot
                """([w, h]) => Array.from(document.images)
                    .find(img => img.naturalWidth === w && img.naturalHeight === h)
                    .scrollIntoView({block: "end"})""",
                card_size,
            )
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "browser_replay.png"))

            # Back to the start: the first step's cameras and map.
            at_end = tab.replay_saliency.image
            # The slider's number box: viser draws a slider and a box beside it.
            time_box = page.locator(f"xpath={labelled_input('Replay time')}[@inputmode='decimal']").first
            time_box.fill("0")
            time_box.press("Enter")
            page.get_by_text(f"planning step 1 of {last}").first.wait_for(timeout=60_000)
            assert not np.array_equal(tab.replay_saliency.image, at_end)
            wait_for_picture(page, tab.replay_saliency.image)
        finally:
            page.close()
    assert not errors, "JavaScript errors:\n" + "\n".join(errors)
