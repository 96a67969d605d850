"""Probes of what the model understands: counterfactual edits of a generated world, and DriveLM c-tags.

Counterfactual: a generated split's world is rebuilt by the generator itself (``build_scene`` from the
split config the generator wrote, or the split's defaults for splits that predate that file), checked
against the tables (ego pose, calibration, every box), edited (an object removed or moved) and
re-rendered by the generator's renderer. The edited key frame is written as JPEGs exactly as the
generator writes them, so the encoder reads it through the same loader and history rule as a real
frame. Nothing here guesses a world from the tables: a split that does not match its rebuild is
refused with a sentence.

c-tags: ``<cN,CAM,x,y>`` as DriveLM writes them (``format_tag``): the centre of the object's 2D box in
the camera that sees most of it, at the dataset's image size (the generator's ``most_visible_boxes``).

Nothing here imports viser or the Session.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from app.heatmap import ColorScale
from app.overlays import box_segments_px
from app.report import NamedBox
from model.data.drivelm import ObjectTag, format_tag, parse_tag
from model.data.geometry import (
    BevGrid,
    ego_footprints,
    footprints,
    invert_transform,
    rectangles_overlap,
    transform_points,
)
from model.data.nuscenes import NuScenes
from model.data.rig import RigCamera, make_rig
from model.data.sample import CAMERA_NAMES, Box3D, CameraView, Sample
from model.data.world.agents import Scene
from model.data.world.generate import (
    JPEG_QUALITY,
    KEY_FRAME_HZ,
    LOCATION,
    SPLITS,
    SplitConfig,
    build_scene,
    default_config,
    read_split_config,
)
from model.data.world.questions import most_visible_boxes
from model.data.world.render import render_cameras
from model.data.world.state import AgentState, WorldState

NOT_GENERATED = (
    "The counterfactual probe needs a generated world: this is a recorded (nuScenes) dataroot, so there is "
    "nothing to re-render."
)
BOX_MATCH_M = 0.01  # a table box and its simulated agent: the generator wrote the same centre
POSE_MATCH = 1e-6  # the rebuilt ego pose and calibration against the tables'
LANE_MATCH_M = 2.5  # an object farther than this from every lane centre line is not "on a lane"
LANE_HEADING_COS = math.cos(math.radians(45.0))  # and its heading must follow the lane's direction
CTAG_LINK_PX = 16.0  # DriveLM's match radius: a tag within this of a box's tag point names that box
OBJECT_QUESTIONS: tuple[str, ...] = (
    "What is the moving status of object {tag}?",
    "What is the object {tag}?",
    "What is the future state of {tag}?",
)


class ProbeError(ValueError):
    """A probe that cannot run as asked; the message is one sentence for the user."""


# ---------------------------------------------------------------------------------------------
# The generated world, rebuilt


@dataclass(frozen=True, eq=False)
class WorldFrame:
    """One key frame's world as the generator simulated it."""

    scene: Scene
    state: WorldState  # at the key frame, from the logged ego pose
    agent_of_box: dict[str, int]  # table box token -> index into state.agents
    rig: dict[str, RigCamera]  # the cameras the split was rendered with


