"""Cross-check against nuscenes-devkit 1.2.0, run in its own venv (scripts/setup_devkit.sh).

The devkit opens a split written by ``NuScenesBuilder`` (so it accepts our tables), projects every box
into every camera with ``get_sample_data`` + ``view_points``, and computes ``box_velocity``; this
project's reader, ``box_corners`` and ``project_points`` must agree. ``compare_with_devkit`` takes any
dataroot + version, so the same check runs on the generated demo split.
"""

from __future__ import annotations

import json
import math
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from model.data.geometry import box_corners, make_transform, project_points, rot_z, transform_points
from model.data.nuscenes import NuScenes, NuScenesBuilder
from model.data.rig import LIDAR_MOUNT_EGO, make_rig
from model.data.sample import CAMERA_NAMES

pytestmark = pytest.mark.devkit

ROOT = Path(__file__).resolve().parents[1]
DEVKIT_PYTHON = ROOT / ".venv-devkit" / "bin" / "python"
CHECK_SCRIPT = ROOT / "scripts" / "devkit_check.py"
MIN_DEPTH_M = 0.1  # the devkit's in-front margin (box_in_image), also used by devkit_check.py
VERSION = "v1.0-devkit"


@dataclass(frozen=True)
class DevkitComparison:
    boxes_compared: int  # (sample, camera, box) triples with all corners in front
    max_pixel_error: float
    boxes_per_camera: dict[str, int]
    velocities_compared: int
    mismatches: list[str]  # human-readable disagreements; empty when all agree


def run_devkit(dataroot: Path, version: str, *flags: str) -> dict:
    if not DEVKIT_PYTHON.is_file():
        pytest.fail(f"{DEVKIT_PYTHON} is missing: run scripts/setup_devkit.sh to create the devkit venv")
    done = subprocess.run(
        [str(DEVKIT_PYTHON), str(CHECK_SCRIPT), str(dataroot), version, *flags],
        capture_output=True,
        text=True,
        timeout=600,
    )
    if done.returncode != 0:
        pytest.fail(f"devkit_check.py failed (rc {done.returncode}):\n{done.stderr[-4000:]}")
    return json.loads(done.stdout)


def compare_with_devkit(dataroot: Path, version: str, pixel_tolerance: float = 1.0) -> DevkitComparison:
    """Project every box of every sample into every camera both ways and compare; compare velocities."""
    devkit_uv = run_devkit(dataroot, version)
    devkit_velocity = run_devkit(dataroot, version, "--velocities")
    nusc = NuScenes(dataroot, version)
    mismatches: list[str] = []
    if set(devkit_uv) != {s.token for s in nusc.iter_samples()}:
        mismatches.append("the devkit and this reader see different sets of samples")
    compared, max_error, velocities = 0, 0.0, 0
    per_camera = {name: 0 for name in CAMERA_NAMES}
    for sample_token, by_camera in devkit_uv.items():
        sample = nusc.sample(sample_token)
        R_ego_from_global = sample.T_global_from_ego[:3, :3].T
        for box in sample.boxes:
            v_global = devkit_velocity[box.token]
            if v_global is None:
                if not np.all(np.isnan(box.velocity_ego)):
                    mismatches.append(f"{box.token}: devkit has no velocity, we have {box.velocity_ego}")
            else:
                expected = (R_ego_from_global @ np.asarray(v_global))[:2]
                if not np.allclose(box.velocity_ego, expected, atol=1e-6):
                    mismatches.append(f"{box.token}: velocity {box.velocity_ego} vs devkit {expected}")
            velocities += 1
        for name in CAMERA_NAMES:
            cam = sample.cameras[name]
            theirs = by_camera[name]
            for box in sample.boxes:
                corners_ego = box_corners(box.center_ego, box.size_lwh, box.yaw_ego)  # (8, 3)
                proj = project_points(
                    corners_ego, cam.K, cam.T_ego_from_cam, cam.width, cam.height, MIN_DEPTH_M
                )
                ours_in_front = bool(proj.in_front.all())
                if ours_in_front != (box.token in theirs):
                    # A corner within float noise of the margin may fall on either side.
                    if abs(float(proj.depth.min()) - MIN_DEPTH_M) > 1e-6:
                        mismatches.append(
                            f"{sample_token} {name} {box.token}: in front for us {ours_in_front}, devkit "
                            f"{box.token in theirs}"
                        )
                    continue
                if not ours_in_front:
                    continue
                error = float(np.abs(proj.uv - np.asarray(theirs[box.token])).max())
                max_error = max(max_error, error)
                if error > pixel_tolerance:
                    mismatches.append(f"{sample_token} {name} {box.token}: corners differ by {error:.3f} px")
                compared += 1
                per_camera[name] += 1
    return DevkitComparison(compared, max_error, per_camera, velocities, mismatches)


