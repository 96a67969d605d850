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
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import viser

from app.chat import escape_markdown, safe_text
from app.heatmap import DIVERGING, TURBO, Colormap, ColorScale, bev_to_rgba
from app.overlays import camera_mosaic
from app.qa import Method
from app.report import render_bev_image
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
from model.data.sample import Box3D, DataError

log = logging.getLogger(__name__)

PLAY_INTERVAL_S = 0.5  # nuScenes key frames are 2 Hz: play at recorded speed
WHOLE_ANSWER = "whole answer"
PICK_QUESTION = "— pick a DriveLM question —"
NO_QUESTIONS = "— no DriveLM questions for this key frame —"
GROUND_LABELS = {
    GroundMap.DIFFERENCE: "difference (distilled − baseline)",
    GroundMap.BASELINE: "baseline",
    GroundMap.DISTILLED: "distilled",
}
BRAND_RGB = (44, 110, 190)
PENDING_CHARS = 300  # of the question being answered, echoed above the progress bar


class TabUi:
    """All widgets and callbacks of one tab. ``target`` is a ClientHandle (a real tab) or the server."""

    def __init__(self, target: viser.ClientHandle | viser.ViserServer, backend: Backend) -> None:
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
            target, grid, on_box_click=lambda box, _client: self.show_box_details(box)
        )
        self._build()
        first = backend.scene_names()[0]
        with self._quietly():
            self.scene_dropdown.value = first
        self._guard(self._open_scene)(first, now=True)  # the page is complete when the tab connects

    # -- layout ---------------------------------------------------------------------------------

    def _build(self) -> None:
        gui = self.target.gui
        gui.configure_theme(
            control_width="large", dark_mode=False, show_share_button=False, brand_color=BRAND_RGB
        )
        gui.set_panel_label("BEVLM Viewer")
        self.status = gui.add_markdown("")

        with gui.add_folder("Scene"):
            self.scene_dropdown = gui.add_dropdown("Scene", self.backend.scene_names())
            self.sample_slider = gui.add_slider("Key frame", min=1, max=2, step=1, initial_value=1)
            self.play_button = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.sample_info = gui.add_markdown("")

        with gui.add_folder("Ask BEVLM"):
            self.model_dropdown = gui.add_dropdown(
                "Model",
                [c.value for c in (ModelChoice.DISTILLED, ModelChoice.BASELINE, ModelChoice.BOTH)],
                hint="both: ask both models and compare where they looked",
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
            self.conversation = gui.add_markdown(self.session.conversation_markdown(newest_first=True))

        with gui.add_folder("Display", expand_by_default=False):
            # Off by default: the sweep's rings hide the heatmap on the ground.
            self.show_lidar = gui.add_checkbox("LIDAR", False)
            self.show_frustums = gui.add_checkbox("Camera frustums", True)

        with gui.add_folder("Selected object"):
            self.box_details = gui.add_markdown("_Click a box in the 3D view._")

        self.export_button = gui.add_button("Export report", icon=viser.Icon.FILE_EXPORT)

        # The six cameras get a panel of their own, floating along the bottom of the 3D view.
        self.camera_panel = gui.add_panel()
        with self.camera_panel.add_tab("Cameras", viser.Icon.CAMERA):
            self.mosaic = gui.add_image(np.zeros((2, 3, 3), np.uint8), format="jpeg", jpeg_quality=85)
            # These two apply to the 3D view as well.
            self.show_boxes = gui.add_checkbox("Boxes", True, hint="3D boxes, in the cameras and the 3D view")
            self.show_heatmap = gui.add_checkbox("Heatmap", True, hint="where the last answer looked")
        self.camera_panel.float(x=15, y=-15, width=640)

        # Where the answer looked: docked left, next to the 3D view whose ground shows the same map.
        self.where_panel = gui.add_panel()
        with self.where_panel.add_tab("Where it looked", viser.Icon.EYE):
            self.token_dropdown = gui.add_dropdown("Answer token", [WHOLE_ANSWER], disabled=True)
            self.method_dropdown = gui.add_dropdown("Method", [m.value for m in Method])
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

        gui.main_panel.dock_right()
        gui.main_panel.set_width(420)
        self.where_panel.dock_left()
        self.where_panel.set_width(300)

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
        self.export_button.on_click(g(lambda _: self._export()))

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
        questions = self.session.drivelm_questions()
        with self._quietly():
            self.drivelm_dropdown.options = (
                [PICK_QUESTION] + [_question_option(i, q.question) for i, q in enumerate(questions)]
                if questions
                else [NO_QUESTIONS]
            )
            self.drivelm_dropdown.disabled = not questions
            self.drivelm_dropdown.value = self.drivelm_dropdown.options[0]
        self._refresh_pictures(view)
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

    def show_box_details(self, box: Box3D) -> None:
        """A clicked box: class, attributes, distance, speed."""
        self.box_details.content = describe_box(box)

    # -- chat -----------------------------------------------------------------------------------

    def _set_model(self, value: str) -> None:
        self.session.set_model_choice(value)
        self.session.encode_ahead()

    def _pick_drivelm(self, option: str) -> None:
        if option in (PICK_QUESTION, NO_QUESTIONS):
            return
        index = int(option.split(".", 1)[0]) - 1
        questions = self.session.drivelm_questions()
        if 0 <= index < len(questions):
            self.question.value = safe_text(questions[index].question)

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
        self.conversation.content = self.session.conversation_markdown(newest_first=True)
        if result.status is not TurnStatus.OK:
            self._say(result.message)
            return
        self.question.value = ""
        self.ask_info.content = _timing_markdown(result)
        self._in_background(lambda: self._after_answer(result))

    def _progress(self, text: str) -> None:
        self.progress_text.content = f"{self._pending}_{escape_markdown(text)}_"

    def _after_answer(self, result: TurnResult) -> None:
        tokens = self.session.answer_tokens()
        with self._quietly():
            self.token_dropdown.options = [WHOLE_ANSWER] + [_token_option(i, t) for i, t in enumerate(tokens)]
            self.token_dropdown.value = WHOLE_ANSWER
            self.token_dropdown.disabled = not tokens
        self._refresh_where(compute=True)
        self._refresh_pictures()

    # -- where it looked ------------------------------------------------------------------------

    def _set_token(self, option: str) -> None:
        self.session.select_token(None if option == WHOLE_ANSWER else int(option.split(".", 1)[0]) - 1)
        self._recompute()

    def _set_method(self, value: str) -> None:
        self.session.set_method(value)
        self.layer_slider.disabled = value != Method.MEAN.value or self.backend.num_layers < 2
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
        """Maps for new settings: rollout / relevancy / faithfulness may take the worker seconds."""
        self.faithfulness.content = "_computing…_"

        def job() -> None:
            self._refresh_where(compute=True)
            self._refresh_pictures()

        self._in_background(job)

    def _refresh_where(self, compute: bool) -> None:
        """BEV map images, colour bar and faithfulness for the latest answer on this sample.

        ``compute=False`` (a sample switch) only hides what does not apply, never waits for the worker.
        The maps come first; the faithfulness scores (a batch of knocked-out forwards in the worker)
        follow, and also update the chat."""
        session = self.session
        if not session.has_heatmap():
            self.map_image.visible = False
            self.ground_dropdown.visible = False
            self.faithfulness.content = "_Ask a question about this sample to see where the model looked._"
            return
        if not compute:
            return
        compare = session.compare(with_faithfulness=False)
        if compare is not None:
            self.map_image.image = _compare_card(compare)
            self.map_image.label = "baseline | distilled (shared scale) and distilled − baseline"
            views = [compare.baseline, compare.distilled]
        else:
            view = session.heatmap(with_faithfulness=False)
            assert view is not None
            self.map_image.image = _single_card(view)
            self.map_image.label = f"{view.model_name}: {view.method.value}" + (
                f", token “{view.token_text.strip()}”" if view.token_text else ", whole answer"
            )
            views = [view]
        self.map_image.visible = True
        self.ground_dropdown.visible = compare is not None
        self.faithfulness.content = _faith_markdown(views, pending=True)
        scored = [session.heatmap(v.model_name) for v in views]
        self.faithfulness.content = _faith_markdown([v for v in scored if v is not None])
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


def attach(server: viser.ViserServer, backend: Backend) -> dict[int, TabUi]:
    """Build a TabUi for every tab that connects (and drop it when the tab goes). Returns the live map."""
    tabs: dict[int, TabUi] = {}
    server.initial_camera.position = (-22.0, 0.0, 18.0)  # behind and above the ego car
    server.initial_camera.look_at = (12.0, 0.0, 0.0)

    @server.on_client_connect
    def _connect(client: viser.ClientHandle) -> None:
        try:
            tabs[client.client_id] = TabUi(client, backend)
        except Exception:
            log.exception("could not build the viewer for client %s", client.client_id)

    @server.on_client_disconnect
    def _disconnect(client: viser.ClientHandle) -> None:
        tab = tabs.pop(client.client_id, None)
        if tab is not None:
            tab.close()

    return tabs


# ---------------------------------------------------------------------------------------------
# Small renderers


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


def _timing_markdown(result: TurnResult) -> str:
    parts = []
    for a in result.answers:
        encode = f", BEV encoding {_secs(a.qa.encode_s)}" if a.qa.encode_s else ", cached BEV"
        parts.append(f"{escape_markdown(a.model_name)} {_secs(a.qa.answer_s)}{encode}")
    return f"_answered in {_secs(result.seconds)} ({'; '.join(parts)})_"


def _secs(seconds: float) -> str:
    return f"{seconds:.1f} s" if seconds >= 1.0 else f"{seconds * 1e3:.0f} ms"


def _question_option(i: int, question: str) -> str:
    question = " ".join(safe_text(question).split())  # from the QA file: one line, encodable
    short = question if len(question) <= 70 else question[:67] + "…"
    return f"{i + 1}. {short}"


def _token_option(i: int, token: str) -> str:
    shown = safe_text(token.replace("\n", "⏎")).strip() or "␣"
    return f"{i + 1}. {shown}"


def _faith_markdown(views, pending: bool = False) -> str:
    parts = []
    for v in views:
        faith = "computing…" if pending else ("n/a" if v.faithfulness is None else f"{v.faithfulness:+.2f}")
        parts.append(
            f"**{escape_markdown(v.model_name)}** faithfulness {escape_markdown(faith)} · "
            f"{100 * v.bev_share:.0f} % of attention on BEV tokens"
        )
    parts.append(
        "_faithfulness: drop in log p(answer) when the map's top 10 % cells are knocked out, minus the "
        "drop for random cells; > 0 means the map points at what the answer used._"
    )
    return "  \n".join(parts)


def _single_card(view: HeatmapView) -> np.ndarray:
    """One BEV map (ego facing up) over its colour bar."""
    scale = ColorScale(0.0, 1.0)
    bev = render_bev_image(view.bev_map, scale, TURBO, view.grid, view.boxes)
    return _stack([bev, _colorbar(TURBO, scale, "attention", bev.shape[1])], axis=0)


def _compare_card(compare: CompareView) -> np.ndarray:
    """Baseline | distilled on their shared scale; below, the difference and both colour bars."""
    grid = compare.distilled.grid
    boxes = compare.distilled.boxes
    base = render_bev_image(compare.baseline.bev_map, compare.scale, TURBO, grid, boxes)
    dist = render_bev_image(compare.distilled.bev_map, compare.scale, TURBO, grid, boxes)
    diff = render_bev_image(compare.difference, compare.diff_scale, DIVERGING, grid, boxes)
    w = base.shape[1]
    top = _stack([_captioned(base, "baseline"), _captioned(dist, "distilled")], axis=1)
    bars = _stack(
        [
            _colorbar(TURBO, compare.scale, "attention (both maps)", w),
            np.full((24, w, 3), 255, np.uint8),
            _colorbar(DIVERGING, compare.diff_scale, "difference", w),
        ],
        axis=0,
    )
    bottom = _stack(
        [_captioned(diff, "distilled - baseline"), _top_aligned(bars, diff.shape[0] + CAPTION_PX)], axis=1
    )
    return _stack([top, bottom], axis=0)


CAPTION_PX = 26
_GAP_PX = 10
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _captioned(image: np.ndarray, text: str) -> np.ndarray:
    strip = np.full((CAPTION_PX, image.shape[1], 3), 255, np.uint8)
    cv2.putText(strip, text, (4, 18), _FONT, 0.55, (40, 40, 40), 1, cv2.LINE_AA)
    return np.concatenate([strip, image], axis=0)


def _top_aligned(image: np.ndarray, height: int) -> np.ndarray:
    pad = np.full((max(0, height - image.shape[0]), image.shape[1], 3), 255, np.uint8)
    return np.concatenate([np.full((CAPTION_PX, image.shape[1], 3), 255, np.uint8), image, pad], axis=0)[
        :height
    ]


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


def _colorbar(cmap: Colormap, scale: ColorScale, title: str, width: int) -> np.ndarray:
    """A labelled horizontal colour bar: the ramp, then min, title and max underneath."""
    bar_h, text_h = 14, 22
    image = np.full((bar_h + text_h, width, 3), 255, np.uint8)
    image[:bar_h] = cmap.lut_rgb[np.linspace(0, 255, width).astype(np.intp)][None]
    fs, color, y = 0.45, (60, 60, 60), bar_h + 16
    low, high = f"{scale.vmin:.2g}", f"{scale.vmax:.2g}"
    cv2.putText(image, low, (1, y), _FONT, fs, color, 1, cv2.LINE_AA)
    (tw, _), _ = cv2.getTextSize(high, _FONT, fs, 1)
    cv2.putText(image, high, (width - tw - 1, y), _FONT, fs, color, 1, cv2.LINE_AA)
    (tw, _), _ = cv2.getTextSize(title, _FONT, fs, 1)
    cv2.putText(image, title, ((width - tw) // 2, y), _FONT, fs, color, 1, cv2.LINE_AA)
    return image
