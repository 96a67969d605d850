"""Reference numbers from nuscenes-devkit for a nuScenes-format split, as JSON on stdout.

Runs inside .venv-devkit (scripts/setup_devkit.sh) and imports nothing from this project, so that
tests/test_devkit.py compares this project's reader and projection against an independent implementation.

    .venv-devkit/bin/python scripts/devkit_check.py DATAROOT VERSION [--velocities]

Default output: {sample_token: {camera: {annotation_token: [[u, v] x 8]}}}, the box corners in the
devkit's order projected with ``get_sample_data`` + ``view_points``, for the boxes whose eight corners
are all in front of the camera by the devkit's own margin (``box_in_image``: depth > 0.1 m).
With --velocities: {annotation_token: [vx, vy, vz] or null}, the devkit's ``box_velocity`` (global frame).
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from nuscenes.nuscenes import NuScenes
from nuscenes.utils.geometry_utils import BoxVisibility, view_points

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
MIN_DEPTH_M = 0.1  # the devkit's in-front margin in box_in_image


def projections(nusc: NuScenes) -> dict[str, dict[str, dict[str, list[list[float]]]]]:
    out: dict[str, dict[str, dict[str, list[list[float]]]]] = {}
    for sample in nusc.sample:
        per_camera: dict[str, dict[str, list[list[float]]]] = {}
        for camera in CAMERAS:
            # BoxVisibility.NONE returns every box in the camera frame; the in-front filter is ours.
            _, boxes, K = nusc.get_sample_data(sample["data"][camera], box_vis_level=BoxVisibility.NONE)
            per_box = {}
            for box in boxes:
                corners_cam = box.corners()  # (3, 8)
                if not (corners_cam[2, :] > MIN_DEPTH_M).all():
                    continue
                uv = view_points(corners_cam, K, normalize=True)[:2, :]  # (2, 8)
                per_box[box.token] = [[float(u), float(v)] for u, v in uv.T]
            per_camera[camera] = per_box
        out[sample["token"]] = per_camera
    return out


def velocities(nusc: NuScenes) -> dict[str, list[float] | None]:
    out: dict[str, list[float] | None] = {}
    for ann in nusc.sample_annotation:
        v = nusc.box_velocity(ann["token"])
        out[ann["token"]] = None if any(math.isnan(x) for x in v) else [float(x) for x in v]
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataroot")
    parser.add_argument("version")
    parser.add_argument("--velocities", action="store_true", help="print box velocities instead")
    args = parser.parse_args()
    nusc = NuScenes(version=args.version, dataroot=args.dataroot, verbose=False)
    result = velocities(nusc) if args.velocities else projections(nusc)
    json.dump(result, sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main())
