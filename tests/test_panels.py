"""The GUI in process: a viser server on port 0 with the tiny backend; widgets are driven by setting
``handle.value`` (which runs their callbacks at once) and the effects are awaited."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
import viser
from test_session import YES_NO_Q, make_backend, write_tiny_split

from app.chat import MAP_EXPLAINS, escape_markdown
from app.heatmap import DIVERGING, TURBO
from app.overlays import CLASS_COLORS
from app.panels import ENLARGED_PX, NO_BOX, WHOLE_ANSWER, TabUi
from app.probes import SELECTED_LABEL, box_tag, object_question
from app.report import BEV_IMAGE_PX, NAMED_RGB
from app.session import Backend


def wait_for(condition: Callable[[], bool], timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.02)
    raise AssertionError("condition not reached in time")


@pytest.fixture(scope="module")
def backend(tmp_path_factory) -> Iterator[Backend]:
    split = write_tiny_split(tmp_path_factory.mktemp("panels_split"))
    b = make_backend(split)
    yield b
    b.close()


@pytest.fixture
def ui(backend) -> Iterator[TabUi]:
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    tab = TabUi(server, backend)
    yield tab
    tab.close(wait=True)
    server.stop()


def test_widgets_exist_and_show_the_first_sample(ui, backend):
    assert ui.question.label == "Question" and ui.ask_button.label == "Ask"
    assert ui.scene_dropdown.options == tuple(backend.scene_names())
    assert ui.sample_slider.max == 3 and ui.sample_slider.value == 1  # 1-based for people
    assert ui.model_dropdown.options == ("distilled", "baseline", "both")
    assert ui.method_dropdown.options == ("mean", "rollout", "relevancy", "tam")
    assert len(ui.drivelm_dropdown.options) == 4  # placeholder + three questions
    mosaic = ui.mosaic.image
    assert mosaic.shape == (2 * 90 + 4, 3 * 160 + 8, 3)
    assert ui.scene_view.boxes.visible and len(ui.scene_view.shown_boxes) == 3
    assert not ui.scene_view.heatmap.visible  # nothing asked yet
    ui.show_boxes.value = False  # the toggle hides the boxes in the 3D view and in the cameras
    wait_for(lambda: not ui.scene_view.boxes.visible and not np.array_equal(mosaic, ui.mosaic.image))


def test_ask_puts_the_answer_in_the_chat_and_updates_the_heatmap(ui):
    ui.drivelm_dropdown.value = ui.drivelm_dropdown.options[1]  # pick the yes/no DriveLM question
    assert ui.question.value == YES_NO_Q
    before = ui.mosaic.image.copy()
    ui.ask_button.value = True  # a click: runs the on_click callback, which starts the ask thread
    wait_for(lambda: "ground truth" in ui.conversation.content and ui.scene_view.heatmap.visible)
    content = ui.conversation.content
    assert "Are there moving cars" in content and "**distilled:**" in content
    assert ui.question.value == ""  # cleared for the next question
    heat = ui.scene_view.heatmap
    assert heat.visible and heat.image.ndim == 3 and heat.image.shape[2] == 4 and heat.image[..., 3].max() > 0
    assert ui.map_image.visible and MAP_EXPLAINS in ui.faithfulness.content
    # The map carries the key frame's ground-truth footprints (three cars) in the car colour.
    car = np.array(CLASS_COLORS["car"], dtype=np.uint8)
    assert int(np.all(ui.map_image.image == car, axis=2).sum()) > 20
    assert ui.token_dropdown.options[0] == WHOLE_ANSWER and not ui.token_dropdown.disabled
    assert not np.array_equal(before, ui.mosaic.image)  # the heatmap is projected into the cameras

    # One token, another method: the maps are recomputed on the tab's refresh thread.
    ui.token_dropdown.value = ui.token_dropdown.options[1]
    ui.method_dropdown.value = "rollout"
    wait_for(lambda: "rollout" in (ui.map_image.label or "") and "computing" not in ui.faithfulness.content)
    assert "token" in ui.map_image.label


def test_both_models_show_side_by_side_maps_and_difference(ui):
    ui.model_dropdown.value = "both"
    ui.question.value = "What is behind the ego car?"
    ui.ask_button.value = True
    wait_for(lambda: "**baseline:**" in ui.conversation.content and not ui.ask_button.disabled)
    # The refresh writes the maps, then the ground choice, then the faithfulness lines (one per model).
    wait_for(lambda: ui.ground_dropdown.visible and ui.faithfulness.content.count(MAP_EXPLAINS) >= 2)
    assert ui.map_image.visible and "distilled − baseline" in ui.map_image.label
    assert ui.map_image.image.shape[1] > 2 * BEV_IMAGE_PX  # two maps side by side
    # Enlarged: the same card, each map drawn ENLARGED_PX a side, the difference's bar included.
    ui.enlarge_button.value = True
    large = ui.enlarged.image.image
    assert large.shape[1] > 2 * ENLARGED_PX and large.shape[0] > 2 * ENLARGED_PX
    assert np.all(large == DIVERGING.lut_rgb[255], axis=2).any()
    assert ui.enlarged.caption.content.startswith(f"**{escape_markdown('baseline | distilled')}")


def named_pixels(image: np.ndarray) -> int:
    """How many pixels of ``image`` are in the yellow of a named or selected object."""
    return int(np.all(image == NAMED_RGB, axis=2).sum())


def ask_and_wait(ui: TabUi, question: str) -> None:
    """Ask ``question`` as a user would and wait until its map is drawn."""
    ui.question.value = question
    ui.ask_button.value = True
    wait_for(lambda: ui._map_view is not None and ui._map_view.question == question)


def test_the_object_a_question_names_and_the_selected_one_are_marked_on_the_map(ui):
    ask_and_wait(ui, "Is the road clear?")
    assert named_pixels(ui.map_image.image) == 0  # no c-tag, nothing selected: nothing in yellow

    sample = ui.session.view().sample
    named, other = sorted(sample.boxes, key=lambda b: b.distance)[:2]
    ask_and_wait(ui, object_question(0, box_tag(sample, named)))
    assert [(n.label, n.box.token) for n in ui._map_view.named] == [("c1", named.token)]
    marked = named_pixels(ui.map_image.image)
    assert marked > 20

    # Selecting another object marks it too, on the card shown (no new map is computed).
    ui.show_box_details(other)
    wait_for(lambda: named_pixels(ui.map_image.image) > marked + 20)
    assert ui.session.selected_box.token == other.token


def test_enlarge_map_opens_the_current_map_drawn_large(ui):
    assert not ui.enlarge_button.visible  # no map yet
    ui.enlarge_button.value = True
    assert ui.enlarged is None and "no map to enlarge" in ui.status.content
    ask_and_wait(ui, "Is the road clear?")
    assert ui.enlarge_button.visible
    ui.show_box_details(ui.scene_view.shown_boxes[0])
    wait_for(lambda: named_pixels(ui.map_image.image) > 0)

    ui.enlarge_button.value = True  # a click: the window opens in the callback
    window = ui.enlarged
    assert window is not None and not window.modal.closed
    card, large = ui.map_image.image, window.image.image
    assert large.shape[0] > 2 * card.shape[0] and large.shape[1] > 2 * card.shape[1]
    assert large.shape[1] == ENLARGED_PX  # one map across, drawn at that size, not scaled up
    assert named_pixels(large) > 4 * named_pixels(card)  # the selected object is marked there too
    # The colour bar under the map runs the colour map end to end, its numbers drawn large.
    bar = large[ENLARGED_PX:]
    strip_rows = np.nonzero(np.all(bar == TURBO.lut_rgb[0], axis=2).any(axis=1))[0]
    assert strip_rows.size and np.all(bar == TURBO.lut_rgb[255], axis=2).any()
    text_rows = np.nonzero((bar[strip_rows.max() + 2 :].max(axis=2) < 128).any(axis=1))[0]
    assert text_rows.max() - text_rows.min() + 1 >= 20
    caption = window.caption.content
    assert "**distilled** · mean · whole answer · layers 0–1" in caption
    assert "Is the road clear?" in caption and f"Marked in yellow: {SELECTED_LABEL}" in caption

    # After a settings change, enlarging shows the new map (and the old window is gone).
    ui.method_dropdown.value = "rollout"
    wait_for(lambda: "rollout" in (ui.map_image.label or "") and ui._stale_since is None)
    ui.enlarge_button.value = True
    assert window.modal.closed and ui.enlarged is not window
    assert "**distilled** · rollout · whole answer" in ui.enlarged.caption.content
    assert not np.array_equal(ui.enlarged.image.image, large)

    modal = ui.enlarged.modal
    ui.enlarged.close_button.value = True
    assert modal.closed and ui.enlarged is None


def hold_heatmaps(ui, monkeypatch) -> threading.Event:
    """Make the tab's map recomputes wait (at most 30 s) until the returned event is set."""
    release = threading.Event()
    heatmap = ui.session.heatmap

    def slow_heatmap(*args, **kwargs):
        release.wait(30)
        return heatmap(*args, **kwargs)

    monkeypatch.setattr(ui.session, "heatmap", slow_heatmap)
    return release


