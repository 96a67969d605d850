"""The viewer as a person uses it, in Debian's Chromium driven by Playwright against the tiny backend:

- Text typed into the Question box while an answer is pending is still in the box when the answer comes.
- After a key-frame change the chat still shows the earlier turn, tagged with the key frame it was asked
  on, and the answer token and object chosen on that frame are reset, on the page and in the session.
- The "Where it looked" map, as the page shows it (a screenshot of its picture), carries the outlines of
  the key frame's ground-truth boxes in their class colours. Saved as ``artifacts/browser_map.png``.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from test_browser import (  # noqa: F401  (served: the module's viewer, a fixture)
    ARTIFACTS,
    QUESTION,
    QUESTION_INPUT,
    click_nearest_box,
    open_page,
    served,
)
from test_browser_tabs import KEY_FRAME_INPUT, browser, map_settled  # noqa: F401  (browser: a fixture)
from test_session import _HeldWorker
from viewer_server import wait_until

from app.heatmap import TURBO
from app.overlays import box_color
from app.panels import NO_BOX, WHOLE_ANSWER

pytestmark = pytest.mark.slow

VIEWPORT = (1600, 1000)
NEXT_QUESTION = "Is there a pedestrian in front of the ego car?"
ANSWER_TIMEOUT_S = 180  # one answer of the tiny model on a busy 2-core machine
# A pixel within this of a box class colour (per channel) counts as that box's outline: the browser
# resamples the picture to the panel's width, which blends the 2 px outline's edges.
OUTLINE_TOLERANCE = 12
MIN_OUTLINE_PX = 20


def ask(page, question: str) -> None:
    box = page.locator(f"xpath={QUESTION_INPUT}").first
    box.click()
    box.fill(question)
    page.get_by_role("button", name="Ask", exact=True).click()


def test_text_typed_while_an_answer_is_pending_stays_in_the_box(served, browser):  # noqa: F811
    url, backend, tabs = served
    errors: list[str] = []
    page, tab = open_page(browser, url, tabs, VIEWPORT, errors)
    try:
        box = page.locator(f"xpath={QUESTION_INPUT}").first
        # The model worker is held inside another job, so the question asked now waits for it.
        held = _HeldWorker(backend, tab.session.sample_token)
        try:
            ask(page, QUESTION)
            wait_until(lambda: tab.ask_button.disabled, 30, "the question being answered")
            box.click()
            box.press("Control+A")
            box.press_sequentially(NEXT_QUESTION)  # key by key, as a person types
            # The server compares the box with the question asked when the answer comes: it must have
            # heard the typing first (viser sends each change as it is made).
            wait_until(lambda: tab.question.value == NEXT_QUESTION, 30, "the typed text on the server")
            assert tab.session.last_turn is None and tab.ask_button.disabled  # still pending
            held.release()
        finally:
            held.gate.set()
        wait_until(lambda: tab.session.last_turn is not None, ANSWER_TIMEOUT_S, "the answer")
        assert tab.session.last_turn.question == QUESTION
        # The box would be cleared before the chat is written: once the page shows the answer, a clearing
        # would have reached it too.
        page.get_by_text("ground truth").first.wait_for(timeout=ANSWER_TIMEOUT_S * 1000)
        assert box.input_value() == NEXT_QUESTION
        assert tab.question.value == NEXT_QUESTION
    finally:
        page.close()
    assert not errors, "JavaScript errors:\n" + "\n".join(errors)


def test_a_key_frame_change_keeps_the_tagged_turn_and_resets_the_selections(served, browser):  # noqa: F811
    url, _backend, tabs = served
    errors: list[str] = []
    page, tab = open_page(browser, url, tabs, VIEWPORT, errors)
    no_box = NO_BOX.strip("_")  # the object panel's text with nothing selected, as the page shows it
    try:
        assert tab.session.index == 0
        ask(page, QUESTION)
        wait_until(lambda: not tab.token_dropdown.disabled, ANSWER_TIMEOUT_S, "the answer's tokens")
        # Choose the answer's first token in the page's dropdown, and an object in the 3D view.
        token_field = page.get_by_label("Answer token", exact=True)  # viser labels a dropdown's input
        token_field.click()
        page.get_by_role("option").nth(1).click()  # after "whole answer"
        wait_until(lambda: tab.session.token == 0, 30, "the first answer token chosen")
        target = click_nearest_box(page, tab)
        assert tab.session.selected_box.token == target.token
        page.get_by_role("button", name="Ask about it").wait_for(state="visible")
        wait_until(lambda: page.get_by_role("button", name="Ask about it").is_enabled(), 30, "Ask about it")
        assert token_field.input_value() == tab.token_dropdown.options[1]
        assert not page.get_by_text(no_box, exact=True).is_visible()

        frame = page.locator(f"xpath={KEY_FRAME_INPUT}").first
        frame.fill("2")
        frame.press("Enter")
        wait_until(lambda: tab.session.index == 1, 60, "key frame 2")
        page.get_by_text(no_box, exact=True).wait_for(timeout=60_000)

        # The chat keeps the turn, its tag saying where it was asked, just above its question.
        (turn,) = tab.session.conversation.turns
        assert turn.where.endswith(" · key frame 1"), turn.where
        page.get_by_text(turn.where, exact=True).wait_for(timeout=30_000)
        shown = " ".join(page.inner_text("body").split())
        assert f"{turn.where} Q: {QUESTION}" in shown
        # Nothing chosen on key frame 1 carries over: no token (nothing was asked here), no object.
        assert tab.session.token is None and tab.session.selected_box is None
        wait_until(lambda: token_field.input_value() == WHOLE_ANSWER, 30, "the whole answer on the page")
        assert tab.token_dropdown.value == WHOLE_ANSWER
        wait_until(lambda: not page.get_by_role("button", name="Ask about it").is_enabled(), 30, "no object")
    finally:
        page.close()
    assert not errors, "JavaScript errors:\n" + "\n".join(errors)


# The index among the page's images of the one shown at natural size (w, h), once it has loaded; -1 if none.
SHOWN_PICTURE_JS = """([w, h]) => Array.from(document.images).findIndex(img =>
    img.complete && img.naturalWidth === w && img.naturalHeight === h && img.getClientRects().length > 0
)"""


def outline_colours(classes: set[tuple[int, int, int]]) -> set[tuple[int, int, int]]:
    """The box colours only an outline can make on a map card: none within twice the tolerance of a
    colour of the map's colour map (TURBO, also its colour bar), and no grey (text and the white ego
    triangle blend into greys)."""
    lut = TURBO.lut_rgb.astype(np.int32)
    far = 2 * OUTLINE_TOLERANCE
    return {c for c in classes if np.abs(lut - np.array(c)).max(axis=1).min() > far and max(c) - min(c) > far}


def test_the_where_it_looked_map_shows_the_ground_truth_boxes(served, browser):  # noqa: F811
    url, _backend, tabs = served
    errors: list[str] = []
    page, tab = open_page(browser, url, tabs, VIEWPORT, errors)
    try:
        ask(page, QUESTION)
        wait_until(lambda: map_settled(tab), ANSWER_TIMEOUT_S, "the where-it-looked map")
        card = np.asarray(tab.map_image.image)
        size = [card.shape[1], card.shape[0]]
        page.wait_for_function(f"s => ({SHOWN_PICTURE_JS})(s) >= 0", arg=size, timeout=60_000)
        picture = page.locator("img").nth(page.evaluate(SHOWN_PICTURE_JS, size))
        png = picture.screenshot()
        ARTIFACTS.mkdir(exist_ok=True)
        (ARTIFACTS / "browser_map.png").write_bytes(png)
        shot = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].astype(np.int32)

        colours = outline_colours({box_color(b) for b in tab.session.view().sample.boxes})
        assert colours, "no box of this key frame has a colour only its outline can make"
        near = {c: int((np.abs(shot - np.array(c)).max(axis=2) <= OUTLINE_TOLERANCE).sum()) for c in colours}
        assert sum(near.values()) >= MIN_OUTLINE_PX, near
    finally:
        page.close()
    assert not errors, "JavaScript errors:\n" + "\n".join(errors)
