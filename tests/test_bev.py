"""The BEV side of BEVLM: inputs, backbone, BEVFormer encoder, image tokens, detection head."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from model.bev.backbone import BackboneConfig, ImageBackbone
from model.bev.detection import (
    OCCUPANCY_CHANNELS,
    DetectionConfig,
    DetectionHead,
    DetectionOutput,
    build_targets,
    decode,
    detection_loss,
)
from model.bev.encoder import (
    BevEncoder,
    BevEncoderConfig,
    SpatialCrossAttention,
    align_prev_bev,
    queries_to_bev,
)
from model.bev.image_tokens import ImageTokenConfig, ImageTokenizer
from model.bev.inputs import IMAGENET_MEAN, IMAGENET_STD, CameraBatch, ego_motion, samples_to_batch
from model.data.geometry import BevGrid, make_transform, project_points, rot_z
from model.data.rig import make_rig
from model.data.sample import CAMERA_NAMES, DETECTION_CLASSES, Box3D, CameraView, DataError, Sample

TINY_BACKBONE = BackboneConfig(
    stem_channels=8, stage_channels=(8, 16, 16, 32), fpn_stages=(2, 3), fpn_channels=32, norm_groups=4
)
TINY = BevEncoderConfig(
    grid=BevGrid(rows=12, cols=12),
    embed_dim=32,
    num_layers=2,
    num_heads=2,
    sca_points_per_anchor=1,
    tsa_points=2,
    ffn_dim=64,
    dropout=0.0,
    image_hw=(48, 80),
    backbone=TINY_BACKBONE,
)


def write_sample(
    tmp_path: Path,
    token: str,
    images: dict[str, np.ndarray],
    scale: float,
    T_global_from_ego: np.ndarray | None = None,
) -> Sample:
    """A Sample on ``make_rig(scale)`` whose camera images (H, W, 3) uint8 RGB are written as PNG."""
    rig = make_rig(scale)
    cameras = {}
    for name in reversed(CAMERA_NAMES):  # dict order deliberately not CAMERA_NAMES order
        path = tmp_path / f"{token}_{name}.png"
        cv2.imwrite(str(path), images[name][:, :, ::-1])
        cam = rig[name]
        cameras[name] = CameraView(name, path, cam.K, cam.T_ego_from_cam, cam.width, cam.height)
    return Sample(
        token=token,
        timestamp=0,
        scene_token="scene-0",
        scene_name="scene-0",
        cameras=cameras,
        T_global_from_ego=np.eye(4) if T_global_from_ego is None else T_global_from_ego,
        boxes=(),
    )


def rig_batch(image_hw: tuple[int, int], batch_size: int = 1, seed: int = 0) -> CameraBatch:
    """Random images on the rig's calibration scaled to ``image_hw``; sample i's rig is yawed by 10°·i."""
    rig = make_rig(0.1)
    h, w = image_hw
    Ks, Ts = [], []
    for i in range(batch_size):
        yaw = make_transform(rot_z(math.radians(10 * i)), (0, 0, 0))
        for name in CAMERA_NAMES:
            Ks.append(np.diag([w / rig[name].width, h / rig[name].height, 1.0]) @ rig[name].K)
            Ts.append(yaw @ rig[name].T_ego_from_cam)
    g = torch.Generator().manual_seed(seed)
    return CameraBatch(
        images=torch.randn(batch_size, 6, 3, h, w, generator=g),
        K=torch.tensor(np.stack(Ks), dtype=torch.float32).view(batch_size, 6, 3, 3),
        T_ego_from_cam=torch.tensor(np.stack(Ts), dtype=torch.float32).view(batch_size, 6, 4, 4),
    )


# ---------------------------------------------------------------------------------------------
# Inputs


def test_samples_to_batch_orders_cameras_normalises_and_scales_K(tmp_path: Path) -> None:
    scale, out_hw = 0.1, (48, 80)  # 160x90 -> 80x48: the aspect ratio changes, so K scales unevenly
    rig = make_rig(scale)
    colours = {
        name: np.array([30 * i, 250 - 30 * i, 60 + 20 * i], np.uint8) for i, name in enumerate(CAMERA_NAMES)
    }
    images = {
        name: np.broadcast_to(c, (rig[name].height, rig[name].width, 3)).copy() for name, c in colours.items()
    }
    batch = samples_to_batch([write_sample(tmp_path, "s0", images, scale)], out_hw)

    assert batch.images.shape == (1, 6, 3, 48, 80) and batch.images.dtype == torch.float32
    mean, std = torch.tensor(IMAGENET_MEAN).view(3, 1, 1), torch.tensor(IMAGENET_STD).view(3, 1, 1)
    for i, name in enumerate(CAMERA_NAMES):
        rgb = (batch.images[0, i] * std + mean) * 255  # (3, H, W)
        assert torch.allclose(rgb.mean((1, 2)), torch.tensor(colours[name], dtype=torch.float32), atol=0.5)
        assert torch.allclose(batch.T_ego_from_cam[0, i], torch.tensor(rig[name].T_ego_from_cam).float())

    # A point projects to the same relative image position before and after resizing.
    point = np.array([[12.0, 3.0, 0.5]])
    full = project_points(point, rig["CAM_FRONT"].K, rig["CAM_FRONT"].T_ego_from_cam, 160, 90)
    small = project_points(point, batch.K[0, 0].double().numpy(), rig["CAM_FRONT"].T_ego_from_cam, 80, 48)
    np.testing.assert_allclose(small.uv / [80, 48], full.uv / [160, 90], atol=1e-6)


def test_samples_to_batch_errors_name_the_record(tmp_path: Path) -> None:
    rig = make_rig(0.1)
    images = {name: np.zeros((rig[name].height, rig[name].width, 3), np.uint8) for name in CAMERA_NAMES}
    sample = write_sample(tmp_path, "s1", images, 0.1)
    partial = dataclasses.replace(
        sample, cameras={k: v for k, v in sample.cameras.items() if k != "CAM_BACK"}
    )
    with pytest.raises(DataError, match="s1.*CAM_BACK"):
        samples_to_batch([partial], (45, 80))
    sample.cameras["CAM_FRONT"].image_path.unlink()
    with pytest.raises(DataError, match="s1_CAM_FRONT.png"):
        samples_to_batch([sample], (45, 80))


def test_ego_motion_maps_current_points_into_previous_frame(tmp_path: Path) -> None:
    rig = make_rig(0.1)
    images = {name: np.zeros((rig[name].height, rig[name].width, 3), np.uint8) for name in CAMERA_NAMES}
    T_prev = make_transform(rot_z(0.3), (1000.0, 2000.0, 0.0))
    # The ego drove 5 m forward and turned 0.2 rad left.
    T_cur = T_prev @ make_transform(rot_z(0.2), (5.0, 0.0, 0.0))
    prev = write_sample(tmp_path, "prev", images, 0.1, T_prev)
    cur = write_sample(tmp_path, "cur", images, 0.1, T_cur)
    T = ego_motion(prev, cur)  # (4, 4)
    assert T.shape == (4, 4)
    # The current ego origin is 5 m ahead of the previous one.
    np.testing.assert_allclose(T[:3, 3].numpy(), [5.0, 0.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(T[:2, :2].numpy(), rot_z(0.2)[:2, :2], atol=1e-6)


# ---------------------------------------------------------------------------------------------
# Backbone and image tokens


def test_backbone_levels_and_strides() -> None:
    config = BackboneConfig(
        stem_channels=8, stage_channels=(8, 16, 16, 32), fpn_stages=(1, 2, 3), fpn_channels=16,
        fpn_extra_levels=1, norm_groups=4,
    )  # fmt: skip
    assert config.level_strides == (8, 16, 32, 64)
    outs = ImageBackbone(config)(torch.randn(2, 3, 64, 96))
    assert [tuple(o.shape) for o in outs] == [(2, 16, 8, 12), (2, 16, 4, 6), (2, 16, 2, 3), (2, 16, 1, 2)]
    odd = ImageBackbone(config)(torch.randn(1, 3, 50, 70))  # sizes that do not divide by 64
    assert [tuple(o.shape[-2:]) for o in odd] == [(7, 9), (4, 5), (2, 3), (1, 2)]
    # UniAD's layout at its 928x1600 input gives the paper's four maps, 15x25 the coarsest (I_UniAD).
    paper = ImageBackbone(config)(torch.randn(1, 3, 928, 1600))
    assert [tuple(o.shape[-2:]) for o in paper] == [(116, 200), (58, 100), (29, 50), (15, 25)]


def test_image_tokens_take_the_coarsest_level_camera_major() -> None:
    torch.manual_seed(0)
    fine, coarse = torch.randn(2, 6, 32, 4, 6), torch.randn(2, 6, 32, 2, 3)  # (B, 6, C, h, w)
    tokenizer = ImageTokenizer(ImageTokenConfig(channels=32))
    tokens = tokenizer([fine, coarse])
    assert tokens.shape == (2, 6 * 2 * 3, 32)
    assert tokenizer.token_grid([fine, coarse]) == (6, 2, 3)
    cam, row, col = 4, 1, 2
    expected = coarse[1, cam, :, row, col] + tokenizer.camera_embed[cam]
    assert torch.allclose(tokens[1, cam * 6 + row * 3 + col], expected)


# ---------------------------------------------------------------------------------------------
# Encoder


def _blob_scene(
    tmp_path: Path, grid: BevGrid, cell: tuple[int, int], z: float
) -> tuple[CameraBatch, np.ndarray]:
    """All cameras black but CAM_FRONT_LEFT, which has a white disc where ego point (cell centre, z)
    projects. Written at 320x180 and resized to 160x96, so K scaling is on the path. Returns the batch
    and the ego point."""
    scale = 0.2
    rig = make_rig(scale)
    x, y = grid.cell_to_ego(*cell)
    point_ego = np.array([[float(x), float(y), z]])
    images = {name: np.zeros((rig[name].height, rig[name].width, 3), np.uint8) for name in CAMERA_NAMES}
    for name in CAMERA_NAMES:
        cam = rig[name]
        proj = project_points(point_ego, cam.K, cam.T_ego_from_cam, cam.width, cam.height)
        assert bool(proj.in_image[0]) == (name == "CAM_FRONT_LEFT"), name  # the scene is as intended
    proj = project_points(point_ego, rig["CAM_FRONT_LEFT"].K, rig["CAM_FRONT_LEFT"].T_ego_from_cam, 320, 180)
    u, v = (int(round(c)) for c in proj.uv[0])
    cv2.circle(images["CAM_FRONT_LEFT"], (u, v), 6, (255, 255, 255), thickness=-1)
    batch = samples_to_batch([write_sample(tmp_path, "blob", images, scale)], (96, 160))
    return batch, point_ego[0]


def _brightness(batch: CameraBatch) -> torch.Tensor:
    """(B, 6, 1, H, W) in [0, 1] from the normalised images: 0 where black, 1 where white."""
    mean, std = (
        torch.tensor(IMAGENET_MEAN).view(1, 1, 3, 1, 1),
        torch.tensor(IMAGENET_STD).view(1, 1, 3, 1, 1),
    )
    return (batch.images * std + mean).mean(2, keepdim=True)


def test_bev_orientation_reference_points_land_on_the_blob(tmp_path: Path) -> None:
    """The pillar anchor at the object's height lands on the blob only for the cells around the object."""
    grid = BevGrid(rows=32, cols=32)  # 3.2 m cells, anchors at z = -4, -2, 0, 2
    config = dataclasses.replace(TINY, grid=grid, num_z_anchors=4)
    cell = (12, 9)  # ego (11.2, 20.8): front left, off the diagonal so a transpose shows
    # 5.5 m below the cameras, a cell along the ray moves the point ~6 px in the 160x90 image: depth is
    # resolved to about a cell, where a point at camera height would light the whole ray.
    batch, _ = _blob_scene(tmp_path, grid, cell, z=-4.0)
    ref_cam, visible = BevEncoder(config).camera_reference_points(batch)  # (1, 6, Q, 4, 2), (1, 6, Q, 4)
    assert ref_cam.shape == (1, 6, grid.num_cells, 4, 2)

    # Read the real images at the reference points, as the cross-attention does with zero offsets.
    bright = _brightness(batch)[0]  # (6, 1, H, W)
    grid_xy = (2 * ref_cam[0, :, :, 0] - 1)[:, :, None, :]  # (6, Q, 1, 2): the z = -4 anchor
    sampled = torch.nn.functional.grid_sample(bright, grid_xy, align_corners=False)[:, 0, :, 0]  # (6, Q)
    on_blob = (sampled > 0.5) & visible[0, :, :, 0]  # (6, Q)

    front_left = CAMERA_NAMES.index("CAM_FRONT_LEFT")
    lit_cams = {CAMERA_NAMES[i] for i in range(6) if on_blob[i].any()}
    assert lit_cams == {"CAM_FRONT_LEFT"}
    lit = on_blob[front_left].view(grid.rows, grid.cols).nonzero().tolist()
    assert list(cell) in lit
    assert all(abs(r - cell[0]) <= 1 and abs(c - cell[1]) <= 1 for r, c in lit), lit