def test_the_faithfulness_line_is_marked_stale_until_new_settings_are_scored(ui, monkeypatch):
    turns = len(ui.session.conversation.turns)
    ui.question.value = "Is the road clear?"
    ui.ask_button.value = True
    # Settled on this answer: its turn is in, and the line holds scores, not the placeholder an earlier
    # sample switch left nor the computing line.
    wait_for(
        lambda: (
            len(ui.session.conversation.turns) > turns
            and ui.map_image.visible
            and MAP_EXPLAINS in ui.faithfulness.content
            and "computing" not in ui.faithfulness.content
        )
    )
    fresh = ui.faithfulness.content
    assert "for mean, layers 0–1, whole answer" in fresh and "stale" not in fresh
    number = fresh.split(" for ", 1)[0]  # "**distilled** map explains the answer: yes (+0.12)"

    # Hold the new map and score in the worker: until they come the old number stays, marked stale.
    release = hold_heatmaps(ui, monkeypatch)
    ui.layer_slider.value = (1, 1)
    stale = ui.faithfulness.content
    assert stale.startswith(f"{number} for the previous settings (mean, layers 0–1, whole answer)")
    assert "stale, recomputing" in stale
    release.set()
    wait_for(lambda: "computing" not in ui.faithfulness.content)
    assert "for mean, layer 1, whole answer" in ui.faithfulness.content
    assert "stale" not in ui.faithfulness.content


