"""The viewer's GUI: thin viser callbacks over :class:`app.session.Session`, built once per browser tab.

``attach(server, backend)`` builds a :class:`TabUi` in ``on_client_connect`` with ``client.gui`` /
``client.scene``, so each tab has its own conversation, selection and 3D scene. Tests build one on the
server itself (``TabUi(server, backend)``): the same widgets, driven by setting ``handle.value``.

Callbacks only read widgets, call the Session and write widgets. Anything slow (a question, rollout
or relevancy maps) runs on a thread of its own so the callback returns at once and the page stays
responsive; progress is shown while it runs. No exception reaches viser: every callback goes through
``_guard``, which shows the message in the status line.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
import viser
from viser import uplot

from app.chat import (
    FAITHFULNESS_HELP,
    FIRST_LOOK_MARKDOWN,
    FaithState,
    box_legend_markdown,
    escape_markdown,
    faithfulness_line,
    map_settings_words,
    safe_text,
)
from app.heatmap import DIVERGING, TURBO, Colormap, ColorScale, bev_to_rgba
from app.mass import mass_markdown, mass_shares
from app.models import BASELINE, DISTILLED
from app.overlays import camera_mosaic, overlay_sample
from app.probes import (
    OBJECT_QUESTIONS,
    CounterfactualView,
    MoveAlongLane,
    MoveTo,
    RemoveObject,
    TagLink,
    with_selected,
)
from app.questions import (
    CATEGORY_OPTIONS,
    NO_QUESTIONS,
    QuestionChoice,
    choice_for,
    dropdown_options,
    filter_choices,
    question_choices,
)
from app.replay import (
    HAZARD,
    SCENARIO_KINDS,
    VIEWER_CONFIG,
    ScenarioReplay,
    boxes_at,
    hazard_box_at,
    speed_series,
    step_at,
    xy_global_to_start_ego,
)
from app.report import BEV_IMAGE_PX, MapSource, NamedBox, render_bev_image
from app.scene3d import SceneView, describe_box
from app.session import (
    Backend,
    CompareView,
    GroundMap,
    HeatmapView,
    ModelChoice,
    SampleView,
    Session,
    SessionError,
    TurnResult,
    TurnStatus,
)
from model.data.sample import Box3D, DataError, Sample
from model.lm.attribution import MapMethod

if TYPE_CHECKING:  # viser does not export the modal's handle type
    from viser._gui_handles import GuiModalHandle

log = logging.getLogger(__name__)

PLAY_INTERVAL_S = 0.5  # nuScenes key frames are 2 Hz: play at recorded speed
WHOLE_ANSWER = "whole answer"
NO_BOX = "_Click a box (or a camera image in the 3D view)._"
NO_TURNS = "— no turns yet —"
PICK_TURN = "— pick a turn to go back to —"
GROUND_LABELS = {
    GroundMap.DIFFERENCE: "difference (distilled − baseline)",
    GroundMap.BASELINE: "baseline",
    GroundMap.DISTILLED: "distilled",
}
BRAND_RGB = (44, 110, 190)
REPLAY_RGB = {BASELINE: (230, 140, 30), DISTILLED: BRAND_RGB}  # each model's path, marker and speed
HAZARD_RGB = (200, 30, 30)
PENDING_CHARS = 300  # of the question being answered, echoed above the progress bar
STALE_TICK_S = 1.0  # how often a stale map's banner updates its elapsed time
STALE_GREY, STALE_KEEP = 150, 0.4  # a stale map is blended towards this grey, keeping this much of it
STALE_FAILED = "new map failed: see the status line"
ENLARGED_PX = 750  # a BEV map's side in the Enlarge map window: 2.5 times the panel's
_MODAL_PADDING_PX = 60  # Mantine's modal body and viser's image box pad the image by about this much

MapView = HeatmapView | CompareView  # what the Where it looked card shows: one model's map, or both


@dataclass(frozen=True, eq=False)
class EnlargedWindow:
    """The open Enlarge map window's widgets."""

    modal: GuiModalHandle
    caption: viser.GuiMarkdownHandle
    image: viser.GuiImageHandle
    close_button: viser.GuiButtonHandle


