"""The 3D scene of the viewer: ground, ego car, boxes, camera frustums, LIDAR and the BEV heatmap in viser.

The scene frame *is* the ego frame of the shown sample (x forward, y left, z up), so switching samples
moves the world around a fixed car. Nodes are created once and updated in place when the sample
changes; all boxes of a sample are one batched mesh (one node, not one per box).

A generated world is drawn too (``app.world3d``): its static layout as three meshes in the global
frame under one parent node, re-posed from ``T_ego_from_global`` on every key frame and uploaded once
per scene, and its objects as one batched mesh per class, with the boxes as wireframes around them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import trimesh
import viser

from app.chat import escape_markdown
from app.heatmap import TURBO
from app.overlays import box_color
from app.probes import GeneratedWorld, ProbeError, frustum_click_pixel, pick_box
from app.world3d import class_key, class_mesh, world_glbs
from model.data.geometry import (
    BOX_EDGES,
    EGO_CENTER_X,
    EGO_SIZE_LWH,
    BevGrid,
    box_corners,
    invert_transform,
    matrix_to_quat,
    yaw_to_quat,
)
from model.data.sample import Box3D, CameraView, Sample

# Viser's image plane: pixel (u, v) of a W x H image drawn with (render_width, render_height) sits at
# local ((u / W − 1/2)·render_width, (v / H − 1/2)·render_height, 0): columns along +x, rows along +y,
# like OpenCV (client: a THREE.PlaneGeometry with a flipY texture, rotated by π about x).
# For a BEV texture, row 0 (far front) must point to ego +x and column 0 (far left) to ego +y:
# local +y -> ego −x, local +x -> ego −y, local +z -> ego −z (a proper rotation, det = +1).
_R_EGO_FROM_BEV_IMAGE = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

MAX_LIDAR_POINTS = 60_000  # a nuScenes sweep has ~35k; more only slows the browser
HEATMAP_HEIGHT_M = 0.03  # just above the ground grid, so the texture never z-fights with it


@dataclass(frozen=True)
class ShownWorld:
    """The generated world of the shown sample: its scene's layer GLBs and where the scene frame is."""

    scene_name: str
    layer_glbs: Mapping[str, bytes]  # layer name -> GLB, global frame
    T_ego_from_global: np.ndarray  # (4, 4)


@dataclass(frozen=True)
class ImagePose:
    """Where a viser scene image goes: orientation, centre and rendered size (metres)."""

    wxyz: np.ndarray  # (4,)
    position: np.ndarray  # (3,)
    render_width: float
    render_height: float


def heatmap_pose(grid: BevGrid, height: float = HEATMAP_HEIGHT_M) -> ImagePose:
    """Pose of a flat BEV texture covering ``grid``'s extent with row 0 toward +x and col 0 toward +y."""
    center = np.array([sum(grid.x_range) / 2, sum(grid.y_range) / 2, height])
    return ImagePose(
        wxyz=matrix_to_quat(_R_EGO_FROM_BEV_IMAGE),
        position=center,
        render_width=grid.y_range[1] - grid.y_range[0],  # image columns run along ego y
        render_height=grid.x_range[1] - grid.x_range[0],  # image rows run along ego x
    )


