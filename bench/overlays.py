"""Time the camera overlays against nuscenes-devkit's ``render_sample_data``; prints JSON.

    .venv/bin/python bench/overlays.py [--repeats 20] [--devkit-repeats 3] [--json-out PATH]

One synthetic sample: six 800x450 JPEG images on disk and 40 boxes around the ego. Ours: decode the six
images and draw the box wireframes (the like-for-like figure), plus the heatmap projection and the
mosaic. The devkit: the same boxes and images written as a minimal nuScenes dataroot, rendered by
``NuScenes.render_sample_data`` for each camera into a figure of the image's size and rasterised
(``canvas.draw``), run inside ``.venv-devkit`` (scripts/setup_devkit.sh) because the devkit pins
numpy<2. Without that venv the devkit figures are null. Times are medians in milliseconds per sample
(all six cameras).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEVKIT_PYTHON = REPO / ".venv-devkit" / "bin" / "python"
NUM_BOXES = 40
CATEGORIES = (
    "vehicle.car",
    "vehicle.car",
    "vehicle.truck",
    "human.pedestrian.adult",
    "movable_object.barrier",
    "vehicle.bus.rigid",
    "movable_object.trafficcone",
    "vehicle.bicycle",
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20, help="timed runs of our overlays")
    parser.add_argument("--devkit-repeats", type=int, default=3, help="timed runs of the devkit (slow)")
    parser.add_argument("--json-out", type=Path, help="also write the JSON object to this file")
    parser.add_argument("--devkit-worker", type=Path, help=argparse.SUPPRESS)  # internal: dataroot
    args = parser.parse_args()
    if args.devkit_worker is not None:
        _devkit_worker(args.devkit_worker, args.devkit_repeats)
        return

    with tempfile.TemporaryDirectory(prefix="bench_overlays_") as tmp:
        dataroot = Path(tmp)
        sample = _write_scene(dataroot)
        result = {
            "images": "6 x 800x450 JPEG",
            "boxes": len(sample.boxes),
            "repeats": args.repeats,
            **_time_ours(sample, args.repeats),
        }
        devkit = _time_devkit(dataroot, args.devkit_repeats)
        result["devkit"] = devkit
        ratio = None
        if devkit is not None:
            ratio = round(devkit["render_sample_data_ms"] / result["ours"]["decode_and_boxes_ms"], 1)
        result["speedup_vs_devkit"] = ratio
    print(json.dumps(result, indent=2))
    if args.json_out is not None:
        args.json_out.write_text(json.dumps(result))


# ---------------------------------------------------------------------------------------------
# The synthetic sample


def _write_scene(dataroot: Path):
    """Six JPEGs under ``dataroot/samples`` and the matching ``Sample``; nuScenes tables for the devkit."""
    import cv2
    import numpy as np

    from model.data.rig import make_rig
    from model.data.sample import Box3D, CameraView, Sample

    rng = np.random.default_rng(0)
    rig = make_rig(0.5)  # 800 x 450
    cameras = {}
    for name, cam in rig.items():
        rel = Path("samples") / name / f"bench_{name}.jpg"
        (dataroot / rel).parent.mkdir(parents=True, exist_ok=True)
        # Texture (gradient + noise) so that JPEG decoding costs what it costs on real frames.
        yy, xx = np.mgrid[0 : cam.height, 0 : cam.width]
        base = np.stack([xx * 255 // cam.width, yy * 255 // cam.height, (xx + yy) % 256], axis=-1)
        noise = rng.integers(0, 40, (cam.height, cam.width, 3))
        image = np.clip(base + noise, 0, 255).astype(np.uint8)
        cv2.imwrite(str(dataroot / rel), image, [cv2.IMWRITE_JPEG_QUALITY, 90])
        path = dataroot / rel
        cameras[name] = CameraView(name, path, cam.K, cam.T_ego_from_cam, cam.width, cam.height, f"sd-{name}")
    boxes = []
    while len(boxes) < NUM_BOXES:
        x, y = rng.uniform(-45.0, 45.0, 2)
        if abs(x) < 6 and abs(y) < 4:
            continue  # not on the ego
        k = len(boxes)
        category = CATEGORIES[k % len(CATEGORIES)]
        size = np.array([4.5, 1.9, 1.6]) if category.startswith("vehicle") else np.array([0.8, 0.7, 1.7])
        boxes.append(
            Box3D(
                f"ann{k}",
                np.array([x, y, size[2] / 2]),
                size,
                float(rng.uniform(-math.pi, math.pi)),
                category,
                (),
                np.zeros(2),
                f"inst{k}",
            )
        )
    sample = Sample("bench_sample", 0, "bench_scene", "bench", cameras, np.eye(4), tuple(boxes))
    _write_nuscenes_tables(dataroot, sample)
    return sample


def _write_nuscenes_tables(dataroot: Path, sample) -> None:
    """The smallest dataroot ``NuScenes('v1.0-bench', dataroot)`` loads: ego pose at the origin, so the
    global frame is the ego frame and the devkit sees exactly our boxes."""
    from model.data.geometry import matrix_to_quat, yaw_to_quat

    version = dataroot / "v1.0-bench"
    version.mkdir()
    (dataroot / "maps").mkdir()
    (dataroot / "maps" / "bench.png").write_bytes(_one_pixel_png())
    categories = sorted({b.category for b in sample.boxes})
    tables: dict[str, list[dict]] = {
        "category": [{"token": f"cat-{c}", "name": c, "description": ""} for c in categories],
        "attribute": [],
        "visibility": [{"token": "4", "level": "v80-100", "description": ""}],
        "instance": [],
        "sensor": [],
        "calibrated_sensor": [],
        "ego_pose": [
            {"token": "pose", "timestamp": 0, "translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0, 0, 0]}
        ],
        "log": [{"token": "log", "logfile": "", "vehicle": "", "date_captured": "", "location": "bench"}],
        "scene": [
            {
                "token": sample.scene_token,
                "log_token": "log",
                "nbr_samples": 1,
                "name": "bench",
                "description": "",
                "first_sample_token": sample.token,
                "last_sample_token": sample.token,
            }
        ],
        "sample": [
            {"token": sample.token, "timestamp": 0, "prev": "", "next": "", "scene_token": sample.scene_token}
        ],
        "sample_data": [],
        "sample_annotation": [],
        "map": [
            {
                "token": "map",
                "log_tokens": ["log"],
                "category": "semantic_prior",
                "filename": "maps/bench.png",
            }
        ],
    }
    for name, cam in sample.cameras.items():
        tables["sensor"].append({"token": f"sensor-{name}", "channel": name, "modality": "camera"})
        tables["calibrated_sensor"].append(
            {
                "token": f"cs-{name}",
                "sensor_token": f"sensor-{name}",
                "translation": cam.T_ego_from_cam[:3, 3].tolist(),
                "rotation": matrix_to_quat(cam.T_ego_from_cam[:3, :3]).tolist(),
                "camera_intrinsic": cam.K.tolist(),
            }
        )
        tables["sample_data"].append(
            {
                "token": f"sd-{name}",
                "sample_token": sample.token,
                "ego_pose_token": "pose",
                "calibrated_sensor_token": f"cs-{name}",
                "timestamp": 0,
                "fileformat": "jpg",
                "is_key_frame": True,
                "height": cam.height,
                "width": cam.width,
                "filename": str(cam.image_path.relative_to(dataroot)),
                "prev": "",
                "next": "",
            }
        )
    for box in sample.boxes:
        l, w, h = (float(v) for v in box.size_lwh)
        tables["instance"].append(
            {
                "token": box.instance_token,
                "category_token": f"cat-{box.category}",
                "nbr_annotations": 1,
                "first_annotation_token": box.token,
                "last_annotation_token": box.token,
            }
        )
        tables["sample_annotation"].append(
            {
                "token": box.token,
                "sample_token": sample.token,
                "instance_token": box.instance_token,
                "visibility_token": "4",
                "attribute_tokens": [],
                "translation": box.center_ego.tolist(),
                "size": [w, l, h],  # nuScenes stores (width, length, height)
                "rotation": yaw_to_quat(box.yaw_ego).tolist(),
                "prev": "",
                "next": "",
                "num_lidar_pts": 0,
                "num_radar_pts": 0,
            }
        )
    for table, rows in tables.items():
        (version / f"{table}.json").write_text(json.dumps(rows))


def _one_pixel_png() -> bytes:
    import cv2
    import numpy as np

    ok, data = cv2.imencode(".png", np.zeros((1, 1), np.uint8))
    assert ok
    return data.tobytes()


# ---------------------------------------------------------------------------------------------
# Ours


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return round(statistics.median(times) * 1e3, 2)


def _time_ours(sample, repeats: int) -> dict:
    import cv2
    import numpy as np

    from app.heatmap import ground_cell_lookup
    from app.overlays import camera_mosaic, draw_bev_heatmap, draw_boxes
    from model.data.geometry import BevGrid

    cv2.setNumThreads(1)  # a shared 2-core machine; per-image work is small anyway
    cameras = sample.camera_list()
    images = {cam.name: cam.load_image() for cam in cameras}
    grid = BevGrid()
    rows, cols = np.mgrid[0 : grid.rows, 0 : grid.cols]
    bev_map = np.exp(-((rows - 17.0) ** 2 + (cols - 30.0) ** 2) / 20.0)  # a blob front-right

    t0 = time.perf_counter()
    for cam in cameras:
        ground_cell_lookup(cam, grid, (cam.width, cam.height))
    lookup_first_ms = round((time.perf_counter() - t0) * 1e3, 2)

    def boxes_only() -> None:
        for cam in cameras:
            draw_boxes(images[cam.name], sample.boxes, cam)

    def decode_and_boxes() -> None:
        for cam in cameras:
            draw_boxes(cam.load_image(), sample.boxes, cam)

    def heatmap_only() -> None:
        for cam in cameras:
            draw_bev_heatmap(images[cam.name], bev_map, grid, cam)

    drawn: dict[str, np.ndarray] = {}

    def boxes_and_heatmap() -> None:
        for cam in cameras:
            with_heatmap = draw_bev_heatmap(images[cam.name], bev_map, grid, cam)
            drawn[cam.name] = draw_boxes(with_heatmap, sample.boxes, cam)

    boxes_and_heatmap()  # warm-up, and the input of the mosaic timing
    return {
        "ours": {
            "boxes_ms": _median_ms(boxes_only, repeats),
            "decode_and_boxes_ms": _median_ms(decode_and_boxes, repeats),
            "heatmap_ms": _median_ms(heatmap_only, repeats),
            "boxes_and_heatmap_ms": _median_ms(boxes_and_heatmap, repeats),
            "mosaic_ms": _median_ms(lambda: camera_mosaic(drawn), repeats),
            "heatmap_lookup_first_ms": lookup_first_ms,  # once per camera calibration, then cached
        }
    }


# ---------------------------------------------------------------------------------------------
# The devkit, in its own venv


def _time_devkit(dataroot: Path, repeats: int) -> dict | None:
    if not DEVKIT_PYTHON.is_file():
        return None
    env = {**os.environ, "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1"}
    cmd = [str(DEVKIT_PYTHON), str(Path(__file__).resolve()), "--devkit-worker", str(dataroot)]
    cmd += ["--devkit-repeats", str(repeats)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)
    if proc.returncode != 0:
        print(f"devkit run failed (rc={proc.returncode}):\n{proc.stderr[-2000:]}", file=sys.stderr)
        return None
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _devkit_worker(dataroot: Path, repeats: int) -> None:
    """Runs under .venv-devkit: render the six cameras with the devkit and print one JSON line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version="v1.0-bench", dataroot=str(dataroot), verbose=False)
    sample = nusc.sample[0]
    tokens = [sample["data"][channel] for channel in sorted(sample["data"])]
    boxes_drawn = sum(len(nusc.get_sample_data(token)[1]) for token in tokens)

    def render_all() -> None:
        for token in tokens:
            sd = nusc.get("sample_data", token)
            # A figure of the image's own size, as a viewer would show it, rasterised to pixels.
            fig, ax = plt.subplots(1, 1, figsize=(sd["width"] / 100, sd["height"] / 100), dpi=100)
            nusc.render_sample_data(token, with_anns=True, ax=ax, verbose=False)
            fig.canvas.draw()
            np.asarray(fig.canvas.buffer_rgba())
            plt.close(fig)

    render_all()  # warm-up (font cache, first figure)
    out = {
        "render_sample_data_ms": _median_ms(render_all, repeats),
        "repeats": repeats,
        "boxes_drawn_in_all_cameras": boxes_drawn,
        "note": "NuScenes.render_sample_data per camera into an image-sized Agg figure + canvas.draw",
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