class TabUi:
    """All widgets and callbacks of one tab. ``target`` is a ClientHandle (a real tab) or the server."""

    def __init__(
        self, target: viser.ClientHandle | viser.ViserServer, backend: Backend, show_world: bool = True
    ) -> None:
        self.target = target
        self.backend = backend
        self.session: Session = backend.new_session()
        # Per thread: viser runs the callbacks of a value written by code synchronously on the writing
        # thread, so only that thread's callbacks must not react. A tab-wide flag would also drop what
        # the user does on another thread while the refresh thread rewrites the DriveLM dropdown.
        self._local = threading.local()
        self._playing = threading.Event()
        self._closed = threading.Event()
        # One thread per tab for view refreshes (ordered, never concurrent with each other); questions
        # get their own thread so the view stays usable while the model works.
        self._refresher = ThreadPoolExecutor(max_workers=1, thread_name_prefix="bevlm-tab")
        self._ask_thread: threading.Thread | None = None
        self._show_lock = threading.Lock()
        self._show_pending = False
        self._pending = ""  # the question being answered, as markdown, shown above the progress bar
        self.last_export: str | None = None
        grid = next(iter(backend.models.models.values())).bev_grid
        self.scene_view = SceneView(
            target,
            grid,
            on_box_click=lambda box, _client: self._guard(self.show_box_details)(box),
            on_frustum_click=lambda camera, pixel: self._guard(self._frustum_clicked)(camera, pixel),
            world=None if isinstance(backend.world, str) else backend.world,
        )
        self._probe_thread: threading.Thread | None = None
        self._move_armed = False  # the next click on the ground moves the selected object there
        self._tags: list[TagLink] = []
        self._drivelm_choices: list[QuestionChoice] = []  # the shown key frame's, unfiltered
        self._replay_thread: threading.Thread | None = None
        # While new maps compute the shown card is dimmed under a banner that ticks the elapsed time;
        # the lock keeps the ticker from drawing a stale card over the new map.
        self._map_card: np.ndarray | None = None  # the card last drawn, undimmed
        self._map_view: MapView | None = None  # what it was drawn from, for a redraw or enlarging
        self.enlarged: EnlargedWindow | None = None
        self._stale_lock = threading.Lock()
        self._stale_since: float | None = None  # time.monotonic() the awaited recompute began
        self._stale_method = ""
        self._stale_ticker: threading.Thread | None = None
        # The maps whose scores the faithfulness line shows: marked stale, with their settings, while a
        # settings change is scored (empty while it shows none, e.g. while a new answer's are computed).
        self._faith_views: list[HeatmapView] = []
        self._build(show_world)
        first = backend.scene_names()[0]
        with self._quietly():
            self.scene_dropdown.value = first
        self._guard(self._open_scene)(first, now=True)  # the page is complete when the tab connects

    # -- layout ---------------------------------------------------------------------------------

    def _build(self, show_world: bool) -> None:
        gui = self.target.gui
        gui.configure_theme(
            control_width="large", dark_mode=False, show_share_button=False, brand_color=BRAND_RGB
        )
        # Three docked columns: cameras over the map on the left, the 3D view in the middle, the controls
        # on the right. Docked panels never overlap each other or the controls at any window size (a
        # floating panel has a fixed pixel width and spilled over the controls on a 1280 px laptop), and
        # the user can still drag the seams. The left column is as wide as the camera labels need
        # (LABEL_HEIGHT_OF_TILE_WIDTH: 12 px with the mosaic shown 430 px wide, the column less its
        # padding); at 1280 px the 3D view keeps 420 px. Each panel is placed before it gets content:
        # placing it later remounts the content in the browser, and an image remounted while loading
        # fails there (its blob URL is already revoked).
        gui.main_panel.dock_right()
        gui.main_panel.set_width(400)
        gui.set_panel_label("BEVLM Viewer")
        self.status = gui.add_markdown("")

        with gui.add_folder("Scene"):
            self.scene_dropdown = gui.add_dropdown("Scene", self.backend.scene_names())
            self.sample_slider = gui.add_slider("Key frame", min=1, max=2, step=1, initial_value=1)
            self.play_button = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.sample_info = gui.add_markdown("")

        with gui.add_folder("Ask BEVLM"):
            self.first_look = gui.add_markdown(FIRST_LOOK_MARKDOWN)
            self.model_dropdown = gui.add_dropdown(
                "Model",
                [c.value for c in (ModelChoice.DISTILLED, ModelChoice.BASELINE, ModelChoice.BOTH)],
                hint="both: ask both models and compare where they looked",
            )
            self.drivelm_category = gui.add_dropdown(
                "Category", CATEGORY_OPTIONS, hint="show only this DriveLM category's questions"
            )
            self.drivelm_search = gui.add_text(
                "Find", "", hint="show only DriveLM questions containing this text (e.g. c1, car, CAM_FRONT)"
            )
            self.drivelm_dropdown = gui.add_dropdown(
                "DriveLM", [NO_QUESTIONS], hint="this key frame's DriveLM questions"
            )
            self.question = gui.add_text(
                "Question", "", multiline=True, hint="ask about the scene around the ego car"
            )
            self.ask_button = gui.add_button("Ask", icon=viser.Icon.MESSAGE_QUESTION, color=BRAND_RGB)
            self.progress = gui.add_progress_bar(100.0, animated=True, visible=False)
            self.progress_text = gui.add_markdown("", visible=False)
            self.ask_info = gui.add_markdown("")
            self.turn_dropdown = gui.add_dropdown(
                "Go to turn",
                [NO_TURNS],
                disabled=True,
                hint="back to the key frame a turn asked about, with its maps",
            )
            self.conversation = gui.add_markdown(self.session.conversation_markdown(newest_first=True))

        # Every display toggle in one place; Boxes and Heatmap apply to the cameras and the 3D view alike.
        with gui.add_folder("Display"):
            self.show_boxes = gui.add_checkbox("Boxes", True, hint="3D boxes, in the cameras and the 3D view")
            self.show_heatmap = gui.add_checkbox("Heatmap", True, hint="where the last answer looked")
            # Off by default: the sweep's rings hide the heatmap on the ground.
            self.show_lidar = gui.add_checkbox("LIDAR", False)
            self.show_frustums = gui.add_checkbox("Camera frustums", True)
            generated = not isinstance(self.backend.world, str)
            self.show_world = gui.add_checkbox(
                "World", show_world and generated, disabled=not generated,
                hint="the generated world in the 3D view: road, lane lines, buildings and each object's "
                "class mesh (boxes become outlines)" if generated
                else "a recorded (nuScenes) dataroot has no generated world to draw: the 3D view shows boxes",
            )  # fmt: skip
            self.top_down_button = gui.add_button(
                "Top-down view", icon=viser.Icon.ARROW_DOWN, hint="look straight down on the ego car"
            )

        with gui.add_folder("Selected object"):
            self.box_details = gui.add_markdown(NO_BOX)
            self.about_dropdown = gui.add_dropdown(
                "About it", [q.format(tag="<c1,…>") for q in OBJECT_QUESTIONS],
                hint="the DriveLM question Ask about it asks, with the object's c-tag",
            )  # fmt: skip
            self.ask_about_button = gui.add_button(
                "Ask about it", icon=viser.Icon.MESSAGE_QUESTION, disabled=True
            )
            self.tag_dropdown = gui.add_dropdown(
                "c-tags", [NO_TAGS], disabled=True, hint="select to highlight"
            )

        with gui.add_folder("Counterfactual"):
            unavailable = self.session.probe_unavailable()
            self.probe_info = gui.add_markdown(
                escape_markdown(unavailable) if unavailable else "_Ask, click a box, then edit the world._"
            )
            self.remove_button = gui.add_button("Remove object", icon=viser.Icon.TRASH, disabled=True)
            self.move_metres = gui.add_number("Metres along lane", 5.0, min=-30.0, max=30.0, step=0.5)
            self.move_lane_button = gui.add_button(
                "Move along lane", icon=viser.Icon.ARROW_RIGHT, disabled=True
            )
            self.move_point_button = gui.add_button(
                "Move to clicked point", icon=viser.Icon.POINTER, disabled=True,
                hint="then click the ground in the 3D view",
            )  # fmt: skip
            self.restore_button = gui.add_button("Restore", icon=viser.Icon.ARROW_BACK_UP, disabled=True)
            self.probe_progress = gui.add_markdown("", visible=False)
            self.probe_answers = gui.add_markdown("")
            self.probe_maps = gui.add_image(np.full((2, 2, 3), 255, np.uint8), format="png", visible=False)
            self.probe_cameras = gui.add_image(np.zeros((2, 3, 3), np.uint8), format="jpeg", visible=False)

        with gui.add_folder("Closed-loop replay", expand_by_default=False):
            unavailable = self.session.replay_unavailable()
            self.replay_info = gui.add_markdown(
                escape_markdown(unavailable)
                if unavailable
                else "_Both planners drive a NeuroNCAP-style scenario._"
            )
            self.scenario_dropdown = gui.add_dropdown("Scenario", list(SCENARIO_KINDS))
            first_kind = SCENARIO_KINDS[self.scenario_dropdown.value]
            self.variant_number = gui.add_number("Variant", 0, min=0, max=first_kind.variants - 1, step=1)
            self.seed_number = gui.add_number("Seed", 0, min=0, max=999, step=1, hint="the jitter seed")
            self.run_scenario_button = gui.add_button(
                "Run scenario", icon=viser.Icon.PLAYER_PLAY, disabled=unavailable is not None
            )
            self.cancel_button = gui.add_button("Cancel", icon=viser.Icon.PLAYER_STOP, disabled=True)
            self.replay_progress = gui.add_markdown("", visible=False)
            self.replay_time = gui.add_slider(
                "Replay time", min=0.0, max=VIEWER_CONFIG.duration_s, step=0.1, initial_value=0.0,
                disabled=True, hint="where each ego (its colour) and the hazard (red) are at that time",
            )  # fmt: skip
            names = list(self.backend.models.models)
            self.replay_model = gui.add_dropdown(
                "Replay model", names, hint="whose cameras and planner saliency the replay time shows"
            )
            self.replay_step_caption = gui.add_markdown("", visible=False)
            self.replay_cameras = gui.add_image(np.zeros((2, 3, 3), np.uint8), format="jpeg", visible=False)
            self.replay_saliency = gui.add_image(
                np.full((2, 2, 3), 255, np.uint8), format="png", visible=False
            )
            self.replay_result = gui.add_markdown("")
            self.speed_plot = gui.add_uplot(
                data=(np.zeros(2), *[np.zeros(2) for _ in names]),
                series=(
                    uplot.Series(label="time (s)"),
                    *[uplot.Series(label=f"{n} (m/s)", stroke=_hex(REPLAY_RGB[n]), width=2) for n in names],
                ),
                title="ego speed over time", aspect=1.6, visible=False,
            )  # fmt: skip

        self.export_button = gui.add_button("Export report", icon=viser.Icon.FILE_EXPORT)

        # The six cameras: the top of the left column.
        self.camera_panel = gui.add_panel()
        self.camera_panel.dock_left()
        self.camera_panel.set_width(460)
        with self.camera_panel.add_tab("Cameras", viser.Icon.CAMERA):
            self.mosaic = gui.add_image(np.zeros((2, 3, 3), np.uint8), format="jpeg", jpeg_quality=85)
            self.box_legend = gui.add_markdown(box_legend_markdown())

        # Where the answer looked: under the cameras, next to the 3D view whose ground shows the same map.
        self.where_panel = gui.add_panel()
        self.where_panel.dock_below(self.camera_panel)
        with self.where_panel.add_tab("Where it looked", viser.Icon.EYE):
            self.token_dropdown = gui.add_dropdown("Answer token", [WHOLE_ANSWER], disabled=True)
            self.method_dropdown = gui.add_dropdown("Method", [m.value for m in MapMethod])
            n = self.backend.num_layers
            self.layer_slider = gui.add_multi_slider(
                "Layers", min=0, max=max(1, n - 1), step=1, initial_value=(0, max(1, n - 1)), disabled=n < 2,
                hint="layers averaged by mean attention (rollout and relevancy use all layers)",
            )  # fmt: skip
            self.ground_dropdown = gui.add_dropdown(
                "Ground map", list(GROUND_LABELS.values()), visible=False,
                hint="what colours the ground and the cameras when both models answered",
            )  # fmt: skip
            self.faithfulness = gui.add_markdown("_Ask a question to see where the model looked._")
            # One picture: the map(s) with captions and colour bars (both models side by side plus
            # their difference when both answered).
            self.map_image = gui.add_image(np.full((2, 2, 3), 255, np.uint8), format="png", visible=False)
            self.enlarge_button = gui.add_button(
                "Enlarge map", icon=viser.Icon.ARROWS_MAXIMIZE, visible=False,
                hint="the map card in a large window, drawn at a higher resolution",
            )  # fmt: skip
            # The same map in words: each ground-truth object's share of its mass.
            self.map_objects = gui.add_markdown("", visible=False)

        g = self._guard
        self.scene_dropdown.on_update(g(lambda _: self._quiet or self._open_scene(self.scene_dropdown.value)))
        self.sample_slider.on_update(
            g(lambda _: self._quiet or self._select_sample(int(self.sample_slider.value) - 1))
        )
        self.play_button.on_click(g(lambda _: self._toggle_play()))
        self.model_dropdown.on_update(g(lambda _: self._quiet or self._set_model(self.model_dropdown.value)))
        self.drivelm_dropdown.on_update(
            g(lambda _: self._quiet or self._pick_drivelm(self.drivelm_dropdown.value))
        )
        self.turn_dropdown.on_update(g(lambda _: self._quiet or self._go_to_turn(self.turn_dropdown.value)))
        # On the refresh thread, so a filter and a frame change rewrite the dropdown in the order they came.
        self.drivelm_category.on_update(g(lambda _: self._quiet or self._in_background(self._filter_drivelm)))
        self.drivelm_search.on_update(g(lambda _: self._quiet or self._in_background(self._filter_drivelm)))
        self.ask_button.on_click(g(lambda _: self._start_ask()))
        self.token_dropdown.on_update(g(lambda _: self._quiet or self._set_token(self.token_dropdown.value)))
        self.method_dropdown.on_update(
            g(lambda _: self._quiet or self._set_method(self.method_dropdown.value))
        )
        self.layer_slider.on_update(g(lambda _: self._quiet or self._set_layers(self.layer_slider.value)))
        self.ground_dropdown.on_update(
            g(lambda _: self._quiet or self._set_ground(self.ground_dropdown.value))
        )
        for box in (self.show_boxes, self.show_heatmap):
            box.on_update(g(lambda _: self._in_background(self._refresh_pictures)))
        self.show_lidar.on_update(g(lambda _: self.scene_view.set_lidar_visible(self.show_lidar.value)))
        self.show_frustums.on_update(
            g(lambda _: self.scene_view.set_cameras_visible(self.show_frustums.value))
        )
        self.show_world.on_update(g(lambda _: self.scene_view.set_world_visible(self.show_world.value)))
        if self.show_world.value:  # the layers upload with the first key frame shown
            self.scene_view.set_world_visible(True)
        self.top_down_button.on_click(g(lambda _: self.scene_view.look_from_above()))
        self.export_button.on_click(g(lambda _: self._export()))
        self.enlarge_button.on_click(g(lambda _: self._enlarge()))
        self.ask_about_button.on_click(g(lambda _: self._start_ask_about()))
        self.tag_dropdown.on_update(g(lambda _: self._quiet or self._select_tag(self.tag_dropdown.value)))
        self.remove_button.on_click(g(lambda _: self._start_probe("remove")))
        self.move_lane_button.on_click(g(lambda _: self._start_probe("lane")))
        self.move_point_button.on_click(g(lambda _: self._arm_move()))
        self.restore_button.on_click(g(lambda _: self._restore()))
        self.target.scene.on_click()(g(self._scene_clicked))
        self.scenario_dropdown.on_update(
            g(lambda _: self._quiet or self._pick_scenario(self.scenario_dropdown.value))
        )
        self.run_scenario_button.on_click(g(lambda _: self._start_scenario()))
        self.cancel_button.on_click(g(lambda _: self.session.cancel_scenario()))
        self.replay_time.on_update(g(lambda _: self._quiet or self._show_replay_time(self.replay_time.value)))
        self.replay_model.on_update(g(lambda _: self._show_replay_step(self.replay_time.value)))

    # -- helpers --------------------------------------------------------------------------------

    @property
    def _quiet(self) -> bool:
        """True inside ``_quietly`` on the calling thread: the callback is our own write's echo."""
        return getattr(self._local, "quiet_depth", 0) > 0

    @contextlib.contextmanager
    def _quietly(self) -> Iterator[None]:
        self._local.quiet_depth = getattr(self._local, "quiet_depth", 0) + 1
        try:
            yield
        finally:
            self._local.quiet_depth -= 1

    def _guard(self, fn: Callable, background: bool = False) -> Callable:
        """Callbacks never raise into viser: user errors and bugs both end up in the status line.

        ``background`` jobs also log user and data errors: the next redraw clears the status line,
        so without the log a failed refresh would leave no trace."""

        @functools.wraps(fn)
        def wrapped(*args, **kwargs):
            try:
                return fn(*args, **kwargs)
            except (SessionError, DataError) as e:  # bad input or bad data: say what, no traceback
                if background:
                    log.warning("background refresh %s: %s", getattr(fn, "__qualname__", fn), e)
                self._say(str(e))
            except Exception as e:
                log.exception("viewer %s failed", "background refresh" if background else "callback")
                self._say(f"internal error: {type(e).__name__}: {e}")
            return None

        return wrapped

    def _say(self, text: str) -> None:
        self.status.content = f"⚠ {escape_markdown(text)}" if text else ""

    def _in_background(self, fn: Callable[[], None]) -> None:
        """Run a (possibly slow) view refresh on this tab's refresh thread."""
        if not self._closed.is_set():
            self._refresher.submit(self._guard(fn, background=True))

    # -- timeline -------------------------------------------------------------------------------

    def _open_scene(self, name: str, now: bool = False) -> None:
        view = self.session.open_scene(name)
        with self._quietly():
            self.sample_slider.max = max(2, view.count)
            self.sample_slider.disabled = view.count < 2
            self.sample_slider.value = 1
        if now:
            self._show()
        else:
            self._request_show()

    def _select_sample(self, index: int) -> None:
        self.session.select_sample(index)
        self._request_show()

    def _go_to_turn(self, option: str) -> None:
        number = _turn_number(option)
        if number is None:
            return
        view = self.session.go_to_turn(number)
        with self._quietly():
            self.scene_dropdown.value = view.scene.name
            self.sample_slider.max = max(2, view.count)
            self.sample_slider.disabled = view.count < 2
            self.sample_slider.value = view.index + 1
        self._request_show()

    def _refresh_turns(self) -> None:
        """The Go to turn list after a question: every turn, newest first, none selected."""
        options = self.session.turn_options()
        with self._quietly():
            self.turn_dropdown.options = [PICK_TURN, *options] if options else [NO_TURNS]
            self.turn_dropdown.value = self.turn_dropdown.options[0]
            self.turn_dropdown.disabled = not options

    def _request_show(self) -> None:
        """Redraw the selected sample on the refresh thread. Requests coalesce: dragging the slider
        over twenty key frames draws the latest one, not all twenty, and never two at once."""
        with self._show_lock:
            if self._show_pending:
                return
            self._show_pending = True

        def job() -> None:
            with self._show_lock:
                self._show_pending = False
            self._show()

        self._in_background(job)

    def _show(self) -> None:
        view = self.session.view()
        self._say("")
        self.sample_info.content = _sample_markdown(view)
        # The category and search stay as they were: someone looking for one kind of question steps on.
        self._drivelm_choices = question_choices(self.session.drivelm_questions(), view.sample)
        self._filter_drivelm()
        # Per-frame selections start afresh: an object or answer token of another frame is not this one's
        # (the Session keys both by sample; the widgets must say so too).
        if self.session.selected_box is None:
            self.box_details.content = NO_BOX
        self._set_token_options(self.session.answer_tokens())
        self._refresh_pictures(view)
        self._refresh_tags()
        self._probe_buttons()
        # Back on a sample asked about before: its maps again (this is the refresh thread already).
        self._refresh_where(compute=self.session.has_heatmap())
        if not self._playing.is_set():  # encode ahead while the user reads, not while playing
            self.session.encode_ahead()

    def _toggle_play(self) -> None:
        if self._playing.is_set():
            self._playing.clear()
            return
        if self.session.index >= self.session.num_samples - 1:
            self.sample_slider.value = 1
        self._playing.set()
        self.play_button.label, self.play_button.icon = "Pause", viser.Icon.PLAYER_PAUSE
        threading.Thread(target=self._play_loop, name="bevlm-play", daemon=True).start()

    def _play_loop(self) -> None:
        try:
            while self._playing.is_set() and not self._closed.is_set():
                self._closed.wait(PLAY_INTERVAL_S)
                if not self._playing.is_set() or self._closed.is_set():
                    break
                nxt = self.session.index + 1
                if nxt >= self.session.num_samples:
                    break
                with self._quietly():
                    self.sample_slider.value = nxt + 1
                self._guard(self._select_sample)(nxt)
        finally:
            self._playing.clear()
            if not self._closed.is_set():
                self.play_button.label, self.play_button.icon = "Play", viser.Icon.PLAYER_PLAY

    # -- pictures -------------------------------------------------------------------------------

    def _refresh_pictures(self, view: SampleView | None = None) -> None:
        """Camera mosaic, 3D scene (boxes, frustums, LIDAR) and the ground heatmap for the shown sample."""
        view = view if view is not None else self.session.view()
        show_boxes, show_heatmap = bool(self.show_boxes.value), bool(self.show_heatmap.value)
        images = self.session.camera_images(show_boxes, show_heatmap)
        shown = self.session.display_map()
        texture = (
            None if shown is None else bev_to_rgba(shown.bev_map, shown.scale, shown.cmap, max_alpha=0.7)
        )
        self.mosaic.image = camera_mosaic(images)
        self.scene_view.show_sample(view.sample, images=images, heatmap_rgba=texture)
        self.scene_view.set_boxes_visible(show_boxes)
        self.scene_view.set_heatmap_visible(show_heatmap)
        self.scene_view.set_lidar_visible(bool(self.show_lidar.value))
        self.scene_view.set_cameras_visible(bool(self.show_frustums.value))
        self.scene_view.set_highlight(self.session.selected_box)

    def show_box_details(self, box: Box3D) -> None:
        """A clicked box: class, attributes, distance, speed; it becomes the probes' object."""
        self.session.select_box(box.token)
        self.box_details.content = describe_box(box)
        self._probe_buttons()
        self._in_background(self._refresh_selection)

    def _refresh_selection(self) -> None:
        """The selected object changed: it is marked in the cameras, the 3D view and on the map card."""
        self._refresh_pictures()
        self._redraw_map()

    # -- probes ---------------------------------------------------------------------------------

    def _probe_buttons(self) -> None:
        """Enable what applies: a selected box, a question to re-ask, a world to re-render."""
        selected = self.session.selected_box is not None
        busy = self._probe_thread is not None and self._probe_thread.is_alive()
        can_edit = selected and not busy and self.session.probe_unavailable() is None
        self.ask_about_button.disabled = not selected
        self.remove_button.disabled = self.move_lane_button.disabled = not can_edit
        self.move_point_button.disabled = not can_edit
        self.restore_button.disabled = self.session.counterfactual_view is None

    def _frustum_clicked(self, camera: str, pixel: tuple[float, float] | None) -> None:
        if pixel is None:
            self._say("that click is not on the camera's image")
            return
        box = self.session.box_at_pixel(camera, *pixel)
        if box is None:
            self._say(f"no object at pixel ({pixel[0]:.0f}, {pixel[1]:.0f}) of {camera}")
            return
        self.show_box_details(box)

    def _start_ask_about(self) -> None:
        if self._ask_thread is not None and self._ask_thread.is_alive():
            self._say("still answering your previous question")
            return
        template = next(
            i for i, q in enumerate(OBJECT_QUESTIONS) if q.format(tag="<c1,…>") == self.about_dropdown.value
        )
        self._say("")
        self.ask_button.disabled = self.ask_about_button.disabled = True
        self.progress.visible = self.progress_text.visible = True
        self._pending = ""
        self.progress_text.content = "_queued…_"

        def job() -> None:
            try:
                result = self.session.ask_about(template=template, progress=self._progress)
            finally:
                self.ask_button.disabled = False
                self.progress.visible = self.progress_text.visible = False
                self._probe_buttons()
            self._answered(result)

        self._ask_thread = threading.Thread(target=self._guard(job), name="bevlm-ask-about", daemon=True)
        self._ask_thread.start()

    def _select_tag(self, option: str) -> None:
        if option == NO_TAGS:
            return
        link = self._tags[int(option.split(".", 1)[0]) - 1]
        if link.box_token is None:
            self._say(f"{link.tag} names no box of this key frame")
            return
        box = self.session.select_box(link.box_token)
        assert box is not None
        self.box_details.content = describe_box(box)
        self._probe_buttons()
        self._in_background(self._refresh_selection)

    def _refresh_tags(self) -> None:
        self._tags = self.session.ctags()
        with self._quietly():
            self.tag_dropdown.options = (
                [_tag_option(i, link) for i, link in enumerate(self._tags)] if self._tags else [NO_TAGS]
            )
            self.tag_dropdown.disabled = not self._tags
            selected = self.session.selected_box
            lit = [
                _tag_option(i, link)
                for i, link in enumerate(self._tags)
                if selected is not None and link.box_token == selected.token
            ]
            self.tag_dropdown.value = lit[0] if lit else self.tag_dropdown.options[0]

    def _arm_move(self) -> None:
        self._move_armed = True
        self.probe_info.content = "_Click the ground in the 3D view where the object should stand._"

    def _scene_clicked(self, event: viser.SceneClickEvent) -> None:
        if not self._move_armed:
            return
        self._move_armed = False
        origin, direction = np.asarray(event.ray_origin), np.asarray(event.ray_direction)
        if direction[2] >= -1e-9:
            self._say("that click does not reach the ground; click below the horizon")
            return
        t = -origin[2] / direction[2]
        ground = origin + t * direction  # the scene frame is the ego frame: z = 0 is the ground
        self._start_probe("point", (float(ground[0]), float(ground[1])))

    def _start_probe(self, kind: str, point: tuple[float, float] | None = None) -> None:
        if self._probe_thread is not None and self._probe_thread.is_alive():
            self._say("the counterfactual is still running")
            return
        box = self.session.selected_box
        if box is None:
            self._say("click a box in the 3D view first")
            return
        if kind == "remove":
            edit = RemoveObject(box.token)
        elif kind == "lane":
            edit = MoveAlongLane(box.token, float(self.move_metres.value))
        else:
            assert point is not None
            edit = MoveTo(box.token, point)
        self._say("")
        self.probe_progress.visible = True
        self.probe_progress.content = "_re-rendering the six cameras…_"
        self._probe_thread = threading.Thread(
            target=self._guard(self._run_probe), args=(edit,), name="bevlm-probe", daemon=True
        )
        self._probe_thread.start()
        self._probe_buttons()

    def _run_probe(self, edit) -> None:
        def progress(text: str) -> None:
            self.probe_progress.content = f"_{escape_markdown(text)}_"

        try:
            view = self.session.counterfactual(edit, progress=progress)
        finally:
            self.probe_progress.visible = False
            self._probe_thread = None
            self._probe_buttons()
        self._show_probe(view)

    def _show_probe(self, view: CounterfactualView) -> None:
        self.probe_answers.content = _probe_markdown(view)
        self.probe_maps.image = _probe_card(view)
        self.probe_maps.visible = True
        self.probe_cameras.image = camera_mosaic(overlay_boxes(view.sample, view.images))
        self.probe_cameras.label = "cameras after the edit"
        self.probe_cameras.visible = True
        self.restore_button.disabled = False
        self.scene_view.show_sample(view.sample, images=overlay_boxes(view.sample, view.images))
        self.scene_view.set_highlight(
            next((b for b in view.sample.boxes if b.token == view.edit.box_token), None)
        )

    def _restore(self) -> None:
        self.session.restore()
        self.probe_answers.content = "_Restored: the recorded key frame._"
        self.probe_maps.visible = self.probe_cameras.visible = False
        self._probe_buttons()
        self._in_background(self._refresh_pictures)

    # -- closed-loop replay ---------------------------------------------------------------------

    def _pick_scenario(self, kind: str) -> None:
        variants = SCENARIO_KINDS[kind].variants
        self.variant_number.max = variants - 1
        if self.variant_number.value > variants - 1:
            self.variant_number.value = variants - 1

    def _start_scenario(self) -> None:
        if self._replay_thread is not None and self._replay_thread.is_alive():
            self._say("this tab is already running a scenario; wait for it or press Cancel")
            return
        args = (self.scenario_dropdown.value, int(self.variant_number.value), int(self.seed_number.value))
        self._say("")
        self.replay_progress.content = "_building the scenario…_"
        self.replay_progress.visible = True
        self.cancel_button.disabled = False
        self._replay_thread = threading.Thread(
            target=self._guard(self._run_scenario), args=args, name="bevlm-replay", daemon=True
        )
        self._replay_thread.start()

    def _run_scenario(self, kind: str, variant: int, seed: int) -> None:
        def progress(text: str) -> None:
            self.replay_progress.content = f"_{escape_markdown(text)}_"

        try:
            replay = self.session.run_scenario(kind, variant, seed, progress)
        finally:
            self.replay_progress.visible = False
            self.cancel_button.disabled = True
        if replay is None:
            self.replay_result.content = "_Cancelled: nothing is shown for that run._"
            return
        self._show_replay(replay)

    def _show_replay(self, replay: ScenarioReplay) -> None:
        longest = max(replay.runs.values(), key=lambda r: len(r.times_s))
        paths = [
            (xy_global_to_start_ego(replay, r.ego_xy_global, 0.1), REPLAY_RGB[n])
            for n, r in replay.runs.items()
        ]
        paths.append((xy_global_to_start_ego(replay, longest.hazard_xy_global, 0.1), HAZARD_RGB))
        impacts = [
            (xy_global_to_start_ego(replay, r.impact_xy_global, 0.6)[0], REPLAY_RGB[n])
            for n, r in replay.runs.items()
            if r.impact_xy_global is not None
        ]
        self.scene_view.set_replay(paths, impacts)
        times_s, speeds_mps = speed_series(replay)
        self.speed_plot.data = (times_s, *speeds_mps.values())
        self.speed_plot.visible = True
        end_s = float(max(r.times_s[-1] for r in replay.runs.values()))
        with self._quietly():
            self.replay_time.max = replay.duration_s
            self.replay_time.value = end_s
            self.replay_time.disabled = False
        self._show_replay_time(end_s)
        # The scores last: once they show, the paths, wireframes and time slider are all in place.
        self.replay_result.content = _replay_markdown(replay)

    def _show_replay_time(self, t_s: float) -> None:
        replay = self.session.scenario_replay
        if replay is None:
            return
        self.scene_view.set_replay_boxes(
            [
                (
                    b.center_start_ego,
                    b.size_lwh,
                    b.yaw_start_ego,
                    HAZARD_RGB if b.label == HAZARD else REPLAY_RGB[b.label],
                )
                for b in boxes_at(replay, t_s)
            ]
        )
        self._show_replay_step(t_s)

    def _show_replay_step(self, t_s: float) -> None:
        replay = self.session.scenario_replay
        if replay is None:
            return
        mosaic, card, caption = replay_step_view(replay, self.replay_model.value, t_s)
        self.replay_cameras.image = mosaic
        self.replay_saliency.image = card
        self.replay_step_caption.content = caption
        for handle in (self.replay_step_caption, self.replay_cameras, self.replay_saliency):
            handle.visible = True

    # -- chat -----------------------------------------------------------------------------------

    def _set_model(self, value: str) -> None:
        self.session.set_model_choice(value)
        self.session.encode_ahead()

    def _filter_drivelm(self) -> None:
        choices = self._drivelm_choices
        shown = filter_choices(choices, self.drivelm_category.value, self.drivelm_search.value)
        with self._quietly():
            self.drivelm_category.disabled = self.drivelm_search.disabled = not choices
            self.drivelm_dropdown.options = dropdown_options(choices, shown)
            self.drivelm_dropdown.disabled = not choices
            self.drivelm_dropdown.value = self.drivelm_dropdown.options[0]

    def _pick_drivelm(self, option: str) -> None:
        choice = choice_for(self._drivelm_choices, option)
        if choice is not None:
            self.question.value = safe_text(choice.question)

    def _start_ask(self) -> None:
        text = str(self.question.value)
        if self._ask_thread is not None and self._ask_thread.is_alive():
            self._say("still answering your previous question")
            return
        self._say("")
        self.ask_button.disabled = True
        self.progress.visible = self.progress_text.visible = True
        shown = " ".join(text[:PENDING_CHARS].split())  # a huge paste is refused by the Session anyway
        self._pending = f"**Q:** {escape_markdown(shown)}  \n" if shown else ""
        self.progress_text.content = f"{self._pending}_queued…_"
        self._ask_thread = threading.Thread(
            target=self._guard(self._ask), args=(text,), name="bevlm-ask", daemon=True
        )
        self._ask_thread.start()

    def _ask(self, text: str) -> None:
        try:
            # Faithfulness follows the answer (see _refresh_where): the answer shows seconds sooner.
            result = self.session.ask(text, progress=self._progress, with_faithfulness=False)
        finally:
            self.ask_button.disabled = False
            self.progress.visible = self.progress_text.visible = False
        # Cleared for the next question only if it still holds the one just answered: what the user
        # typed while the answer was pending stays.
        if result.status is TurnStatus.OK and str(self.question.value) == text:
            self.question.value = ""
        self._answered(result)

    def _answered(self, result: TurnResult) -> None:
        """The chat, timing and maps after a question (typed or Ask about it)."""
        self.conversation.content = self.session.conversation_markdown(newest_first=True)
        self._refresh_turns()
        if result.status is not TurnStatus.OK:
            self._say(result.message)
            return
        self.ask_info.content = _timing_markdown(result)
        self._in_background(lambda: self._after_answer(result))

    def _progress(self, text: str) -> None:
        self.progress_text.content = f"{self._pending}_{escape_markdown(text)}_"

    def _set_token_options(self, tokens: list[str]) -> None:
        with self._quietly():
            self.token_dropdown.options = [WHOLE_ANSWER] + [_token_option(i, t) for i, t in enumerate(tokens)]
            self.token_dropdown.value = WHOLE_ANSWER
            self.token_dropdown.disabled = not tokens

    def _after_answer(self, result: TurnResult) -> None:
        self._set_token_options(self.session.answer_tokens())
        self._refresh_where(compute=True)
        self._refresh_pictures()
        self._refresh_tags()

    # -- where it looked ------------------------------------------------------------------------

    def _set_token(self, option: str) -> None:
        self.session.select_token(None if option == WHOLE_ANSWER else int(option.split(".", 1)[0]) - 1)
        self._recompute()

    def _set_method(self, value: str) -> None:
        self.session.set_method(value)
        self.layer_slider.disabled = value != MapMethod.MEAN.value or self.backend.num_layers < 2
        self._recompute()

    def _set_layers(self, value: tuple[int, ...]) -> None:
        first, last = int(min(value)), int(max(value))
        self.session.set_layers(first, min(last, self.backend.num_layers - 1))
        self._recompute()

    def _set_ground(self, label: str) -> None:
        ground = next(g for g, text in GROUND_LABELS.items() if text == label)
        self.session.set_ground(ground)
        self._in_background(self._refresh_pictures)

    def _recompute(self) -> None:
        """Maps for new settings: rollout / relevancy / faithfulness may take the worker seconds. Until
        the new map is drawn the old one stays up, dimmed, with the time waited on a banner; the old
        scores stay too, marked stale."""
        self._faith_pending(recompute=True, views=[])
        ticket = self._mark_stale()

        def job() -> None:
            try:
                self._refresh_where(compute=True, recompute=True)
                self._refresh_pictures()
            finally:
                self._end_stale(ticket)

        self._in_background(job)

    def _mark_stale(self) -> float | None:
        """Dim the shown map and start ticking the time waited into its banner; returns the marking's
        ticket (its start), or None when no map is shown. A later change's marking replaces an earlier
        one's. The label keeps describing the shown (old) map: it is still true of it."""
        if self._map_card is None or not self.map_image.visible:
            return None
        with self._stale_lock:
            self._stale_since = time.monotonic()
            self._stale_method = self.session.method.value
            self.map_image.image = stale_card(self._map_card, stale_caption(self._stale_method, 0.0))
            if self._stale_ticker is None:
                self._stale_ticker = threading.Thread(
                    target=self._tick_stale, name="bevlm-stale", daemon=True
                )
                self._stale_ticker.start()
            return self._stale_since

    def _tick_stale(self) -> None:
        while not self._closed.wait(STALE_TICK_S):
            with self._stale_lock:
                if self._stale_since is None:
                    self._stale_ticker = None
                    return
                elapsed = time.monotonic() - self._stale_since
                self.map_image.image = stale_card(self._map_card, stale_caption(self._stale_method, elapsed))

    def _end_stale(self, ticket: float | None) -> None:
        """The recompute of ``ticket`` is over. Had it drawn a map, ``_show_map`` ended the marking; so a
        marking still on with this ticket means it failed (the status line says why): say so, stop."""
        with self._stale_lock:
            if ticket is None or self._stale_since != ticket:
                return
            self._stale_since = None
            self.map_image.image = stale_card(self._map_card, STALE_FAILED)

    def _show_map(self, view: MapView, label: str) -> None:
        """A freshly computed map's card: it ends any stale marking (under the lock: no tick after it)."""
        card = map_card(view, self.session.selected_box)
        with self._stale_lock:
            self._stale_since = None
            self.map_image.image = card
            self.map_image.label = label
            # Shown before the view is published: whoever sees ``_map_view`` set (a test waiting on
            # it, a click on the button) finds the button there too.
            self.enlarge_button.visible = True
            self._map_card, self._map_view = card, view

    def _redraw_map(self) -> None:
        """The shown map's card again, with the object now selected marked; a stale card stays dimmed
        (the ticker draws the new one dimmed). Runs on the refresh thread, as ``_show_map`` does."""
        view = self._map_view
        if view is None:
            return
        card = map_card(view, self.session.selected_box)
        with self._stale_lock:
            self._map_card = card
            if self._stale_since is None:
                self.map_image.image = card

    def _enlarge(self) -> None:
        """Open the Enlarge map window on the map shown now (with Close; one window at a time)."""
        view = self._map_view
        if view is None:
            self._say("ask a question about this key frame first: there is no map to enlarge")
            return
        with self._stale_lock:
            stale = self._stale_since is not None
        enlarged = enlarged_map(view, self.session.selected_box, stale)
        self._close_enlarged()
        gui = self.target.gui
        with gui.add_modal(enlarged.title) as modal:
            gui.add_html(enlarged_style(enlarged.image.shape[1]))
            caption = gui.add_markdown(enlarged.caption)
            image = gui.add_image(enlarged.image, format="png")
            close_button = gui.add_button("Close", icon=viser.Icon.X)
        close_button.on_click(self._guard(lambda _: self._close_enlarged()))
        self.enlarged = EnlargedWindow(modal, caption, image, close_button)

    def _close_enlarged(self) -> None:
        window, self.enlarged = self.enlarged, None
        if window is not None and not window.modal.closed:
            window.modal.close()

    def _faith_pending(self, recompute: bool, views: list[HeatmapView]) -> None:
        """The faithfulness line while scores are computed. After a settings change (``recompute``) the
        scores shown stay up, marked stale with the settings they are of; otherwise the new maps' lines
        (``views``) say computing."""
        if recompute and self._faith_views:
            self.faithfulness.content = _faith_markdown(self._faith_views, FaithState.STALE)
        elif views:
            self._faith_views = []
            self.faithfulness.content = _faith_markdown(views, FaithState.COMPUTING)
        else:
            self.faithfulness.content = "_computing…_"

    def _refresh_where(self, compute: bool, recompute: bool = False) -> None:
        """BEV map images, colour bar and faithfulness for the latest answer on this sample.

        ``compute=False`` (a sample switch) only hides what does not apply, never waits for the worker.
        The maps come first; the faithfulness scores (a batch of knocked-out forwards in the worker)
        follow, and also update the chat. ``recompute``: for changed map settings of the same answer."""
        session = self.session
        if not session.has_heatmap():
            with self._stale_lock:
                self._stale_since = None
                self._map_card = self._map_view = None
            self.map_image.visible = False
            self.enlarge_button.visible = False
            self.map_objects.visible = False
            self.ground_dropdown.visible = False
            self._faith_views = []
            self.faithfulness.content = "_Ask a question about this sample to see where the model looked._"
            return
        if not compute:
            return
        compare = session.compare(with_faithfulness=False)
        if compare is not None:
            self._show_map(compare, "baseline | distilled (shared scale) and distilled − baseline")
            views = [compare.baseline, compare.distilled]
        else:
            view = session.heatmap(with_faithfulness=False)
            if view is None:  # the sample changed since the check above; its own refresh follows
                return
            self._show_map(
                view,
                f"{view.model_name}: {view.method.value}"
                + (f", token “{view.token_text.strip()}”" if view.token_text else ", whole answer"),
            )
            views = [view]
        self.map_image.visible = True
        self.map_objects.content = _objects_markdown(views)
        self.map_objects.visible = True
        self.ground_dropdown.visible = compare is not None
        self._faith_pending(recompute, views)
        scored = [v for v in (session.heatmap(v.model_name) for v in views) if v is not None]
        self._faith_views = scored
        self.faithfulness.content = _faith_markdown(scored, FaithState.FRESH)
        self.conversation.content = session.conversation_markdown(newest_first=True)

    # -- export ---------------------------------------------------------------------------------

    def _export(self) -> None:
        html = self.session.export_report()
        self.target.send_file_download("bevlm-report.html", html.encode("utf-8"), save_immediately=True)
        self._say("")
        self.last_export = html

    def close(self, wait: bool = False) -> None:
        """Stop playing and refreshing; ``wait`` also lets a running question and refresh finish."""
        self._closed.set()
        self._playing.clear()
        self._refresher.shutdown(wait=wait, cancel_futures=True)
        if wait and self._ask_thread is not None:
            self._ask_thread.join(timeout=60)