def test_switching_samples_and_bad_input_never_raise(ui):
    ui.question.value = "   "
    ui.ask_button.value = True
    wait_for(lambda: "type a question" in ui.status.content)
    ui.question.value = "Is the road clear?"
    ui.ask_button.value = True
    wait_for(lambda: "Is the road clear?" in ui.conversation.content and not ui.ask_button.disabled)
    ui.sample_slider.value = 2
    assert ui.session.index == 1
    wait_for(lambda: not ui.scene_view.heatmap.visible)  # the answer was about sample 0
    ui.sample_slider.value = 1
    wait_for(lambda: ui.scene_view.heatmap.visible)
    ui.scene_dropdown.value = ui.scene_dropdown.options[1]
    assert ui.session.scene.name == ui.scene_dropdown.options[1] and ui.sample_slider.value == 1
    wait_for(lambda: escape_markdown(ui.session.scene.name) in ui.sample_info.content)


def test_dragging_the_slider_coalesces_redraws(ui):
    drawn: list[str] = []
    show = ui._show

    def counting_show() -> None:
        drawn.append(ui.session.sample_token)
        show()

    ui._show = counting_show
    for value in (2, 3, 2, 3, 1, 2, 3):
        ui.sample_slider.value = value
    last = ui.session.sample_token
    wait_for(lambda: bool(drawn) and drawn[-1] == last and "key frame 3 of 3" in ui.sample_info.content)
    assert len(drawn) < 7  # not one full redraw per slider step


def test_user_input_is_not_dropped_while_the_refresh_thread_writes_widgets(ui):
    """The refresh thread silences the callbacks of its own widget writes, never the user's: a slider
    step taken while a redraw rewrites the DriveLM dropdown must still select the sample."""
    inside, release = threading.Event(), threading.Event()

    def redraw_writing_widgets() -> None:
        with ui._quietly():  # as _show while it rewrites the DriveLM dropdown
            inside.set()
            release.wait(timeout=30)

    ui._in_background(redraw_writing_widgets)
    assert inside.wait(timeout=30)
    try:
        ui.sample_slider.value = 3
        assert ui.session.index == 2
    finally:
        release.set()
    wait_for(lambda: "key frame 3 of 3" in ui.sample_info.content)