class GeneratedWorld:
    """Rebuilds a generated split's scenes (cached, one lock: building a scene takes about a second)."""

    def __init__(self, config: SplitConfig, scene_index: dict[str, int]) -> None:
        self.config = config
        self._scene_index = scene_index  # scene name -> index in the split (scene-0003 -> 3)
        self._rig = make_rig(config.scale)
        self._scenes: dict[int, Scene] = {}
        self._lock = threading.Lock()

    @staticmethod
    def open(dataset: NuScenes) -> GeneratedWorld | str:
        """The split's world, or the sentence saying why it has none."""
        split = dataset.version.removeprefix("v1.0-")
        scenes = dataset.scenes()
        if split not in SPLITS or not scenes or any(s.location != LOCATION for s in scenes):
            return NOT_GENERATED
        try:
            config = read_split_config(dataset.dataroot, split)
        except ValueError as e:
            return f"The counterfactual probe is off: {e}."
        config = config if config is not None else default_config(split)
        index = {}
        for s in scenes:
            number = s.name.removeprefix("scene-")
            if not number.isdigit():
                return NOT_GENERATED
            index[s.name] = int(number)
        return GeneratedWorld(config, index)

    def scene(self, sample: Sample) -> Scene:
        """The rebuilt scene of ``sample``, checked against its scene name, key-frame time and ego pose
        (ProbeError when they do not match); its boxes are not checked (``frame`` does)."""
        index = self._scene_index.get(sample.scene_name)
        if index is None:
            raise ProbeError(f"scene {sample.scene_name} is not one the generator made")
        with self._lock:
            scene = self._scenes.get(index)
            if scene is None:
                scene = build_scene(self.config, index)
                self._scenes[index] = scene
        if (
            scene.name != sample.scene_name
            or sample.timestamp not in scene.key_frame_times(KEY_FRAME_HZ)
            or np.abs(scene.ego_pose(sample.timestamp) - sample.T_global_from_ego).max() > POSE_MATCH
        ):
            raise ProbeError(self._mismatch(sample))
        return scene

    def _mismatch(self, sample: Sample) -> str:
        return (
            f"scene {sample.scene_name} does not match the world rebuilt from split "
            f"{self.config.split!r} with seed {self.config.seed}, so it cannot be re-rendered"
        )

    def frame(self, sample: Sample) -> WorldFrame:
        """The world of ``sample``, checked against its tables (ProbeError when it does not match)."""
        scene = self.scene(sample)
        mismatch = self._mismatch(sample)
        state = scene.state_at(sample.timestamp)
        for name, cam in self._rig.items():
            view = sample.cameras.get(name)
            if view is None or (view.width, view.height) != (cam.width, cam.height):
                raise ProbeError(mismatch)
            if (
                np.abs(view.K - cam.K).max() > POSE_MATCH
                or np.abs(view.T_ego_from_cam - cam.T_ego_from_cam).max() > POSE_MATCH
            ):
                raise ProbeError(mismatch)
        centers_global = np.array([a.center_global for a in state.agents]).reshape(-1, 3)  # (A, 3)
        agent_of_box = {}
        for box in sample.boxes:
            center_global = transform_points(sample.T_global_from_ego, box.center_ego[None])[0]
            dist = np.linalg.norm(centers_global - center_global, axis=1)  # (A,)
            best = int(np.argmin(dist)) if len(dist) else -1
            if best < 0 or dist[best] > BOX_MATCH_M or state.agents[best].spec.category != box.category:
                raise ProbeError(mismatch)
            agent_of_box[box.token] = best
        return WorldFrame(scene, state, agent_of_box, self._rig)


# ---------------------------------------------------------------------------------------------
# Edits


@dataclass(frozen=True)
class RemoveObject:
    box_token: str


@dataclass(frozen=True)
class MoveAlongLane:
    box_token: str
    metres: float  # + along the lane's driving direction, − back


@dataclass(frozen=True)
class MoveTo:
    box_token: str
    xy_ego: tuple[float, float]  # the clicked ground point, ego frame of the key frame


Edit = RemoveObject | MoveAlongLane | MoveTo


@dataclass(frozen=True, eq=False)
class EditedFrame:
    state: WorldState  # the edited world, for the renderer
    boxes: tuple[Box3D, ...]  # the key frame's boxes after the edit (ego frame)
    description: str  # "removed the car 12.3 m away"