def test_bev_orientation_through_spatial_cross_attention(tmp_path: Path) -> None:
    """The real SCA module (``_plain_sca``) fed the raw brightness as features lights the object's cell
    and only cells on the camera ray through it; mirrored cells stay dark."""
    grid = BevGrid(rows=32, cols=32)
    config = dataclasses.replace(TINY, grid=grid)
    cell = (12, 9)
    batch, point_ego = _blob_scene(tmp_path, grid, cell, z=-4.0)
    ref_cam, visible = BevEncoder(config).camera_reference_points(batch)

    c = 4
    sca = _plain_sca(c, anchors=4)
    with torch.no_grad():
        features = [_brightness(batch).expand(-1, -1, c, -1, -1)]  # (1, 6, 4, H, W)
        query = torch.zeros(1, grid.num_cells, c)
        out = sca(query, torch.zeros(grid.num_cells, c), features, ref_cam, visible)  # (1, Q, 4)
    bev = queries_to_bev(out, grid)[0, 0]  # (rows, cols)

    # One of four anchors hits the blob, and only the front-left camera sees this cell.
    assert bev[cell] > 0.2
    cam_xy = make_rig(0.2)["CAM_FRONT_LEFT"].T_ego_from_cam[:2, 3]
    ray = math.atan2(point_ego[1] - cam_xy[1], point_ego[0] - cam_xy[0])
    for r, col in (bev > 0.05).nonzero().tolist():
        x, y = grid.cell_to_ego(r, col)
        bearing = math.atan2(float(y) - cam_xy[1], float(x) - cam_xy[0])
        assert abs(bearing - ray) < 0.06, (r, col)  # on the ray from the camera through the object
    assert bev[cell[0], grid.cols - 1 - cell[1]] < 1e-3  # mirrored left/right: front right
    assert bev[grid.rows - 1 - cell[0], cell[1]] < 1e-3  # mirrored front/back: back left