def test_a_failing_background_refresh_is_logged_and_shown(ui, caplog):
    def broken_refresh() -> None:
        raise RuntimeError("mosaic exploded")

    with caplog.at_level("WARNING", logger="app.panels"):
        ui._in_background(broken_refresh)
        wait_for(lambda: "mosaic exploded" in ui.status.content)  # logged before it is shown
    record = next(r for r in caplog.records if "background refresh" in r.getMessage())
    assert record.exc_info is not None and "mosaic exploded" in str(record.exc_info[1])


def test_text_typed_during_an_answer_stays(ui):
    ui.question.value = "Is the road clear?"
    ui.ask_button.value = True  # the ask thread starts with this text ...
    ui.question.value = "What is behind the ego car?"  # ... and the user types the next one meanwhile
    wait_for(lambda: "Is the road clear?" in ui.conversation.content and not ui.ask_button.disabled)
    assert ui.question.value == "What is behind the ego car?"


def test_box_click_shows_its_details(ui):
    box = ui.scene_view.shown_boxes[0]
    ui.show_box_details(box)  # what the batched mesh's click callback calls
    assert "**car**" in ui.box_details.content and f"{box.distance:.1f} m" in ui.box_details.content


def test_a_frame_change_resets_the_selected_object_and_the_answer_token(ui):
    ui.question.value = "Is the road clear?"
    ui.ask_button.value = True
    wait_for(lambda: "Is the road clear?" in ui.conversation.content and not ui.token_dropdown.disabled)
    ui.token_dropdown.value = ui.token_dropdown.options[1]
    ui.show_box_details(ui.scene_view.shown_boxes[0])
    assert "**car**" in ui.box_details.content and not ui.ask_about_button.disabled
    ui.sample_slider.value = 2  # the next key frame
    wait_for(lambda: ui.box_details.content == NO_BOX)
    wait_for(lambda: ui.token_dropdown.value == WHOLE_ANSWER and ui.token_dropdown.disabled)
    wait_for(lambda: ui.ask_about_button.disabled)  # nothing selected on this frame to ask about
    ui.sample_slider.value = 1  # back: the answer asked there is selectable again, from its whole
    wait_for(lambda: not ui.token_dropdown.disabled)
    assert ui.token_dropdown.value == WHOLE_ANSWER


def test_export_sends_a_report(ui):
    ui.question.value = "Anything to report?"
    ui.ask_button.value = True
    wait_for(lambda: "Anything to report?" in ui.conversation.content and not ui.ask_button.disabled)
    ui.export_button.value = True
    assert ui.last_export.startswith("<!DOCTYPE html>") and "Anything to report?" in ui.last_export


def test_play_advances_samples(ui):
    ui.play_button.value = True
    wait_for(lambda: ui.session.index == 2, timeout=20)
    wait_for(lambda: ui.play_button.label == "Play", timeout=20)  # stops at the end of the scene
    assert ui.sample_slider.value == 3


def test_go_to_turn_returns_to_its_key_frame_and_maps(ui):
    ui.sample_slider.value = 1
    ui.question.value = "Is the road clear?"
    ui.ask_button.value = True
    wait_for(lambda: not ui.turn_dropdown.disabled)
    label = ui.turn_dropdown.options[1]  # newest first, after the placeholder
    assert "key frame 1: Is the road clear?" in label
    ui.sample_slider.value = 2
    wait_for(lambda: ui.token_dropdown.disabled)  # nothing asked on this frame
    ui.turn_dropdown.value = label
    wait_for(lambda: ui.sample_slider.value == 1 and not ui.token_dropdown.disabled and ui.map_image.visible)
    assert ui.session.index == 0


def test_the_timing_line_adds_up(ui):
    from app.panels import timing_parts

    ui.question.value = "Is the road clear?"
    ui.ask_button.value = True
    wait_for(lambda: "answered in" in ui.ask_info.content)
    result = ui.session.last_turn
    parts = timing_parts(result)
    assert sum(seconds for _, seconds in parts) == pytest.approx(result.seconds, abs=1e-6)
    assert any(label.endswith(" answer") for label, _ in parts)
    assert " = " in ui.ask_info.content and "waiting in line" in ui.ask_info.content