def apply_edit(frame: WorldFrame, sample: Sample, edit: Edit) -> EditedFrame:
    """The edited world and boxes; ProbeError (one sentence) for an unknown box, an object moved
    into another object or the ego, off its lane or off the map."""
    box = next((b for b in sample.boxes if b.token == edit.box_token), None)
    if box is None:
        raise ProbeError("the selected object is not in this key frame; click a box first")
    index = frame.agent_of_box[box.token]
    agents = list(frame.state.agents)
    what = f"the {box.detection_class or box.category} {box.distance:.1f} m away"
    if isinstance(edit, RemoveObject):
        del agents[index]
        state = dataclasses.replace(frame.state, agents=tuple(agents))
        return EditedFrame(state, tuple(b for b in sample.boxes if b.token != box.token), f"removed {what}")
    agent = agents[index]
    if isinstance(edit, MoveAlongLane):
        if not math.isfinite(edit.metres) or edit.metres == 0:
            raise ProbeError("say how many metres to move the object along its lane (not 0)")
        xy_global, yaw_global = _along_lane(frame.state, agent, edit.metres)
        how = f"moved {what} {edit.metres:+.1f} m along its lane"
    else:
        x, y = (float(v) for v in edit.xy_ego)
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ProbeError("the clicked ground point is not a finite position")
        xy_global = transform_points(sample.T_global_from_ego, np.array([[x, y, 0.0]]))[0, :2]
        yaw_global = agent.yaw_global
        how = f"moved {what} to ({x:.1f}, {y:.1f}) m in the ego frame"
    if not _on_map(frame.state, xy_global):
        raise ProbeError("that position is off the map; move the object onto the ground of the scene")
    moved = _moved(agent, xy_global, yaw_global)
    others = [a for i, a in enumerate(agents) if i != index]
    if _overlaps(moved, others, frame.state.T_global_from_ego):
        raise ProbeError("the object would stand inside another object or the ego car; pick a free spot")
    agents[index] = moved
    state = dataclasses.replace(frame.state, agents=tuple(agents))
    T_ego_from_global = invert_transform(sample.T_global_from_ego)
    new_box = _box_in_ego(box, moved, T_ego_from_global)
    boxes = tuple(new_box if b.token == box.token else b for b in sample.boxes)
    return EditedFrame(state, boxes, how)


def _along_lane(state: WorldState, agent: AgentState, metres: float) -> tuple[np.ndarray, float]:
    """The agent's lane (nearest centre line going its way) and the pose ``metres`` further along it."""
    xy = agent.center_global[:2]
    heading = np.array([math.cos(agent.yaw_global), math.sin(agent.yaw_global)])
    best: tuple[float, np.ndarray, np.ndarray, float] | None = None  # (distance, points, along, s)
    for points in state.layout.lanes.values():
        points = np.asarray(points, dtype=np.float64)  # (N, 2)
        steps = np.diff(points, axis=0)  # (N-1, 2)
        lengths = np.linalg.norm(steps, axis=1)
        ok = lengths > 1e-9
        if not ok.any():
            continue
        along = np.concatenate([[0.0], np.cumsum(lengths)])  # (N,)
        f = np.clip(np.einsum("ij,ij->i", xy - points[:-1], steps) / np.where(ok, lengths**2, 1.0), 0.0, 1.0)
        foot = points[:-1] + f[:, None] * steps  # (N-1, 2)
        dist = np.where(ok, np.linalg.norm(foot - xy, axis=1), np.inf)
        i = int(np.argmin(dist))
        if float(steps[i] @ heading) / lengths[i] < LANE_HEADING_COS:
            continue
        if best is None or dist[i] < best[0]:
            best = (float(dist[i]), points, along, float(along[i] + f[i] * lengths[i]))
    if best is None or best[0] > LANE_MATCH_M:
        raise ProbeError("this object is not on a lane; click a ground point to move it there instead")
    _, points, along, s = best
    target = s + metres
    if not 0.0 <= target <= along[-1]:
        raise ProbeError(f"moving it {metres:+.1f} m runs off the end of its lane; try a shorter move")
    xy_new = np.array([np.interp(target, along, points[:, k]) for k in (0, 1)])
    i = min(int(np.searchsorted(along, target, side="right")) - 1, len(points) - 2)
    direction = points[i + 1] - points[i]
    return xy_new, math.atan2(direction[1], direction[0])


def _on_map(state: WorldState, xy_global: np.ndarray) -> bool:
    point = (float(xy_global[0]), float(xy_global[1]))
    return any(
        cv2.pointPolygonTest(np.asarray(g.polygon_xy, dtype=np.float32).reshape(-1, 1, 2), point, False) >= 0
        for g in state.layout.ground
    )