def top_down_camera(
    grid: BevGrid, vertical_fov: float, aspect: float
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Camera (position, look_at) straight above the ego (the scene's origin), high enough that the whole
    grid fits the narrower of the view's two angles, with ego forward pointing up on the screen."""
    half_extent = max(abs(v) for v in (*grid.x_range, *grid.y_range))
    half_angle = math.atan(math.tan(vertical_fov / 2) * min(1.0, aspect))
    height = half_extent / math.tan(half_angle)
    # A hair behind the ego: looking exactly along -z leaves "up on the screen" undefined, and this tilt
    # makes it ego +x.
    return (-1e-3 * height, 0.0, height), (0.0, 0.0, 0.0)


def describe_box(box: Box3D) -> str:
    """Markdown for the info panel: class, category, attributes, distance, speed, size (all escaped)."""
    cls = box.detection_class or "other"
    speed = box.speed
    speed_text = "unknown" if not math.isfinite(speed) else f"{speed:.1f} m/s"
    attributes = ", ".join(box.attributes) if box.attributes else "none"
    l, w, h = (float(v) for v in box.size_lwh)
    lines = [
        f"**{escape_markdown(cls)}** ({escape_markdown(box.category)})",
        f"- attributes: {escape_markdown(attributes)}",
        f"- distance: {box.distance:.1f} m",
        f"- speed: {escape_markdown(speed_text)}",
        f"- size l×w×h: {l:.1f} × {w:.1f} × {h:.1f} m",
    ]
    if box.visibility:
        lines.append(f"- visibility: {escape_markdown(box.visibility)}")
    if box.num_lidar_pts:
        lines.append(f"- LIDAR points: {box.num_lidar_pts}")
    return "\n".join(lines)


BoxClickCallback = Callable[[Box3D, "viser.ClientHandle | None"], None]
# (camera name, pixel at the dataset's image size or None when the click missed the image)
FrustumClickCallback = Callable[[str, "tuple[float, float] | None"], None]
FRUSTUM_SCALE = 1.2
HIGHLIGHT_RGB = (255, 230, 0)


class SceneView:
    """The viewer's 3D scene for one viser server (shared scene) or one client (a tab's own scene).

    Create it once; call ``show_sample`` to switch samples and ``set_heatmap`` after an answer. Every
    node keeps its handle; updates mutate the handles inside one atomic message group.
    """

    def __init__(
        self,
        target: viser.ViserServer | viser.ClientHandle,
        grid: BevGrid,
        *,
        on_box_click: BoxClickCallback | None = None,
        on_frustum_click: FrustumClickCallback | None = None,
        frustum_image_width: int = 320,
        root: str = "/bevlm",
        world: GeneratedWorld | None = None,
    ) -> None:
        self._target = target
        self._scene = target.scene
        self._grid = grid
        self._root = root.rstrip("/")
        self._on_box_click = on_box_click
        self._on_frustum_click = on_frustum_click
        self._cameras: dict[str, CameraView] = {}  # the shown sample's, for frustum-click pixels
        self._frustum_image_width = frustum_image_width
        self._boxes: tuple[Box3D, ...] = ()
        self._has_heatmap = False
        self._has_lidar = False
        self._show_boxes = self._show_heatmap = self._show_lidar = self._show_cameras = True
        self._generated = world  # None: a recorded dataroot, boxes only
        self._world_scene: str | None = None  # the scene whose layers the world nodes hold
        self._has_world = False  # the shown sample's world is drawn (it matched its rebuild)
        # Off until asked for (the Display folder's World): four tabs of it in one software-rendered
        # browser did not finish loading in the suite, so its layers are uploaded only when first shown.
        self._show_world = False
        self._last_world: ShownWorld | None = None  # the shown sample's world, drawn or not
        # Per class mesh: the shown boxes it draws, in its instance order (a click's instance index).
        self._object_boxes: dict[str, tuple[Box3D, ...]] = {}

        scene = self._scene
        scene.set_up_direction("+z")
        extent = max(grid.x_range[1] - grid.x_range[0], grid.y_range[1] - grid.y_range[0])
        self.ground = scene.add_grid(
            f"{self._root}/ground",
            width=extent,
            height=extent,
            plane="xy",
            cell_size=grid.cell_x,
            section_size=10 * grid.cell_x,
            position=(sum(grid.x_range) / 2, sum(grid.y_range) / 2, 0.0),
        )
        ego_vertices, ego_faces = _ego_mesh()
        self.ego = scene.add_mesh_simple(
            f"{self._root}/ego", ego_vertices, ego_faces, color=(60, 60, 70), flat_shading=True
        )
        cube = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
        # Created with one placeholder instance and hidden: a node must exist before it is updated.
        self.boxes = scene.add_batched_meshes_simple(
            f"{self._root}/boxes",
            vertices=cube.vertices,
            faces=cube.faces,
            batched_wxyzs=np.array([[1.0, 0.0, 0.0, 0.0]]),
            batched_positions=np.zeros((1, 3)),
            batched_scales=np.ones((1, 3)),
            batched_colors=np.array([[200, 200, 200]], dtype=np.uint8),
            opacity=0.55,
            flat_shading=True,
            side="double",
            lod="off",  # instance index = box index only without LOD copies; 12 triangles need no LOD
            visible=False,
        )
        self.boxes.on_click(self._handle_box_click)
        # The generated world's static layers hang under this node, which carries T_ego_from_global.
        self.world = scene.add_frame(f"{self._root}/world", show_axes=False, visible=False)
        self.world_layers: dict[str, viser.GlbHandle] = {}  # created with the first scene shown
        self.objects: dict[str, viser.BatchedGlbHandle] = {}  # class key -> mesh, created when first seen
        # One line per box from the top centre to the front edge: the heading at a glance.
        self.headings = scene.add_line_segments(
            f"{self._root}/headings", np.zeros((1, 2, 3)), (255, 255, 255), thickness=0.08, visible=False
        )
        pose = heatmap_pose(grid)
        self.heatmap = scene.add_image(
            f"{self._root}/heatmap",
            np.zeros((2, 2, 4), dtype=np.uint8),
            render_width=pose.render_width,
            render_height=pose.render_height,
            format="png",  # PNG keeps the alpha channel; JPEG would drop it
            wxyz=pose.wxyz,
            position=pose.position,
            cast_shadow=False,
            receive_shadow=False,
            visible=False,
        )
        self.lidar = scene.add_point_cloud(
            f"{self._root}/lidar", np.zeros((1, 3)), (0, 0, 0), point_size=0.06, visible=False
        )
        self.frustums: dict[str, viser.CameraFrustumHandle] = {}
        # The selected box's wireframe (its 12 edges), drawn over the translucent boxes.
        self.highlight = scene.add_line_segments(
            f"{self._root}/highlight", np.zeros((1, 2, 3)), HIGHLIGHT_RGB, thickness=4.0, visible=False
        )
        # A closed-loop replay, in the frame of the ego at the scenario's start: every path as line
        # segments of its own colour (one node) and the impact points as large round markers.
        self.replay_paths = scene.add_line_segments(
            f"{self._root}/replay/paths", np.zeros((1, 2, 3)), (0, 0, 0), thickness=0.25, visible=False
        )
        self.replay_boxes = scene.add_line_segments(
            f"{self._root}/replay/poses", np.zeros((1, 2, 3)), (0, 0, 0), thickness=3.0,
            thickness_units="screen", visible=False,
        )  # fmt: skip
        self.replay_impacts = scene.add_point_cloud(
            f"{self._root}/replay/impacts", np.zeros((1, 3)), (0, 0, 0), point_size=1.2,
            point_shape="circle", visible=False,
        )  # fmt: skip

    # -- state -----------------------------------------------------------------------------

    @property
    def shown_boxes(self) -> tuple[Box3D, ...]:
        """The boxes of the current sample, in the batched mesh's instance order."""
        return self._boxes

    # -- updates ---------------------------------------------------------------------------

    def show_sample(
        self,
        sample: Sample,
        images: Mapping[str, np.ndarray] | None = None,
        heatmap_rgba: np.ndarray | None = None,
    ) -> None:
        """Show ``sample``: boxes, camera frustums with ``images`` (loaded from disk when None; may carry
        overlays), its LIDAR sweep when it has one, and the heatmap (hidden when None)."""
        lidar_ego = sample.load_lidar_ego()
        shown_world = self._world_of(sample)  # outside the message group: a first visit builds the scene
        with self._target.atomic():
            self._set_world(shown_world)
            self._set_boxes(sample.boxes)
            self._set_objects(sample.boxes)
            self._set_cameras(sample, images)
            self._set_lidar(lidar_ego)
            self.set_heatmap(heatmap_rgba)

    def set_highlight(self, box: Box3D | None) -> None:
        """Outline ``box`` (the selected object) in yellow, or hide the outline."""
        if box is None:
            self.highlight.visible = False
            return
        corners = box_corners(box.center_ego, box.size_lwh, box.yaw_ego)  # (8, 3)
        self.highlight.points = corners[np.array(BOX_EDGES)].astype(np.float32)  # (12, 2, 3)
        self.highlight.visible = True

    def set_replay(
        self,
        paths_start_ego: Sequence[tuple[np.ndarray, tuple[int, int, int]]],
        impacts_start_ego: Sequence[tuple[np.ndarray, tuple[int, int, int]]],
    ) -> None:
        """Draw each (N, 3) path of a replay in its colour and each (3,) impact point as a marker (in
        the start-ego frame); empty sequences hide them."""
        segments = [
            (np.stack([points[:-1], points[1:]], axis=1), rgb)
            for points, rgb in paths_start_ego
            if len(points) > 1
        ]
        with self._target.atomic():
            if segments:
                self.replay_paths.points = np.concatenate([seg for seg, _ in segments]).astype(np.float32)
                self.replay_paths.colors = np.concatenate(
                    [np.broadcast_to(np.array(rgb, np.uint8), seg.shape) for seg, rgb in segments]
                )
            self.replay_paths.visible = bool(segments)
            if impacts_start_ego:
                self.replay_impacts.points = np.stack([p for p, _ in impacts_start_ego]).astype(np.float32)
                self.replay_impacts.colors = np.array([rgb for _, rgb in impacts_start_ego], np.uint8)
            self.replay_impacts.visible = bool(impacts_start_ego)

    def set_replay_boxes(
        self, boxes: Sequence[tuple[np.ndarray, tuple[float, float, float], float, tuple[int, int, int]]]
    ) -> None:
        """Wireframes of (centre (3,), size_lwh, yaw, rgb) boxes in the start-ego frame: where each ego
        and the hazard are at the replay time; empty hides them."""
        if boxes:
            edges = [box_corners(center, size, yaw)[np.array(BOX_EDGES)] for center, size, yaw, _ in boxes]
            self.replay_boxes.points = np.concatenate(edges).astype(np.float32)  # (12 B, 2, 3)
            self.replay_boxes.colors = np.concatenate(
                [
                    np.broadcast_to(np.array(rgb, np.uint8), e.shape)
                    for e, (*_, rgb) in zip(edges, boxes, strict=True)
                ]
            )
        self.replay_boxes.visible = bool(boxes)

    def set_heatmap(self, heatmap_rgba: np.ndarray | None) -> None:
        """Put an (h, w, 4) uint8 RGBA BEV texture (``heatmap.bev_to_rgba``) on the ground, or hide it."""
        if heatmap_rgba is None:
            self._has_heatmap = False
        else:
            rgba = np.asarray(heatmap_rgba)
            if rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.dtype != np.uint8:
                raise ValueError(f"heatmap texture must be (h, w, 4) uint8, got {rgba.dtype} {rgba.shape}")
            self.heatmap.image = rgba
            self._has_heatmap = True
        self.heatmap.visible = self._has_heatmap and self._show_heatmap

    @property
    def has_world(self) -> bool:
        """The shown sample's generated world is drawn (hidden or not)."""
        return self._has_world

    def set_world_visible(self, visible: bool) -> None:
        """Show or hide the generated world (layout and class meshes); boxes are wireframes while it shows."""
        self._show_world = visible
        with self._target.atomic():
            self._set_world(self._last_world)
            self._set_objects(self._boxes)

    def set_boxes_visible(self, visible: bool) -> None:
        self._show_boxes = visible
        self.boxes.visible = self.headings.visible = visible and bool(self._boxes)

    def set_heatmap_visible(self, visible: bool) -> None:
        self._show_heatmap = visible
        self.heatmap.visible = visible and self._has_heatmap

    def set_lidar_visible(self, visible: bool) -> None:
        self._show_lidar = visible
        self.lidar.visible = visible and self._has_lidar

    def set_cameras_visible(self, visible: bool) -> None:
        self._show_cameras = visible
        for frustum in self.frustums.values():
            frustum.visible = visible

    def look_from_above(self) -> None:
        """Put every viewing camera of this scene straight above the ego, framing the whole BEV grid."""
        clients = (
            [self._target]
            if isinstance(self._target, viser.ClientHandle)
            else list(self._target.get_clients().values())
        )
        for client in clients:
            camera = client.camera
            position, look_at = top_down_camera(self._grid, camera.fov, camera.aspect)
            with client.atomic():
                camera.up_direction = (0.0, 0.0, 1.0)
                camera.position = position
                camera.look_at = look_at  # after position, which moves look_at along with it

    def _world_of(self, sample: Sample) -> ShownWorld | None:
        """The generated world of ``sample``; None for a recorded dataroot or a scene that does not match
        its rebuild (then only the boxes are drawn, as for a recorded one)."""
        if self._generated is None:
            return None
        try:
            scene = self._generated.scene(sample)
        except ProbeError:
            return None
        return ShownWorld(
            sample.scene_name, world_glbs(scene.network.layout), invert_transform(sample.T_global_from_ego)
        )

    def _set_world(self, shown: ShownWorld | None) -> None:
        self._has_world = shown is not None
        self._last_world = shown
        if shown is not None and self._show_world:
            if shown.scene_name != self._world_scene:  # a new scene: its layers' one upload
                for name, glb in shown.layer_glbs.items():
                    layer = self.world_layers.get(name)
                    if layer is None:
                        self.world_layers[name] = self._scene.add_glb(
                            f"{self._root}/world/{name}", glb, cast_shadow=False, receive_shadow=False
                        )
                    else:
                        layer.glb_data = glb
                for name, layer in self.world_layers.items():
                    layer.visible = name in shown.layer_glbs
                self._world_scene = shown.scene_name
            T = shown.T_ego_from_global
            self.world.wxyz = matrix_to_quat(T[:3, :3])
            self.world.position = T[:3, 3]
        self._apply_world_visibility()

    def _set_objects(self, boxes: Sequence[Box3D]) -> None:
        """Each box as its class's mesh, one batched node per class (the generated world only)."""
        by_class: dict[str, list[Box3D]] = {}
        if self._has_world and self._show_world:
            for box in boxes:
                by_class.setdefault(class_key(box), []).append(box)
        self._object_boxes = {key: tuple(chosen) for key, chosen in by_class.items()}
        for key, chosen in self._object_boxes.items():
            positions = np.stack([b.center_ego for b in chosen]).astype(np.float32)  # (n, 3)
            wxyzs = np.stack([yaw_to_quat(b.yaw_ego) for b in chosen]).astype(np.float32)  # (n, 4)
            scales = np.stack([b.size_lwh for b in chosen]).astype(np.float32)  # the unit mesh -> the box
            node = self.objects.get(key)
            if node is None:
                node = self._scene.add_batched_meshes_trimesh(
                    f"{self._root}/objects/{key}",
                    class_mesh(key).to_trimesh(),
                    batched_wxyzs=wxyzs,
                    batched_positions=positions,
                    batched_scales=scales,
                    lod="off",  # instance index = position in _object_boxes only without LOD copies
                    cast_shadow=False,
                    receive_shadow=False,
                )
                node.on_click(lambda event, key=key: self._handle_object_click(key, event))
                self.objects[key] = node
            else:
                node.batched_positions, node.batched_wxyzs, node.batched_scales = positions, wxyzs, scales
        self._apply_world_visibility()

    def _apply_world_visibility(self) -> None:
        shown = self._show_world and self._has_world
        self.world.visible = shown
        for key, node in self.objects.items():
            node.visible = shown and key in self._object_boxes
        # Around the class meshes the boxes are outlines; without them, translucent solids as before.
        self.boxes.wireframe = shown

    def _set_boxes(self, boxes: Sequence[Box3D]) -> None:
        self._boxes = tuple(boxes)
        if self._boxes:
            centers = np.stack([b.center_ego for b in self._boxes]).astype(np.float32)  # (N, 3)
            sizes = np.stack([b.size_lwh for b in self._boxes]).astype(np.float32)  # (N, 3) = viser (x, y, z)
            yaws = np.array([b.yaw_ego for b in self._boxes])  # (N,)
            self.boxes.batched_positions = centers
            self.boxes.batched_wxyzs = np.stack([yaw_to_quat(y) for y in yaws]).astype(np.float32)
            self.boxes.batched_scales = sizes
            self.boxes.batched_colors = np.array([box_color(b) for b in self._boxes], dtype=np.uint8)
            top = centers.copy()
            top[:, 2] += sizes[:, 2] / 2 + 0.02
            front = top.copy()
            front[:, 0] += np.cos(yaws) * sizes[:, 0] / 2
            front[:, 1] += np.sin(yaws) * sizes[:, 0] / 2
            self.headings.points = np.stack([top, front], axis=1)  # (N, 2, 3)
        self.boxes.visible = self.headings.visible = self._show_boxes and bool(self._boxes)

    def _set_cameras(self, sample: Sample, images: Mapping[str, np.ndarray] | None) -> None:
        self._cameras = dict(sample.cameras)
        for name, frustum in self.frustums.items():
            if name not in sample.cameras:
                frustum.visible = False
        for camera in sample.camera_list():
            image = images.get(camera.name) if images is not None else camera.load_image()
            thumb = None if image is None else self._thumbnail(image)
            fov, aspect = _vertical_fov(camera), camera.width / camera.height
            wxyz = matrix_to_quat(camera.T_ego_from_cam[:3, :3])
            position = camera.T_ego_from_cam[:3, 3]
            frustum = self.frustums.get(camera.name)
            if frustum is None:
                self.frustums[camera.name] = self._scene.add_camera_frustum(
                    f"{self._root}/cameras/{camera.name}",
                    fov=fov,
                    aspect=aspect,
                    scale=FRUSTUM_SCALE,
                    image=thumb,
                    format="jpeg",
                    jpeg_quality=80,
                    wxyz=wxyz,
                    position=position,
                    visible=self._show_cameras,
                )
                self.frustums[camera.name].on_click(
                    lambda event, name=camera.name: self._handle_frustum_click(name, event)
                )
            else:
                frustum.fov, frustum.aspect = fov, aspect
                frustum.wxyz, frustum.position = wxyz, position
                frustum.image = thumb
                frustum.visible = self._show_cameras

    def _thumbnail(self, image: np.ndarray) -> np.ndarray:
        """Downscale for the frustum: the browser shows it a few hundred pixels wide at most."""
        h, w = image.shape[:2]
        if w <= self._frustum_image_width:
            return image
        new_h = max(1, round(h * self._frustum_image_width / w))
        return cv2.resize(image, (self._frustum_image_width, new_h), interpolation=cv2.INTER_AREA)

    def _set_lidar(self, lidar_ego: np.ndarray | None) -> None:
        self._has_lidar = lidar_ego is not None and len(lidar_ego) > 0
        if lidar_ego is not None and len(lidar_ego):
            points = lidar_ego[:, :3]
            if len(points) > MAX_LIDAR_POINTS:
                # A fixed stride keeps the subsample the same on every redraw of a sample.
                points = points[:: math.ceil(len(points) / MAX_LIDAR_POINTS)]
            heights = np.clip((points[:, 2] + 2.0) / 6.0, 0.0, 1.0)  # colour by height, -2..4 m
            self.lidar.points = points.astype(np.float32)
            self.lidar.colors = TURBO.lut_rgb[np.round(heights * 255).astype(np.intp)]
        self.lidar.visible = self._show_lidar and self._has_lidar

    # -- picking ---------------------------------------------------------------------------

    def _handle_box_click(self, event: viser.SceneNodePointerEvent) -> None:
        box = self.box_of_click(event.instance_index, event.ray_origin, event.ray_direction)
        if box is not None and self._on_box_click is not None:
            self._on_box_click(box, event.client)

    def _handle_object_click(self, key: str, event: viser.SceneNodePointerEvent) -> None:
        drawn = self._object_boxes.get(key, ())  # one read: a sample switch swaps the dict
        index = event.instance_index
        if index is not None and 0 <= index < len(drawn):
            box: Box3D | None = drawn[index]
        else:
            box = self.box_of_click(None, event.ray_origin, event.ray_direction)
        if box is not None and self._on_box_click is not None:
            self._on_box_click(box, event.client)

    def _handle_frustum_click(self, name: str, event: viser.SceneNodePointerEvent) -> None:
        if self._on_frustum_click is not None:
            self._on_frustum_click(name, self.frustum_pixel(name, event.ray_origin, event.ray_direction))

    def frustum_pixel(
        self, name: str, ray_origin: Sequence[float], ray_direction: Sequence[float]
    ) -> tuple[float, float] | None:
        """Where a click ray meets camera ``name``'s frustum image, in its pixels at dataset size."""
        camera = self._cameras.get(name)
        if camera is None:
            return None
        fov = _vertical_fov(camera)
        return frustum_click_pixel(
            camera, fov, FRUSTUM_SCALE, np.asarray(ray_origin), np.asarray(ray_direction)
        )

    def box_of_click(
        self, instance_index: int | None, ray_origin: Sequence[float], ray_direction: Sequence[float]
    ) -> Box3D | None:
        """The clicked box: the batched mesh's instance index when the client sends one, else a ray test."""
        boxes = self._boxes  # one read: a sample switch on another thread swaps the tuple
        if instance_index is not None and 0 <= instance_index < len(boxes):
            return boxes[instance_index]
        index = pick_box(boxes, np.asarray(ray_origin), np.asarray(ray_direction))
        return None if index is None else boxes[index]


def _vertical_fov(camera: CameraView) -> float:
    """Vertical field of view (radians), which viser's frustum takes."""
    fy = float(camera.K[1, 1])
    return 2.0 * math.atan2(camera.height / 2.0, fy)


def _ego_mesh() -> tuple[np.ndarray, np.ndarray]:
    """A simple car: body and cabin boxes, in the ego frame (origin at the rear axle on the ground)."""
    length, width = EGO_SIZE_LWH[:2]
    body_x = EGO_CENTER_X  # the ego origin is the rear axle; the body is the collision footprint
    at = trimesh.transformations.translation_matrix
    body = trimesh.creation.box(extents=(length, width, 0.9), transform=at((body_x, 0, 0.75)))
    cabin_extents = (2.2, width - 0.15, 0.5)
    cabin = trimesh.creation.box(extents=cabin_extents, transform=at((body_x - 0.3, 0, 1.45)))
    car = trimesh.util.concatenate([body, cabin])
    return np.asarray(car.vertices, dtype=np.float32), np.asarray(car.faces, dtype=np.uint32)
