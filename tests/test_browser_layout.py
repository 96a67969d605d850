"""The page's layout on a laptop and on a desktop screen, in Debian's Chromium driven by Playwright.

At 1280x720 and 1920x1080, with every folder opened: each labelled control of viser's panels (its label,
the input beside it, every button) lies inside the viewport once scrolled into view, and the point at its
centre belongs to it (no panel, window or toast sits on top). The camera names in the mosaic are at least
12 px tall as shown. The Top-down view button puts the tab's 3D camera straight above the ego.
Screenshots go to ``artifacts/layout_<width>x<height>.png``.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_browser import ARTIFACTS, open_page, served  # noqa: F401  (served: the module's viewer, a fixture)
from test_browser_tabs import browser  # noqa: F401  (browser: a fixture)
from viewer_server import wait_until

from app.overlays import LABEL_HEIGHT_OF_TILE_WIDTH

pytestmark = pytest.mark.slow

VIEWPORTS = [(1280, 720), (1920, 1080)]
MIN_LABEL_PX = 12.0
MOSAIC_GAP_PX = 4  # camera_mosaic's default gap between tiles

# Folder headers of viser's panels: a clickable bar with a chevron, pointing down while folded.
OPEN_FOLDERS_JS = """() => {
  const folded = [...document.querySelectorAll('svg.tabler-icon-chevron-down')]
    .map((icon) => icon.parentElement)
    .filter((header) => getComputedStyle(header).cursor === 'pointer');
  folded.forEach((header) => header.click());
  return folded.length;
}"""

# viser names each GUI element by a UUID: its labels point at it (``for``), its buttons carry it (``id``).
# Anything else with a label (viser's own settings menu, Mantine's ids) is not part of the page's panels.
# A labelled row is the label's column and the control's column beside it; both must be reachable.
CHECK_CONTROLS_JS = """() => {
  const uuid = /^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$/;
  const shown = (el) => el.getClientRects().length > 0 && el.closest('[inert]') === null;
  const describe = (el) => el === null ? 'nothing'
    : `${el.tagName.toLowerCase()}.${[...el.classList].join('.')} "${(el.innerText || '').slice(0, 40)}"`;
  const targets = [];
  const problems = [];
  for (const label of document.querySelectorAll('label[for]')) {
    if (!uuid.test(label.htmlFor) || !shown(label)) continue;
    const name = label.textContent.trim();
    // The label's paragraph: the centre of a label wrapped onto two lines is between its lines.
    const text = label.closest('p') ?? label;
    targets.push([name, text]);
    const control = text.parentElement?.nextElementSibling;
    if (control) targets.push([`${name} (its input)`, control]);
    else problems.push(`${name}: no control beside the label`);
  }
  for (const button of document.querySelectorAll('button[id]')) {
    if (uuid.test(button.id) && shown(button)) targets.push([button.innerText.trim(), button]);
  }
  for (const [name, el] of targets) {
    el.scrollIntoView({block: 'center', inline: 'nearest'});
    const r = el.getBoundingClientRect();
    if (r.left < 0 || r.top < 0 || r.right > innerWidth || r.bottom > innerHeight) {
      problems.push(`${name}: [${r.left}, ${r.top}, ${r.right}, ${r.bottom}] leaves the viewport`);
      continue;
    }
    const hit = document.elementFromPoint((r.left + r.right) / 2, (r.top + r.bottom) / 2);
    if (hit === null || !el.contains(hit)) problems.push(`${name}: covered by ${describe(hit)}`);
  }
  return {checked: targets.map(([name]) => name), problems};
}"""

# Shown before any answer: the logo and the camera mosaic (maps and probe pictures are hidden).
MOSAIC_JS = """() => {
  const images = [...document.querySelectorAll('img')].filter((img) => img.getClientRects().length > 0);
  const width = (img) => img.getBoundingClientRect().width;
  const widest = images.reduce((a, b) => (width(b) > width(a) ? b : a));
  return [width(widest), widest.naturalWidth];
}"""

# A sample of what the panels show, so a check that found few controls cannot pass quietly.
EXPECTED = {
    "Scene", "Key frame", "Play", "Model", "DriveLM", "Question", "Ask", "Boxes", "Heatmap", "LIDAR",
    "Camera frustums", "Top-down view", "About it", "Metres along lane", "Scenario", "Replay time",
    "Export report", "Method", "Layers", "Go to turn", "Category", "Find",
}  # fmt: skip


@pytest.mark.parametrize(("width", "height"), VIEWPORTS)
def test_no_panel_covers_a_control(served, browser, width: int, height: int):  # noqa: F811
    errors: list[str] = []
    url, _backend, tabs = served
    page, _tab = open_page(browser, url, tabs, (width, height), errors)
    page.wait_for_timeout(1000)  # let the docked columns settle
    try:
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / f"layout_{width}x{height}.png"))  # as a first visit shows it

        shown_width, natural_width = page.evaluate(MOSAIC_JS)
        tile_shown = shown_width * (natural_width - 2 * MOSAIC_GAP_PX) / 3 / natural_width
        assert LABEL_HEIGHT_OF_TILE_WIDTH * tile_shown >= MIN_LABEL_PX, (
            f"mosaic shown {shown_width:.0f} px wide"
        )

        assert page.evaluate(OPEN_FOLDERS_JS) > 0  # Closed-loop replay starts folded
        # The folders' open transition takes 500 ms on a free machine and longer on a busy one: check
        # again until it has settled, so only an overlap that stays is reported.
        for _ in range(20):
            page.wait_for_timeout(500)
            result = page.evaluate(CHECK_CONTROLS_JS)
            if not result["problems"]:
                break
        assert set(result["checked"]) >= EXPECTED, f"not found: {EXPECTED - set(result['checked'])}"
        assert not result["problems"], f"at {width}x{height}:\n" + "\n".join(result["problems"])
    finally:
        page.close()
    assert not errors, "JavaScript errors:\n" + "\n".join(errors)


def test_top_down_view_looks_straight_down(served, browser):  # noqa: F811
    errors: list[str] = []
    url, _backend, tabs = served
    page, tab = open_page(browser, url, tabs, VIEWPORTS[0], errors)
    page.wait_for_timeout(1000)  # let the docked columns settle
    try:
        camera = tab.target.camera

        def looks_down() -> bool:
            view = np.asarray(camera.look_at) - np.asarray(camera.position)
            return camera.position[2] > 50.0 and view[2] / np.linalg.norm(view) < -0.999

        assert not looks_down()  # the initial view is from behind the ego
        page.get_by_role("button", name="Top-down view", exact=True).click()
        # The browser echoes the pose it applied back to the server.
        wait_until(looks_down, 30, "a camera above the ego looking down")
        assert np.allclose(camera.look_at[:2], 0.0, atol=0.5)
        page.wait_for_timeout(1000)
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "layout_top_down.png"))
    finally:
        page.close()
    assert not errors, "JavaScript errors:\n" + "\n".join(errors)