def _moved(agent: AgentState, xy_global: np.ndarray, yaw_global: float) -> AgentState:
    """``agent`` at a new pose; its speed is kept, its velocity turned with it."""
    turn = yaw_global - agent.yaw_global
    c, s = math.cos(turn), math.sin(turn)
    vx, vy = (float(v) for v in agent.velocity_global)
    return dataclasses.replace(
        agent,
        center_global=np.array([xy_global[0], xy_global[1], agent.center_global[2]]),
        yaw_global=float(math.remainder(yaw_global, 2 * math.pi)),
        velocity_global=np.array([c * vx - s * vy, s * vx + c * vy]),
    )


def _overlaps(agent: AgentState, others: list[AgentState], T_global_from_ego: np.ndarray) -> bool:
    l, w, _ = agent.spec.size_lwh
    mine = footprints(agent.center_global[:2], agent.yaw_global, l, w)  # (4, 2)
    ego_yaw = math.atan2(T_global_from_ego[1, 0], T_global_from_ego[0, 0])
    if rectangles_overlap(mine, ego_footprints(T_global_from_ego[:2, 3], ego_yaw)):
        return True
    if not others:
        return False
    centers = np.stack([o.center_global[:2] for o in others])  # (A, 2)
    yaws = np.array([o.yaw_global for o in others])
    sizes = np.array([o.spec.size_lwh for o in others])  # (A, 3)
    theirs = footprints(centers, yaws, sizes[:, 0], sizes[:, 1])  # (A, 4, 2)
    return bool(rectangles_overlap(mine[None], theirs).any())


def _box_in_ego(box: Box3D, agent: AgentState, T_ego_from_global: np.ndarray) -> Box3D:
    center_ego = transform_points(T_ego_from_global, agent.center_global[None])[0]
    ego_yaw_global = math.atan2(T_ego_from_global[0, 1], T_ego_from_global[0, 0])
    R = T_ego_from_global[:2, :2]
    return dataclasses.replace(
        box,
        center_ego=center_ego,
        yaw_ego=float(math.remainder(agent.yaw_global - ego_yaw_global, 2 * math.pi)),
        velocity_ego=R @ agent.velocity_global,
    )