def _plain_sca(c: int, anchors: int) -> SpatialCrossAttention:
    """One head, one level, one point per anchor, zero offsets, uniform weights, identity projections:
    the output is the mean over anchors of the features read at the reference points."""
    sca = SpatialCrossAttention(
        c, num_heads=1, num_levels=1, num_anchors=anchors, points_per_anchor=1, dropout=0.0
    )
    with torch.no_grad():
        for linear in (sca.sampling_offsets, sca.attention_weights):
            linear.weight.zero_()
            linear.bias.zero_()
        for linear in (sca.value_proj, sca.output_proj):
            linear.weight.copy_(torch.eye(c))
            linear.bias.zero_()
    return sca


def test_spatial_cross_attention_averages_over_seeing_cameras() -> None:
    sca = _plain_sca(2, anchors=1)
    features = torch.arange(1.0, 7.0).view(1, 6, 1, 1, 1).expand(1, 6, 2, 4, 4)  # camera i holds i + 1
    ref_cam = torch.full((1, 6, 3, 1, 2), 0.5)  # (B, 6, Q, D, 2)
    visible = torch.zeros(1, 6, 3, 1, dtype=torch.bool)
    visible[0, 0, 0] = visible[0, 1, 0] = True  # query 0: cameras 0 and 1
    visible[0, 2, 1] = True  # query 1: camera 2; query 2: no camera
    with torch.no_grad():
        out = sca(torch.zeros(1, 3, 2), torch.zeros(3, 2), [features], ref_cam, visible)  # (1, 3, 2)
    torch.testing.assert_close(out[0, :, 0], torch.tensor([1.5, 3.0, 0.0]))