def attach(server: viser.ViserServer, backend: Backend, show_world: bool = True) -> dict[int, TabUi]:
    """Build a TabUi for every tab that connects (and drop it when the tab goes). Returns the live map.
    ``show_world``: whether World starts ticked on a generated dataroot."""
    tabs: dict[int, TabUi] = {}
    server.initial_camera.position = (-22.0, 0.0, 18.0)  # behind and above the ego car
    server.initial_camera.look_at = (12.0, 0.0, 0.0)

    def drop(client_id: int) -> None:
        tab = tabs.pop(client_id, None)  # atomic: of two callers, one gets the tab
        if tab is not None:
            tab.close()

    @server.on_client_connect
    def _connect(client: viser.ClientHandle) -> None:
        try:
            tabs[client.client_id] = TabUi(client, backend, show_world)
        except Exception:
            log.exception("could not build the viewer for client %s", client.client_id)
            return
        # viser runs the two callbacks on its thread pool: a client that left while its tab was built
        # had its disconnect callback find nothing. viser forgets a client before that callback runs,
        # so one missing here now has no disconnect coming.
        if client.client_id not in server.get_clients():
            drop(client.client_id)

    @server.on_client_disconnect
    def _disconnect(client: viser.ClientHandle) -> None:
        drop(client.client_id)

    return tabs


