"""Benchmark the demo-world generator: time to write the demo split, images and samples per second.

    .venv/bin/python bench/datagen.py [--workers 2] [--repeats 3] [--out DIR] [--json-out PATH]

Prints one JSON object. ``wall_s`` is the whole ``generate_split`` (simulation, rendering, JPEG and
LIDAR files, tables, questions), the median of ``--repeats`` runs (each one in ``wall_s_runs``);
``cpu_s`` the median CPU time of this process and its workers, which says what the run would take on
an idle machine when ``load_average_1m`` shows the cores were shared. ``--scenes`` / ``--seconds``
shrink the split (bench/run_all.py ``--quick``).
``per_frame_s`` times the three sensor functions on a few warm key frames of the first demo scene.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from model.data.rig import make_rig  # noqa: E402
from model.data.sample import CAMERA_NAMES  # noqa: E402
from model.data.world.generate import (  # noqa: E402
    T_EGO_FROM_LIDAR,
    build_scene,
    default_config,
    generate_split,
)
from model.data.world.render import cast_lidar, instance_visibility, render_cameras  # noqa: E402


def _cpu_s() -> float:
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def per_frame_timings(frames: int = 3) -> dict[str, float]:
    """Mean seconds per key frame of each sensor function, after one warm-up frame."""
    config = default_config("demo")
    scene = build_scene(config, 0)
    rig = make_rig(config.scale)
    times = scene.key_frame_times()[: frames + 1]
    totals = {"render_cameras": 0.0, "instance_visibility": 0.0, "cast_lidar": 0.0}
    for k, t_us in enumerate(times):
        state = scene.state_at(t_us)
        for name, fn in (
            ("render_cameras", lambda: render_cameras(state, rig)),  # noqa: B023
            ("instance_visibility", lambda: instance_visibility(state, rig)),  # noqa: B023
            ("cast_lidar", lambda: cast_lidar(state, T_EGO_FROM_LIDAR)),  # noqa: B023
        ):
            start = time.perf_counter()
            fn()
            if k > 0:
                totals[name] += time.perf_counter() - start
    return {name: round(total / frames, 3) for name, total in totals.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of the whole split")
    parser.add_argument("--scenes", type=int, help="scenes in the split (default: the demo split's)")
    parser.add_argument("--seconds", type=float, help="seconds per scene (default: the demo split's)")
    parser.add_argument("--out", type=Path, help="where to write the split (default: a temporary folder)")
    parser.add_argument("--json-out", type=Path, help="also write the JSON object to this file")
    args = parser.parse_args()
    config = default_config("demo", workers=args.workers, scenes=args.scenes, seconds=args.seconds)
    load = os.getloadavg()[0]
    walls, cpus = [], []
    with tempfile.TemporaryDirectory(prefix="bevlm-datagen-") as tmp:
        out = args.out or Path(tmp) / "data"
        for _ in range(args.repeats):
            cpu0, start = _cpu_s(), time.perf_counter()
            generate_split(out, config, overwrite=True, progress=False)
            walls.append(time.perf_counter() - start)
            cpus.append(_cpu_s() - cpu0)
    wall, cpu = statistics.median(walls), statistics.median(cpus)
    samples = config.scenes * round(config.seconds * 2)
    images = samples * len(CAMERA_NAMES)
    result = {
        "split": config.split,
        "scenes": config.scenes,
        "samples": samples,
        "images": images,
        "image_size": list(map(int, (1600 * config.scale, 900 * config.scale))),
        "workers": config.workers,
        "cpu_count": os.cpu_count(),
        "load_average_1m": round(load, 2),
        "repeats": args.repeats,
        "wall_s": round(wall, 1),
        "wall_s_runs": [round(w, 1) for w in walls],
        "cpu_s": round(cpu, 1),
        "samples_per_s": round(samples / wall, 3),
        "images_per_s": round(images / wall, 2),
        "goal_wall_s": 90.0,
        "per_frame_s": per_frame_timings(),
    }
    print(json.dumps(result, indent=2))
    if args.json_out is not None:
        args.json_out.write_text(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