def test_spatial_cross_attention_keeps_batch_samples_apart() -> None:
    torch.manual_seed(0)
    sca = SpatialCrossAttention(8, num_heads=2, num_levels=2, num_anchors=4, points_per_anchor=2, dropout=0.0)
    with torch.no_grad():
        for p in sca.parameters():
            p.normal_(0.0, 0.3)  # every path active, offsets and weights depend on the query
    encoder = BevEncoder(TINY)
    batch = rig_batch(TINY.image_hw, batch_size=2)  # the two rigs see different cells
    ref_cam, visible = encoder.camera_reference_points(batch)
    q = TINY.grid.num_cells
    query, pos = torch.randn(2, q, 8), torch.randn(q, 8)
    features = [torch.randn(2, 6, 8, 6, 10), torch.randn(2, 6, 8, 3, 5)]
    with torch.no_grad():
        both = sca(query, pos, features, ref_cam, visible)
        for i in range(2):
            one = sca(
                query[i : i + 1],
                pos,
                [f[i : i + 1] for f in features],
                ref_cam[i : i + 1],
                visible[i : i + 1],
            )
            torch.testing.assert_close(both[i : i + 1], one)


def test_align_prev_bev_undoes_ego_motion() -> None:
    grid = BevGrid(rows=16, cols=16)  # 6.4 m cells
    # A linear field: each previous cell holds its own previous-ego (x, y); bilinear reads it exactly.
    prev_xy = torch.from_numpy(grid.cell_centers_ego()).float().permute(2, 0, 1)[None]  # (1, 2, rows, cols)
    T_prev_from_cur = torch.from_numpy(make_transform(rot_z(0.5), (7.0, -3.0, 0.0))).float()
    aligned = align_prev_bev(prev_xy, T_prev_from_cur, grid)[0]  # (2, rows, cols)
    cur_xy = grid.cell_centers_ego().reshape(-1, 2)  # (Q, 2)
    expected = cur_xy @ T_prev_from_cur[:2, :2].numpy().T.astype(np.float64) + T_prev_from_cur[:2, 3].numpy()
    half = grid.cell_x / 2
    inside = (np.abs(expected) < 51.2 - half).all(-1)  # away from the zero-padded edge
    got = aligned.reshape(2, -1).T.numpy()
    assert inside.sum() > 100
    np.testing.assert_allclose(got[inside], expected[inside], atol=1e-3)

    # One hot cell: 2 cells of forward motion moves it 2 rows back; a 90° left turn puts "ahead" on the right.
    one_hot = torch.zeros(1, 1, 16, 16)
    one_hot[0, 0, 4, 7] = 1.0  # ego (22.4, 3.2) in the previous frame
    fwd = align_prev_bev(
        one_hot, torch.from_numpy(make_transform(np.eye(3), (2 * grid.cell_x, 0, 0))).float(), grid
    )
    assert fwd[0, 0].argmax().item() == 6 * 16 + 7
    turn = align_prev_bev(
        one_hot, torch.from_numpy(make_transform(rot_z(math.pi / 2), (0, 0, 0))).float(), grid
    )
    row, col = grid.ego_to_index(3.2, -22.4)  # (x, y) -> (y, -x)
    assert turn[0, 0].argmax().item() == int(row) * 16 + int(col)
    assert turn[0, 0].max().item() == pytest.approx(1.0, abs=1e-5)