# ---------------------------------------------------------------------------------------------
# Small renderers


NO_TAGS = "— no c-tags in the last turn —"


def _tag_option(i: int, link: TagLink) -> str:
    box = "" if link.box_token is not None else " (no box)"
    return f"{i + 1}. {link.tag} · {link.source}{box}"


def overlay_boxes(sample: Sample, images: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return overlay_sample(sample, images, show_boxes=True)


def _hex(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def _replay_markdown(replay: ScenarioReplay) -> str:
    """Each model's NeuroNCAP score, impact speed and impact point (start-ego frame: x ahead, y left)."""
    rows = [
        f"**{escape_markdown(replay.key.label)}**: {escape_markdown(replay.description)}",
        "",
        f"No action would hit it at {replay.reference_impact_s:.1f} s at "
        f"{next(iter(replay.runs.values())).reference_speed_mps:.1f} m/s (the score's reference). "
        "Paths start at the car; the hazard's is red.",
        "",
        "| model | NeuroNCAP | impact speed | impact point | run |",
        "|---|---|---|---|---|",
    ]
    for name, run in replay.runs.items():
        if run.impact_xy_global is None or run.impact_s is None or run.impact_speed_mps is None:
            impact, point = f"none in {replay.duration_s:g} s", "—"
        else:
            x, y, _ = xy_global_to_start_ego(replay, run.impact_xy_global)[0]
            impact, point = f"{run.impact_speed_mps:.1f} m/s at {run.impact_s:.1f} s", f"({x:.1f}, {y:.1f}) m"
        rows.append(
            f"| {escape_markdown(name)} | {run.score:.2f} / 5 | {impact} | {point} | {_secs(run.seconds)} |"
        )
    return "\n".join(rows)


def replay_step_view(
    replay: ScenarioReplay, model_name: str, t_s: float
) -> tuple[np.ndarray, np.ndarray, str]:
    """``model_name``'s planning step at or before ``t_s``: (the six cameras it saw as one mosaic, its
    planner-saliency card (the BEV map, ego facing up, the hazard outlined, over its colour bar), a
    caption). Saliency, not attention: the planning head has none (see ``app.replay.planner_saliency``)."""
    run = replay.runs[model_name]
    step = step_at(run, t_s)
    # Each step on its own scale: the gradient's size varies a lot from step to step, where it lies is
    # what the map is for.
    scale = ColorScale(0.0, float(step.saliency.max()))
    hazard = hazard_box_at(replay, run, step.t_s)
    bev = render_bev_image(step.saliency, scale, TURBO, run.bev_grid, [hazard])
    card = _stack([bev, _colorbar(TURBO, scale, "planner saliency", bev.shape[1])], axis=0)
    caption = (
        f"**{escape_markdown(model_name)}** · planning step {run.steps.index(step) + 1} of "
        f"{len(run.steps)} at {step.t_s:.1f} s: the cameras it saw, and its planner saliency (how "
        "strongly each BEV cell moves the plan; the planning head has no attention), ego facing up, "
        "the hazard outlined"
    )
    return step.mosaic(), card, caption


def _probe_markdown(view: CounterfactualView) -> str:
    lines = [
        f"**Edit:** {escape_markdown(view.description)}  ",
        f"**Q:** {escape_markdown(view.question)}  ",
    ]
    for a in view.answers:
        lines.append(
            f"**{escape_markdown(a.model_name)}** before: {escape_markdown(a.before)} → "
            f"after: {escape_markdown(a.after)}  "
        )
    lines.append(
        f"_re-rendered in {_secs(view.render_s)}, re-encoded and re-asked in {_secs(view.answer_s)}_"
    )
    return "\n".join(lines)


def _probe_card(view: CounterfactualView) -> np.ndarray:
    """Per model: before | after on one shared scale, after − before on one symmetric scale."""
    rows = []
    for a in view.answers:
        before = render_bev_image(a.before_map, view.scale, TURBO, view.grid, view.original_boxes)
        after = render_bev_image(a.after_map, view.scale, TURBO, view.grid, view.sample.boxes)
        diff = render_bev_image(a.difference, view.diff_scale, DIVERGING, view.grid, view.sample.boxes)
        rows.append(
            _stack(
                [
                    _captioned(before, f"{a.model_name} before"),
                    _captioned(after, "after"),
                    _captioned(diff, "after - before"),
                ],
                axis=1,
            )
        )
    w = rows[0].shape[1] // 3
    bars = _stack(
        [
            _colorbar(TURBO, view.scale, "attention", w),
            _colorbar(DIVERGING, view.diff_scale, "difference", w),
        ],
        axis=1,
    )
    return _stack([*rows, bars], axis=0)


def _sample_markdown(view: SampleView) -> str:
    s = view.sample
    counts: dict[str, int] = {}
    for box in s.boxes:
        cls = box.detection_class or "other"
        counts[cls] = counts.get(cls, 0) + 1
    objects = ", ".join(f"{n} {escape_markdown(c)}" for c, n in sorted(counts.items(), key=lambda kv: -kv[1]))
    return (
        f"**{escape_markdown(view.scene.name)}** · key frame {view.index + 1} of {view.count}  \n"
        f"{escape_markdown(view.scene.description)}  \n"
        f"{len(s.boxes)} objects{': ' + objects if objects else ''}"
    )


def timing_parts(result: TurnResult) -> list[tuple[str, float]]:
    """Where a turn's seconds went, in an order that adds up to ``result.seconds``: per model its BEV
    encoding (when not cached), answer and faithfulness check, then the rest (waiting for the model
    worker, checking the answer, drawing the maps), which is what the total leaves over."""
    parts: list[tuple[str, float]] = []
    for a in result.answers:
        name = a.model_name
        if a.qa.encode_s:
            parts.append((f"{name} BEV encoding", a.qa.encode_s))
        parts.append((f"{name} answer", a.qa.answer_s))
        if a.qa.faithfulness_s:
            parts.append((f"{name} faithfulness", a.qa.faithfulness_s))
    rest = result.seconds - sum(seconds for _, seconds in parts)
    parts.append(("waiting in line, checks and maps", max(0.0, rest)))
    return parts


def _timing_markdown(result: TurnResult) -> str:
    shown = " + ".join(f"{escape_markdown(label)} {_secs(s)}" for label, s in timing_parts(result))
    cached = [a.model_name for a in result.answers if not a.qa.encode_s]
    note = f"; cached BEV: {', '.join(cached)}" if cached else ""
    return f"_answered in {_secs(result.seconds)} = {shown}{note}_"


def _secs(seconds: float) -> str:
    return f"{seconds:.1f} s" if seconds >= 1.0 else f"{seconds * 1e3:.0f} ms"


def _turn_number(option: str) -> int | None:
    """The turn number of a Go to turn label ("3. scene-0001 · key frame 4: …"); None for a placeholder."""
    head = option.split(".", 1)[0]
    return int(head) if head.isdigit() else None


def _token_option(i: int, token: str) -> str:
    shown = safe_text(token.replace("\n", "⏎")).strip() or "␣"
    return f"{i + 1}. {shown}"


def _faith_markdown(views: list[HeatmapView], state: FaithState) -> str:
    parts = []
    for v in views:
        layers = v.layers if v.method is MapMethod.MEAN else None  # the others always use every layer
        settings = map_settings_words(v.method.value, layers, v.token_text)
        faith = faithfulness_line(v.faithfulness, settings, state)
        share = f"{100 * v.bev_share:.0f} % of attention on BEV tokens"
        parts.append(f"**{escape_markdown(v.model_name)}** {faith} · {share}")
    parts.append(FAITHFULNESS_HELP)
    return "  \n".join(parts)


def _objects_markdown(views: list[HeatmapView]) -> str:
    """Each shown model's map in words: its top objects' shares of the map's mass, then no object."""
    lines = []
    for v in views:
        shares = mass_shares(v.bev_map, v.grid, v.boxes)
        lines.append(f"**{escape_markdown(v.model_name)}** on objects: {mass_markdown(shares, v.sectors)}")
    return "  \n".join(lines)


def stale_card(card: np.ndarray, caption: str) -> np.ndarray:
    """A map card that no longer matches the settings: blended towards grey, ``caption`` on a banner
    across its top (drawn over the card, so the panel keeps its size)."""
    image = (STALE_KEEP * card.astype(np.float32) + (1 - STALE_KEEP) * STALE_GREY).astype(np.uint8)
    image[:CAPTION_PX] = 255
    cv2.putText(image, caption, (4, 18), _FONT, 0.5, (180, 40, 40), 1, cv2.LINE_AA)
    return image


def stale_caption(method: str, elapsed_s: float) -> str:
    # ASCII "...": OpenCV's Hershey fonts draw no "…".
    return f"recomputing {method}... {elapsed_s:.0f} s"


def map_card(view: MapView, selected: Box3D | None = None, px: int = BEV_IMAGE_PX) -> np.ndarray:
    """The Where it looked card of ``view``, each BEV map ``px`` pixels a side (captions and colour bars
    in proportion), with the objects the turn's c-tags name and the ``selected`` object marked."""
    if isinstance(view, CompareView):
        return _compare_card(view, with_selected(view.distilled.named, selected), px)
    return _single_card(view, with_selected(view.named, selected), px)


@dataclass(frozen=True, eq=False)
class EnlargedMap:
    """What the Enlarge map window shows."""

    title: str
    caption: str  # markdown: model(s) · method · answer token · layers, the question, what is marked
    image: np.ndarray  # the map card at ENLARGED_PX a map


def enlarged_map(view: MapView, selected: Box3D | None = None, stale: bool = False) -> EnlargedMap:
    """``view``'s card drawn large (at ENLARGED_PX, not upscaled) with the caption saying what it is;
    ``stale``: new settings are being computed, so the caption says this map is of the previous ones."""
    if isinstance(view, CompareView):
        shown, models = view.distilled, "baseline | distilled (shared scale) and distilled − baseline"
        # The token at one position of both answers, as the token dropdown names it: "a / b" if they differ.
        texts = [t.strip() for t in (view.baseline.token_text, view.distilled.token_text) if t is not None]
        token = " / ".join(dict.fromkeys(texts)) if texts else None
    else:
        shown, models, token = view, view.model_name, view.token_text
    source = MapSource(shown.method, token, shown.layers).label
    lines = [f"**{escape_markdown(models)}** · {escape_markdown(source)}"]
    if stale:
        lines.insert(0, "_New settings are being computed: this is the map they replace._")
    lines.append(f"**Q:** {escape_markdown(shown.question)}")
    named = with_selected(shown.named, selected)
    if named:
        lines.append("Marked in yellow: " + ", ".join(escape_markdown(n.label) for n in named))
    return EnlargedMap("Where it looked", "  \n".join(lines), map_card(view, selected, ENLARGED_PX))


def enlarged_style(image_width: int) -> str:
    """HTML for the Enlarge map window: viser's modal takes no size and Mantine's default (440 px) is
    narrower than the map's own column, so the window carries a style that widens the modal holding it
    to its image (at most the browser window; scoped by :has, and gone with the window)."""
    width = image_width + _MODAL_PADDING_PX
    return (
        "<style>.mantine-Modal-content:has(.bevlm-enlarged) { flex: 0 0 auto !important; "
        f"width: min(96vw, {width}px) !important; max-width: 96vw !important; }}"
        '</style><div class="bevlm-enlarged"></div>'
    )


def _single_card(view: HeatmapView, named: Sequence[NamedBox], px: int) -> np.ndarray:
    """One BEV map (ego facing up) over its colour bar."""
    scale, zoom = ColorScale(0.0, 1.0), px / BEV_IMAGE_PX
    bev = render_bev_image(view.bev_map, scale, TURBO, view.grid, view.boxes, named, px)
    return _stack([bev, _colorbar(TURBO, scale, "attention", bev.shape[1], zoom)], axis=0)


def _compare_card(compare: CompareView, named: Sequence[NamedBox], px: int) -> np.ndarray:
    """Baseline | distilled on their shared scale; below, the difference and both colour bars."""
    grid = compare.distilled.grid
    boxes = compare.distilled.boxes
    zoom = px / BEV_IMAGE_PX
    base = render_bev_image(compare.baseline.bev_map, compare.scale, TURBO, grid, boxes, named, px)
    dist = render_bev_image(compare.distilled.bev_map, compare.scale, TURBO, grid, boxes, named, px)
    diff = render_bev_image(compare.difference, compare.diff_scale, DIVERGING, grid, boxes, named, px)
    w = base.shape[1]
    top = _stack([_captioned(base, "baseline", zoom), _captioned(dist, "distilled", zoom)], axis=1)
    bars = _stack(
        [
            _colorbar(TURBO, compare.scale, "attention (both maps)", w, zoom),
            np.full((round(24 * zoom), w, 3), 255, np.uint8),
            _colorbar(DIVERGING, compare.diff_scale, "difference", w, zoom),
        ],
        axis=0,
    )
    captioned_diff = _captioned(diff, "distilled - baseline", zoom)
    bottom = _stack([captioned_diff, _top_aligned(bars, captioned_diff.shape[0], zoom)], axis=1)
    return _stack([top, bottom], axis=0)


CAPTION_PX = 26
_GAP_PX = 10
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _captioned(image: np.ndarray, text: str, zoom: float = 1.0) -> np.ndarray:
    """``image`` under a white strip with ``text``; ``zoom``: strip and text for a map that many times
    BEV_IMAGE_PX."""
    strip = np.full((round(CAPTION_PX * zoom), image.shape[1], 3), 255, np.uint8)
    org = (round(4 * zoom), round(18 * zoom))
    cv2.putText(strip, text, org, _FONT, 0.55 * zoom, (40, 40, 40), max(1, round(zoom)), cv2.LINE_AA)
    return np.concatenate([strip, image], axis=0)


def _top_aligned(image: np.ndarray, height: int, zoom: float) -> np.ndarray:
    """``image`` in a white column ``height`` tall, below an empty caption strip (of ``zoom``): it then
    lines up with a captioned map beside it."""
    strip = np.full((round(CAPTION_PX * zoom), image.shape[1], 3), 255, np.uint8)
    pad = np.full((max(0, height - image.shape[0]), image.shape[1], 3), 255, np.uint8)
    return np.concatenate([strip, image, pad], axis=0)[:height]


def _stack(images: list[np.ndarray], axis: int) -> np.ndarray:
    """Concatenate with white gaps, padding the other dimension with white."""
    other = 1 - axis
    size = max(im.shape[other] for im in images)
    padded = []
    for i, im in enumerate(images):
        pad_shape = list(im.shape)
        pad_shape[other] = size - im.shape[other]
        padded.append(np.concatenate([im, np.full(pad_shape, 255, np.uint8)], axis=other))
        if i < len(images) - 1:
            gap_shape = list(padded[-1].shape)
            gap_shape[axis] = _GAP_PX
            padded.append(np.full(gap_shape, 255, np.uint8))
    return np.concatenate(padded, axis=axis)


def _colorbar(cmap: Colormap, scale: ColorScale, title: str, width: int, zoom: float = 1.0) -> np.ndarray:
    """A labelled horizontal colour bar: the ramp, then min, title and max underneath; ``zoom``: ramp
    and text for a map that many times BEV_IMAGE_PX, so its numbers stay legible beside it."""
    bar_h, text_h = round(14 * zoom), round(22 * zoom)
    image = np.full((bar_h + text_h, width, 3), 255, np.uint8)
    image[:bar_h] = cmap.lut_rgb[np.linspace(0, 255, width).astype(np.intp)][None]
    fs, color, y, line = 0.45 * zoom, (60, 60, 60), bar_h + round(16 * zoom), max(1, round(zoom))
    low, high = f"{scale.vmin:.2g}", f"{scale.vmax:.2g}"
    cv2.putText(image, low, (1, y), _FONT, fs, color, line, cv2.LINE_AA)
    (tw, _), _ = cv2.getTextSize(high, _FONT, fs, line)
    cv2.putText(image, high, (width - tw - 1, y), _FONT, fs, color, line, cv2.LINE_AA)
    (tw, _), _ = cv2.getTextSize(title, _FONT, fs, line)
    cv2.putText(image, title, ((width - tw) // 2, y), _FONT, fs, color, line, cv2.LINE_AA)
    return image
