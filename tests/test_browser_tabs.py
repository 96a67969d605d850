"""Several real tabs, and the exported report, in Debian's Chromium driven by Playwright.

- Four pages at once against one in-process server (tiny backend), each on its own key frame, ask four
  different questions at the same moment. Each page shows its own answer and its own where-it-looked
  map; none shows another's.
- The exported HTML report opens with the network blocked: no request leaves the page, no console
  error, and the camera images, the maps and the conversation are all there.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from test_browser import CHROMIUM, CHROMIUM_ARGS, QUESTION_INPUT, open_page
from test_session import TinySplit, make_backend
from viewer_server import serve_viewer, wait_until

from app.chat import MAP_EXPLAINS, safe_text
from app.config import resolve_dataset
from app.panels import TabUi
from app.session import Backend
from model.data.world.generate import default_config, generate_split

pytestmark = pytest.mark.slow

TABS = 4
# The key frame slider's number box: viser draws a slider and a box beside it.
KEY_FRAME_INPUT = (
    '//label[normalize-space()="Key frame"]/ancestor::div[.//input][1]//input[@inputmode="decimal"]'
)
ANSWER_TIMEOUT_MS = 300_000  # four answers behind one worker, on a busy 2-core machine


@pytest.fixture(scope="module")
def backend(tmp_path_factory) -> Iterator[Backend]:
    # One generated scene of four key frames at 320x180: rendered cameras, real boxes, DriveLM questions.
    root = tmp_path_factory.mktemp("tabs_world")
    generate_split(root, default_config("demo", scenes=1, seconds=2.0, scale=0.2, workers=1), progress=False)
    b = make_backend(TinySplit(resolve_dataset(root, None, None), [], []))
    yield b
    b.close()


@pytest.fixture(scope="module")
def browser():
    if not CHROMIUM.is_file():
        pytest.fail(f"{CHROMIUM} is missing: apt-get install -y chromium")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield b
        b.close()


def watch_errors(page, errors: list[str]) -> None:
    """Record the page's console errors and uncaught exceptions in ``errors``."""
    page.on("console", lambda m: errors.append(f"console: {m.text}") if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(f"page error: {e}"))


# Sums of the RGB values of every picture of size (w, h) on the page, as drawn by the browser.
PAGE_PICTURE_SUMS = """([w, h]) => Array.from(document.images)
    .filter(img => img.complete && img.naturalWidth === w && img.naturalHeight === h)
    .map(img => {
        const canvas = document.createElement("canvas");
        canvas.width = w; canvas.height = h;
        const context = canvas.getContext("2d");
        context.drawImage(img, 0, 0);
        const d = context.getImageData(0, 0, w, h).data;
        let sum = 0;
        for (let i = 0; i < d.length; i += 4) sum += d[i] + d[i + 1] + d[i + 2];
        return sum;
    })"""


def map_settled(tab: TabUi) -> bool:
    """The map is drawn and its faithfulness scores are in: the last step of showing an answer."""
    shown = tab.faithfulness.content
    return tab.map_image.visible and MAP_EXPLAINS in shown and "computing" not in shown


def shown_map(tab: TabUi) -> tuple[tuple[int, int], int]:
    """((w, h), RGB sum) of the where-it-looked picture the server sent this tab (a PNG: lossless)."""
    image = np.asarray(tab.map_image.image)
    return (image.shape[1], image.shape[0]), int(image[..., :3].astype(np.int64).sum())