def test_encoder_shapes_batching_and_history() -> None:
    torch.manual_seed(0)
    encoder = BevEncoder(TINY).eval()
    batch = rig_batch(TINY.image_hw, batch_size=2)
    with torch.no_grad():
        out = encoder.encode(batch)
        assert out.bev.shape == (2, 32, 12, 12)
        assert [tuple(f.shape) for f in out.image_features] == [(2, 6, 32, 3, 5), (2, 6, 32, 2, 3)]
        # Each sample alone gives the same BEV: the per-camera rebatching does not mix samples.
        for i in range(2):
            single = CameraBatch(batch.images[i : i + 1], batch.K[i : i + 1], batch.T_ego_from_cam[i : i + 1])
            assert torch.allclose(encoder(single), out.bev[i : i + 1], atol=1e-5)
        T = torch.eye(4).expand(2, 4, 4)
        with_history = encoder(batch, prev_bev=out.bev, T_prev_ego_from_cur_ego=T)
        assert with_history.shape == out.bev.shape and not torch.allclose(with_history, out.bev)
    with pytest.raises(ValueError, match="T_prev_ego_from_cur_ego"):
        encoder(batch, prev_bev=out.bev)
    with pytest.raises(ValueError, match="prev_bev must be"):
        encoder(batch, prev_bev=out.bev[:, :, :6], T_prev_ego_from_cur_ego=T)