def write_ring_split(dataroot: Path) -> Path:
    """One scene, three samples 0.5 s apart, boxes on two rings around the ego so every camera sees
    several, some half behind a camera; the ego turns and climbs a little so no frame is trivial."""
    rig = make_rig(0.25)
    builder = NuScenesBuilder(VERSION, "devkit")
    log = builder.add_log("boston-seaport")
    builder.add_map([log])
    scene = builder.add_scene("scene-0100", "ring of boxes", log)
    calib = {name: builder.add_calibration(name, cam.T_ego_from_cam, cam.K) for name, cam in rig.items()}
    lidar_calib = builder.add_calibration("LIDAR_TOP", make_transform(np.eye(3), LIDAR_MOUNT_EGO), None)
    categories = ("vehicle.car", "vehicle.truck", "human.pedestrian.adult", "movable_object.barrier")
    sizes = ((4.5, 1.9, 1.6), (9.0, 2.6, 3.2), (0.7, 0.6, 1.8), (0.5, 2.0, 1.0))
    for k in range(3):
        t = 0.5 * k
        T_global_from_ego = make_transform(rot_z(1.1 + 0.05 * t), (600.0 + 4.0 * t, 1600.0 - 3.0 * t, 0.4))
        files = {
            name: (f"samples/{name}/{k}.jpg", calib[name], cam.width, cam.height) for name, cam in rig.items()
        }
        files["LIDAR_TOP"] = (f"samples/LIDAR_TOP/{k}.pcd.bin", lidar_calib, 0, 0)
        sample = builder.add_sample(scene, 5_000_000 + 500_000 * k, T_global_from_ego, files)
        i = 0
        for radius in (3.0, 9.0, 25.0):
            for angle_deg in range(0, 360, 30):
                a = math.radians(angle_deg + 7 * radius)
                center_ego = np.array([radius * math.cos(a) + 0.3 * t, radius * math.sin(a), 0.9])
                center_global = transform_points(T_global_from_ego, center_ego[None])[0]
                yaw_global = 0.4 * i - 1.0 + 0.1 * t
                builder.add_annotation(
                    sample, f"obj{i}", categories[i % 4], center_global, sizes[i % 4], yaw_global,
                    ("vehicle.moving",) if i % 4 < 2 else (), 1 + i % 4, 5 * i,
                )  # fmt: skip
                i += 1
    return builder.write(dataroot)


def test_projection_and_velocity_agree_with_devkit(tmp_path: Path) -> None:
    write_ring_split(tmp_path)
    result = compare_with_devkit(tmp_path, VERSION)
    assert result.mismatches == []
    assert result.max_pixel_error < 1e-4  # the same math (2.6e-8 px seen); a slip is pixels off
    assert all(n >= 6 for n in result.boxes_per_camera.values()), result.boxes_per_camera
    assert result.velocities_compared == 3 * 36


def test_per_sensor_ego_poses_agree_with_devkit(tmp_path: Path) -> None:
    """Real nuScenes gives each sensor its own ego pose; the reader must fold the difference in."""
    table_dir = write_ring_split(tmp_path)
    poses = json.loads((table_dir / "ego_pose.json").read_text())
    for i, pose in enumerate(poses):
        if i % 7 == 6:
            continue  # LIDAR_TOP, the sample's reference frame, keeps its pose
        q_yaw = np.array([math.cos(0.004 * (i % 7)), 0.0, 0.0, math.sin(0.004 * (i % 7))])
        w0, z0 = pose["rotation"][0], pose["rotation"][3]
        # Compose two rotations about z: (w0 + z0 k)(w1 + z1 k) = (w0 w1 - z0 z1) + (w0 z1 + z0 w1) k.
        pose["rotation"] = [w0 * q_yaw[0] - z0 * q_yaw[3], 0.0, 0.0, w0 * q_yaw[3] + z0 * q_yaw[0]]
        pose["translation"] = [pose["translation"][0] + 0.05 * (i % 7), pose["translation"][1] - 0.03, 0.4]
    (table_dir / "ego_pose.json").write_text(json.dumps(poses, indent=0))
    result = compare_with_devkit(tmp_path, VERSION)
    assert result.mismatches == []
    assert result.max_pixel_error < 1e-4
    assert result.boxes_compared > 50


def test_generated_world_opens_in_devkit_and_projects_alike(tmp_path: Path) -> None:
    """The demo-world generator's output, not just the builder: the devkit opens it and agrees."""
    from model.data.world.__main__ import main as world_main

    argv = ["--out", str(tmp_path), "--split", "demo", "--scenes", "1", "--seconds", "2", "--scale", "0.2"]
    assert world_main([*argv, "--workers", "1", "--seed", "3", "--quiet"]) == 0
    result = compare_with_devkit(tmp_path, "v1.0-demo")
    assert result.mismatches == []
    assert result.max_pixel_error < 1.0
    assert sum(result.boxes_per_camera.values()) > 20, result.boxes_per_camera