def render_edited(
    edited: EditedFrame, frame: WorldFrame, sample: Sample, token: str, out_dir: Path
) -> Sample:
    """Render the six cameras of the edited world with the generator's renderer, write them as the
    generator does (JPEG at its quality) under ``out_dir`` and return the key frame that reads them:
    same calibration, pose and previous frame (so the same history rule applies), the edited boxes."""
    cameras: dict[str, CameraView] = {}
    for name, image in render_cameras(edited.state, frame.rig).items():
        path = out_dir / f"{token}__{name}.jpg"
        ok, jpeg = cv2.imencode(".jpg", image[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise RuntimeError(f"JPEG encoding of the re-rendered {name} failed")
        path.write_bytes(jpeg.tobytes())
        cameras[name] = dataclasses.replace(sample.cameras[name], image_path=path, sample_data_token="")
    return dataclasses.replace(
        sample, token=token, cameras=cameras, boxes=edited.boxes, next_token="", lidar_path=None, extras={}
    )


@dataclass(frozen=True, eq=False)
class ProbeAnswer:
    """One model's answers to the same question before and after the edit, with its maps."""

    model_name: str
    before: str
    after: str
    before_map: np.ndarray  # (h, w) whole-answer mean attention on the original key frame
    after_map: np.ndarray  # (h, w) on the edited key frame
    difference: np.ndarray  # (h, w) after − before


@dataclass(frozen=True, eq=False)
class CounterfactualView:
    edit: Edit
    description: str
    question: str
    sample: Sample  # the edited key frame
    original_boxes: tuple[Box3D, ...]  # the recorded key frame's boxes (outlined on the before maps)
    images: dict[str, np.ndarray]  # camera -> (h, w, 3) display-size re-rendered image, no overlays
    answers: tuple[ProbeAnswer, ...]
    grid: BevGrid
    scale: ColorScale  # shared by every before and after map
    diff_scale: ColorScale  # symmetric about zero, shared by every difference
    render_s: float
    answer_s: float
    seconds: float


# ---------------------------------------------------------------------------------------------
# c-tags


@dataclass(frozen=True)
class TagLink:
    """A c-tag found in a question, answer or ground truth, with the box it names (if any)."""

    tag: ObjectTag
    source: str  # "question", "ground truth", or the answering model's name
    box_token: str | None


def box_tag(sample: Sample, box: Box3D) -> ObjectTag:
    """The DriveLM tag of ``box``: its 2D box centre in the camera that sees most of it."""
    box2d = most_visible_boxes([box], sample)[0]
    if box2d is None:
        raise ProbeError("no camera sees this object, so it has no c-tag to ask about")
    cx, cy = box2d.center
    return parse_tag(format_tag(1, box2d.camera, cx, cy))  # the tag as written: one decimal


def object_question(template: int, tag: ObjectTag) -> str:
    return OBJECT_QUESTIONS[template].format(tag=str(tag))


def ctag_problem(text: str, sample: Sample) -> str | None:
    """The sentence for the first bad c-tag a user wrote in ``text`` (camera, off-image point,
    malformed numbers), or None when every ``<c...>`` is a tag of this key frame's cameras."""
    start = text.find("<c")
    while start >= 0:
        end = text.find(">", start)
        candidate = text[start : end + 1] if end >= 0 else text[start:]
        if _looks_like_tag(candidate):
            problem = _tag_problem(candidate, sample)
            if problem is not None:
                return problem
        start = text.find("<c", start + 2)
    return None


def _looks_like_tag(candidate: str) -> bool:
    """``<c`` then a digit or a comma: what someone writing a c-tag starts with (not "<code>")."""
    return len(candidate) > 2 and (candidate[2].isdigit() or candidate[2] == ",")


def _tag_problem(candidate: str, sample: Sample) -> str | None:
    shown = candidate if len(candidate) <= 60 else candidate[:59] + "…"
    if not candidate.endswith(">"):
        return f"the c-tag {shown} is not closed; write it as <c1,CAM_FRONT,x,y>"
    parts = candidate[2:-1].split(",")
    if len(parts) != 4 or not parts[0].isdigit():
        return f"the c-tag {shown} is malformed; write it as <c1,CAM_FRONT,x,y>"
    camera = parts[1]
    if camera not in CAMERA_NAMES:
        cameras = ", ".join(CAMERA_NAMES)
        return f"the c-tag {shown} names camera {camera!r}, which does not exist; use one of {cameras}"
    try:
        tag = parse_tag(candidate)
    except ValueError:
        return f"the c-tag {shown} has malformed numbers; x and y are pixel coordinates such as 812.0,460.5"
    view = sample.cameras.get(camera)
    if view is not None and not (0.0 <= tag.x <= view.width and 0.0 <= tag.y <= view.height):
        return f"the c-tag {shown} points off the {camera} image, which is {view.width}×{view.height} pixels"
    return None


def link_tags(texts: list[tuple[str, str]], sample: Sample) -> list[TagLink]:
    """Every well-formed c-tag of ``texts`` ((source, text) pairs) with the box it names: the box whose
    own tag point in that camera is nearest, within CTAG_LINK_PX. Malformed tags are skipped (an answer
    may garble one; the user's question was checked before it was asked)."""
    points: dict[str, list[tuple[float, float, str]]] = {}
    for box, box2d in zip(sample.boxes, most_visible_boxes(list(sample.boxes), sample), strict=True):
        if box2d is not None:
            cx, cy = box2d.center
            points.setdefault(box2d.camera, []).append((cx, cy, box.token))
    links, seen = [], set()
    for source, text in texts:
        start = text.find("<c")
        while start >= 0:
            end = text.find(">", start)
            if end < 0:
                break
            try:
                tag = parse_tag(text[start : end + 1])
            except ValueError:
                tag = None
            if tag is not None and (str(tag), source) not in seen:
                seen.add((str(tag), source))
                near = [
                    (math.hypot(x - tag.x, y - tag.y), token) for x, y, token in points.get(tag.camera, [])
                ]
                best = min(near, default=None)
                box_token = best[1] if best is not None and best[0] <= CTAG_LINK_PX else None
                links.append(TagLink(tag, source, box_token))
            start = text.find("<c", start + 2)
    return links


SELECTED_LABEL = "selected"  # a BEV map's label of the selected object no c-tag names


def tagged_boxes(links: Sequence[TagLink], boxes: Sequence[Box3D]) -> tuple[NamedBox, ...]:
    """The boxes of ``boxes`` that ``links`` name, once each in the order first named, labelled with
    their tags' object numbers ("c1"; "c1/c3" when two tags name one box): what the BEV maps mark."""
    labels: dict[str, list[str]] = {}  # box token -> its tags' labels
    for link in links:
        if link.box_token is not None:
            label = f"c{link.tag.index}"
            tags = labels.setdefault(link.box_token, [])
            if label not in tags:
                tags.append(label)
    by_token = {b.token: b for b in boxes}
    return tuple(
        NamedBox("/".join(tags), by_token[token]) for token, tags in labels.items() if token in by_token
    )


def with_selected(named: Sequence[NamedBox], selected: Box3D | None) -> tuple[NamedBox, ...]:
    """``named`` and the ``selected`` box too (as SELECTED_LABEL), unless a c-tag names it already."""
    if selected is None or any(n.box.token == selected.token for n in named):
        return tuple(named)
    return (*named, NamedBox(SELECTED_LABEL, selected))


def draw_tags(
    images: dict[str, np.ndarray], sample: Sample, links: list[TagLink], highlight: str | None
) -> dict[str, np.ndarray]:
    """Markers for the tags on their cameras (display size); the highlighted box's tags in yellow."""
    out = dict(images)
    for link in links:
        image = out.get(link.tag.camera)
        view = sample.cameras.get(link.tag.camera)
        if image is None or view is None:
            continue
        image = np.ascontiguousarray(image).copy()
        sx, sy = image.shape[1] / view.width, image.shape[0] / view.height
        center = (round(link.tag.x * sx), round(link.tag.y * sy))
        lit = highlight is not None and link.box_token == highlight
        color = (255, 230, 0) if lit else (255, 255, 255)
        radius = max(6, image.shape[0] // 30)
        cv2.circle(image, center, radius + 2, (0, 0, 0), 3 if lit else 2, cv2.LINE_AA)
        cv2.circle(image, center, radius, color, 3 if lit else 2, cv2.LINE_AA)
        label = f"c{link.tag.index}"
        org = (center[0] + radius + 3, center[1] - radius)
        cv2.putText(image, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(image, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.5, color, 1, cv2.LINE_AA)
        out[link.tag.camera] = image
    return out


# ---------------------------------------------------------------------------------------------
# A click on a camera frustum's image, as a pixel


def frustum_plane_depth(fov: float, aspect: float, scale: float) -> float:
    """Depth (camera +z, metres) of the image viser draws on a frustum: the client sizes the frustum to
    a fixed volume (``y = tan(fov/2)``, ``x = y·aspect``, ``z = 1``, all divided by ``cbrt(x·y·z/3)``,
    times ``scale``) and puts the image at its far end."""
    y = math.tan(fov / 2.0)
    x = y * aspect
    return scale / (x * y / 3.0) ** (1.0 / 3.0)


def frustum_click_pixel(
    camera: CameraView, fov: float, scale: float, ray_origin_ego: np.ndarray, ray_direction_ego: np.ndarray
) -> tuple[float, float] | None:
    """The pixel (dataset image size) where a click ray meets the frustum image of ``camera``, or None
    when the ray misses it. The image spans the frustum's far rectangle, i.e. the camera's field of view
    (viser assumes a centred principal point), so the hit maps linearly to pixels."""
    T_cam_from_ego = invert_transform(np.asarray(camera.T_ego_from_cam, dtype=np.float64))
    origin_cam = T_cam_from_ego[:3, :3] @ np.asarray(ray_origin_ego, dtype=np.float64) + T_cam_from_ego[:3, 3]
    direction_cam = T_cam_from_ego[:3, :3] @ np.asarray(ray_direction_ego, dtype=np.float64)
    aspect = camera.width / camera.height
    depth = frustum_plane_depth(fov, aspect, scale)
    if abs(direction_cam[2]) < 1e-12:
        return None
    t = (depth - origin_cam[2]) / direction_cam[2]
    if t < 0:
        return None
    hit = origin_cam + t * direction_cam  # (3,) on the image plane
    half_h = depth * math.tan(fov / 2.0)
    half_w = half_h * aspect
    u = (hit[0] / (2 * half_w) + 0.5) * camera.width
    v = (hit[1] / (2 * half_h) + 0.5) * camera.height
    if not (0.0 <= u <= camera.width and 0.0 <= v <= camera.height):
        return None
    return float(u), float(v)


def pick_box(boxes: Sequence[Box3D], ray_origin: np.ndarray, ray_dir: np.ndarray) -> int | None:
    """Index of the nearest box the ray (ego frame) hits, or None. A ray starting inside a box hits it."""
    if not boxes:
        return None
    origin = np.asarray(ray_origin, dtype=np.float64)
    direction = np.asarray(ray_dir, dtype=np.float64)
    norm = np.linalg.norm(direction)
    if norm < 1e-12:
        return None
    direction = direction / norm
    centers = np.stack([b.center_ego for b in boxes]).astype(np.float64)  # (N, 3)
    half = np.stack([b.size_lwh for b in boxes]).astype(np.float64) / 2  # (N, 3)
    yaws = np.array([b.yaw_ego for b in boxes])  # (N,)
    c, s = np.cos(yaws), np.sin(yaws)
    # The ray in each box's frame (rotate by −yaw about z around the centre): slab test on an AABB.
    rel = origin - centers  # (N, 3)
    o_box = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], axis=1)
    d_box = np.stack([c * direction[0] + s * direction[1], -s * direction[0] + c * direction[1]], axis=1)
    d_box = np.concatenate([d_box, np.full((len(boxes), 1), direction[2])], axis=1)  # (N, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d_box
        t1, t2 = (-half - o_box) * inv, (half - o_box) * inv  # (N, 3)
    # A ray parallel to a slab hits it only when its origin lies between the slab's planes.
    parallel = np.abs(d_box) < 1e-12
    inside_slab = np.abs(o_box) <= half
    t_lo = np.where(parallel, np.where(inside_slab, -np.inf, np.inf), np.minimum(t1, t2))
    t_hi = np.where(parallel, np.where(inside_slab, np.inf, -np.inf), np.maximum(t1, t2))
    t_enter, t_exit = t_lo.max(axis=1), t_hi.min(axis=1)  # (N,)
    hit = (t_enter <= t_exit) & (t_exit >= 0)
    if not hit.any():
        return None
    t_hit = np.where(hit, np.maximum(t_enter, 0.0), np.inf)
    return int(np.argmin(t_hit))


def pixel_ray_ego(camera: CameraView, u: float, v: float) -> tuple[np.ndarray, np.ndarray]:
    """The ray (origin, unit direction) in the ego frame through pixel (u, v) of ``camera``."""
    direction_cam = np.linalg.solve(np.asarray(camera.K, dtype=np.float64), np.array([u, v, 1.0]))
    R = np.asarray(camera.T_ego_from_cam, dtype=np.float64)[:3, :3]
    direction = R @ direction_cam
    return np.asarray(camera.T_ego_from_cam, dtype=np.float64)[:3, 3].copy(), direction / np.linalg.norm(
        direction
    )


def draw_highlight(images: dict[str, np.ndarray], sample: Sample, box: Box3D) -> dict[str, np.ndarray]:
    """The selected box's wireframe in yellow, thick, over the other overlays of every camera."""
    out = dict(images)
    for name, image in images.items():
        view = sample.cameras.get(name)
        if view is None:
            continue
        segments_px, _ = box_segments_px([box], view, (image.shape[1], image.shape[0]))
        if not len(segments_px):
            continue
        limit = 8 * max(image.shape[:2])
        pts = np.round(np.clip(segments_px, -limit, limit)).astype(np.int32)  # (S, 2, 2)
        drawn = np.ascontiguousarray(image).copy()
        cv2.polylines(drawn, list(pts), False, (255, 230, 0), 3, cv2.LINE_AA)
        out[name] = drawn
    return out