def test_gradients_reach_every_parameter() -> None:
    torch.manual_seed(0)
    encoder = BevEncoder(TINY).train()
    head = DetectionHead(DetectionConfig(grid=TINY.grid, in_channels=32, head_channels=16))
    tokenizer = ImageTokenizer(ImageTokenConfig(channels=32))
    batch = rig_batch(TINY.image_hw)
    prev = torch.randn(1, 32, 12, 12)
    T = torch.from_numpy(make_transform(rot_z(0.1), (3.0, 0.5, 0.0))).float()
    targets = build_targets([(_box("car", (10.0, -5.0, 0.8), 0.3, (3.0, -1.0)),)], head.config)
    params = [p for m in (encoder, head, tokenizer) for p in m.parameters()]
    optimizer = torch.optim.SGD(params, lr=1e-2)
    # Two steps: the zero-initialised offset and weight layers (BEVFormer's init) pass no gradient to
    # the positional embedding until they have moved once.
    for _ in range(2):
        optimizer.zero_grad()
        out = encoder.encode(batch, prev, T)
        loss = head.loss(head(out.bev), targets).total + tokenizer(out.image_features).square().mean()
        loss.backward()
        optimizer.step()
    for module in (encoder, head, tokenizer):
        for name, p in module.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
            assert p.grad.abs().sum() > 0, name


def test_seeded_construction_and_forward_are_deterministic() -> None:
    config = dataclasses.replace(TINY, dropout=0.1)
    batch = rig_batch(config.image_hw)
    results = []
    for _ in range(2):
        torch.manual_seed(123)
        encoder = BevEncoder(config).train()  # dropout on: the seed must cover it too
        results.append((encoder.state_dict(), encoder(batch)))
    (sd_a, bev_a), (sd_b, bev_b) = results
    assert all(torch.equal(sd_a[k], sd_b[k]) for k in sd_a)
    assert torch.equal(bev_a, bev_b)


# ---------------------------------------------------------------------------------------------
# Detection


def _box(cls: str, center: tuple[float, float, float], yaw: float, velocity: tuple[float, float]) -> Box3D:
    category = {
        "car": "vehicle.car", "pedestrian": "human.pedestrian.adult", "truck": "vehicle.truck",
        "traffic_cone": "movable_object.trafficcone", "animal": "animal", "bus": "vehicle.bus.rigid",
    }[cls]  # fmt: skip
    size = {
        "car": (4.5, 1.9, 1.6),
        "pedestrian": (0.7, 0.6, 1.8),
        "truck": (8.0, 2.6, 3.2),
        "bus": (11.5, 2.55, 3.2),
    }.get(cls, (0.4, 0.4, 1))
    return Box3D(
        token=f"{cls}-{center}", center_ego=np.array(center), size_lwh=np.array(size), yaw_ego=yaw,
        category=category, attributes=(), velocity_ego=np.array(velocity), instance_token=cls,
    )  # fmt: skip


def test_detection_targets_decode_round_trip() -> None:
    config = DetectionConfig()  # 50x50 over ±51.2 m
    boxes = (
        _box("car", (10.3, -5.1, 0.8), 0.3, (3.0, -1.0)),
        _box("pedestrian", (-20.0, 15.2, 0.9), -2.0, (math.nan, math.nan)),
        _box("truck", (30.7, 29.9, 1.6), 3.0, (0.0, 8.5)),
        _box("traffic_cone", (-45.0, -40.0, 0.5), 0.0, (0.0, 0.0)),
        _box("car", (60.0, 0.0, 0.8), 0.0, (0.0, 0.0)),  # outside the grid: no target
        _box("animal", (5.0, 5.0, 0.5), 0.0, (0.0, 0.0)),  # not a detection class: no target
    )
    targets = build_targets([boxes, ()], config)
    assert targets.heatmap.shape == (2, 10, 50, 50) and targets.regression.shape == (2, 10, 50, 50)
    assert int(targets.center_mask[0].sum()) == 4 and int(targets.center_mask[1].sum()) == 0
    assert int(targets.velocity_mask[0].sum()) == 3  # the pedestrian's velocity is unknown
    assert targets.heatmap[0, DETECTION_CLASSES.index("car")].max() == 1.0

    perfect = DetectionOutput(
        heatmap=torch.logit(targets.heatmap.clamp(1e-4, 1 - 1e-4)), regression=targets.regression
    )
    decoded = decode(perfect, config)
    assert len(decoded) == 2 and decoded[1] == []
    assert sorted(d.detection_class for d in decoded[0]) == ["car", "pedestrian", "traffic_cone", "truck"]
    for gt in boxes[:4]:
        (match,) = [d for d in decoded[0] if d.detection_class == gt.detection_class]
        np.testing.assert_allclose(match.center_ego, gt.center_ego, atol=1e-4)  # well within a cell
        np.testing.assert_allclose(match.size_lwh, gt.size_lwh, rtol=1e-5)
        assert math.isclose(math.remainder(match.yaw - gt.yaw_ego, 2 * math.pi), 0.0, abs_tol=1e-5)
        if np.isfinite(gt.velocity_ego).all():
            np.testing.assert_allclose(match.velocity, gt.velocity_ego, atol=1e-5)
        assert match.score > 0.99

    losses = detection_loss(perfect, targets, config)
    assert losses.regression.item() == 0.0
    blank = DetectionOutput(torch.zeros_like(targets.heatmap), torch.zeros_like(targets.regression))
    worse = detection_loss(blank, targets, config)
    assert losses.heatmap < worse.heatmap and worse.regression > 0
    assert torch.isclose(worse.total, worse.heatmap + worse.regression)