def test_four_tabs_ask_at_once_and_each_sees_only_its_own(backend, browser):
    errors: list[str] = []
    # Without the generated world: four pages drawing it in software WebGL on two cores kept the server
    # from building the tabs in time; this test is about answers and maps, and the world shows in the
    # single-page tests.
    with serve_viewer(backend, show_world=False) as served:
        pages = [open_page(browser, served.url, served.tabs, (1600, 1000), errors) for _ in range(TABS)]
        try:
            assert pages[0][1].session.num_samples >= TABS
            questions = []
            for n, (page, tab) in enumerate(pages):
                box = page.locator(f"xpath={KEY_FRAME_INPUT}").first
                box.fill(str(n + 1))
                box.press("Enter")
                wait_until(lambda tab=tab, n=n: tab.session.index == n, 60, f"tab {n} on key frame {n + 1}")
                page.get_by_text(f"key frame {n + 1} of").first.wait_for(timeout=60_000)
                # A different DriveLM question on each page, each about its own key frame.
                questions.append(tab.session.drivelm_questions()[n].question)
                field = page.locator(f"xpath={QUESTION_INPUT}").first
                field.click()
                field.fill(questions[-1])
            assert len(set(questions)) == TABS, questions
            for page, _ in pages:  # at the same moment: the four clicks go out before any answer is back
                page.get_by_role("button", name="Ask", exact=True).click(no_wait_after=True)
            for page, tab in pages:
                page.get_by_text("ground truth").first.wait_for(timeout=ANSWER_TIMEOUT_MS)
                # The map comes first, the faithfulness scores after it: then the picture is final.
                wait_until(lambda tab=tab: map_settled(tab), 300, "the where-it-looked map")

            assert len({tab.session.sample_token for _, tab in pages}) == TABS  # four different samples
            maps = [shown_map(tab) for _, tab in pages]
            assert len({total for _, total in maps}) == TABS  # four questions, four different pictures
            for n, ((page, tab), question) in enumerate(zip(pages, questions, strict=True)):
                text = page.inner_text("body")
                assert question in text, (n, question)
                assert not [q for q in questions if q != question and q in text], (n, question)
                turn = tab.session.last_turn
                assert turn is not None and turn.question == question
                assert turn.sample_token == tab.session.sample_token
                assert all(
                    a.qa.sample_token == turn.sample_token and a.qa.question == question for a in turn.answers
                )
                # The page draws its own tab's map, and none of the others'.
                size, own = maps[n]
                page.wait_for_function(
                    f"s => ({PAGE_PICTURE_SUMS})(s).includes({own})", arg=list(size), timeout=60_000
                )
                drawn = page.evaluate(PAGE_PICTURE_SUMS, list(size))
                assert not [m for k, (_, m) in enumerate(maps) if k != n and m in drawn], (n, drawn)
        finally:
            for page, _ in pages:
                page.close()
    assert not errors, "JavaScript errors:\n" + "\n".join(errors)


def test_exported_report_is_self_contained_offline(backend, browser, tmp_path):
    session = backend.new_session()
    session.open_scene(backend.scene_names()[0])
    questions = [q.question for q in session.drivelm_questions()][:2]
    session.set_model_choice("both")
    both = session.ask(questions[0], with_faithfulness=False)
    session.select_sample(1)
    session.set_model_choice("baseline")
    single = session.ask(questions[1], with_faithfulness=False)
    assert both.ok and single.ok
    report = tmp_path / "bevlm-report.html"
    report.write_text(session.export_report(), encoding="utf-8")

    errors: list[str] = []
    requests: list[str] = []
    context = browser.new_context(offline=True)  # the network is off ...
    try:
        # ... and anything but the file itself that still tries to leave is recorded and refused.
        def refuse(route) -> None:
            if route.request.url == report.as_uri():
                route.continue_()
            else:
                requests.append(route.request.url)
                route.abort()

        context.route("**/*", refuse)
        page = context.new_page()
        watch_errors(page, errors)
        page.on("request", lambda r: requests.append(r.url))
        page.goto(report.as_uri())
        page.wait_for_load_state("load")
        images = page.eval_on_selector_all(
            "img", "els => els.map(e => ({alt: e.alt, ok: e.complete && e.naturalWidth > 0}))"
        )
        text = page.inner_text("body")
    finally:
        context.close()

    outside = [u for u in requests if u != report.as_uri() and not u.startswith("data:")]
    assert not outside, outside
    assert not errors, errors
    # Turn 1 (both models): mosaic, two maps and their difference; turn 2 (one model): mosaic and its map.
    assert len(images) == 6 and all(i["ok"] for i in images), images
    assert sum(i["alt"] == "six cameras" for i in images) == 2
    shown = " ".join(text.split())  # as the page lays it out, whitespace collapsed
    for result in (both, single):
        assert result.question in shown
        for answer in result.answers:  # the report writes model text through safe_text
            line = f"{answer.model_name}: {safe_text(answer.text or '(no answer)')}"
            assert " ".join(line.split()) in shown, line
    assert "Ground truth" in text