def test_occupancy_branch_paints_footprints_and_is_optional() -> None:
    grid = BevGrid(rows=50, cols=50)  # 2.048 m cells
    plain = DetectionHead(DetectionConfig(grid=grid, in_channels=8, head_channels=8))
    assert plain.occupancy is None and plain(torch.zeros(1, 8, 50, 50)).occupancy is None
    assert not any(k.startswith("occupancy") for k in plain.state_dict())  # old checkpoints load as before

    config = DetectionConfig(grid=grid, in_channels=8, head_channels=8, occupancy_weight=1.0)
    bus = _box("bus", (10.0, 0.0, 1.5), 0.0, (5.0, 0.0))  # 11.5 x 2.55 m, moving
    cone = _box("traffic_cone", (-20.0, 8.0, 0.3), 0.0, (0.0, 0.0))  # smaller than a cell
    targets = build_targets([(bus, cone)], config)
    occ = targets.occupancy[0]  # (11, 50, 50)
    assert occ.shape == (len(OCCUPANCY_CHANNELS), 50, 50)
    bus_cells = occ[DETECTION_CLASSES.index("bus")]
    rows, cols = torch.nonzero(bus_cells, as_tuple=True)
    xs, ys = grid.cell_to_ego(rows.numpy(), cols.numpy())
    # Cell centres every 2.048 m: 6 along the bus, 2 across it (at y = ±1.02, inside its half width).
    assert len(rows) == 12 and np.all(np.abs(xs - 10.0) <= 5.75) and np.all(np.abs(ys) <= 1.275)
    assert int(occ[DETECTION_CLASSES.index("traffic_cone")].sum()) == 1  # its centre cell
    assert torch.equal(occ[-1], bus_cells)  # only the bus moves

    head = DetectionHead(config)
    pred = head(torch.zeros(1, 8, 50, 50))
    assert pred.occupancy is not None and pred.occupancy.shape == (1, 11, 50, 50)
    blank = detection_loss(pred, targets, config)
    perfect = DetectionOutput(pred.heatmap, pred.regression, (targets.occupancy * 2 - 1) * 20.0)
    better = detection_loss(perfect, targets, config)
    assert blank.occupancy is not None and better.occupancy is not None
    assert better.occupancy < 1e-6 < blank.occupancy
    assert torch.isclose(blank.total, blank.heatmap + blank.regression + blank.occupancy)


def test_decode_suppresses_neighbours_and_thresholds() -> None:
    config = DetectionConfig(grid=BevGrid(rows=8, cols=8), score_threshold=0.3)
    heatmap = torch.full((1, 10, 8, 8), -10.0)
    heatmap[0, 0, 3, 3], heatmap[0, 0, 3, 4] = 3.0, 2.0  # neighbours: only the peak survives
    heatmap[0, 8, 6, 1] = -0.5  # p = 0.38: kept
    heatmap[0, 1, 0, 7] = -1.5  # p = 0.18: below threshold
    boxes = decode(DetectionOutput(heatmap, torch.zeros(1, 10, 8, 8)), config)[0]
    assert [(b.detection_class, round(b.score, 2)) for b in boxes] == [("car", 0.95), ("pedestrian", 0.38)]
    x, y = config.grid.cell_to_ego(3, 3)
    np.testing.assert_allclose(boxes[0].center_ego, [x, y, 0.0])
    np.testing.assert_allclose(boxes[0].size_lwh, [1.0, 1.0, 1.0])  # exp(0)
