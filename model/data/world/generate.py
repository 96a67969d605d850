"""Write a generated world as a nuScenes-format split, with DriveLM and Ego3D questions.

Layout of ``DIR`` after ``generate_split(DIR, "demo", ...)``::

    DIR/v1.0-demo/*.json                       the 13 nuScenes tables
    DIR/samples/CAM_*/<log>__CAM_*__<t>.jpg    six camera images per key frame (2 Hz)
    DIR/samples/LIDAR_TOP/<log>__LIDAR_TOP__<t>.pcd.bin
    DIR/drivelm_demo.json                      DriveLM-nuScenes v1_1 format
    DIR/ego3d_demo.json                        Ego3D-Bench format
    DIR/world_demo.json                        the SplitConfig: the world is rebuilt from it (build_scene)

Several splits can share one ``DIR`` (as nuScenes' v1.0-mini and v1.0-trainval share ``samples/``):
log names carry the split, so file names never collide. Everything is first written to a hidden folder
inside ``DIR`` and moved into place at the end, the version folder last: a split whose version folder
exists is complete. The questions are made from the samples read back through ``NuScenes``, so they
describe exactly what is on disk. The same arguments give the same bytes.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import os
import queue
import shutil
import sys
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from multiprocessing.managers import SyncManager
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
from tqdm import tqdm

from model.data.drivelm import DriveLMFile, SceneQA, save_drivelm
from model.data.ego3d import Ego3DItem, save_ego3d
from model.data.geometry import invert_transform, make_transform
from model.data.nuscenes import LIDAR_CHANNEL, NuScenes, NuScenesBuilder
from model.data.rig import LIDAR_MOUNT_EGO, make_rig
from model.data.sample import Sample
from model.data.world.agents import Scene, make_scene
from model.data.world.questions import make_drivelm_scene, make_ego3d_items
from model.data.world.render import cast_lidar, instance_visibility, render_cameras

SPLITS: tuple[str, ...] = ("demo", "train", "val")
DEFAULT_SEED = {"demo": 0, "train": 1000, "val": 2000}
DEFAULT_SCENES = {"demo": 2, "train": 8, "val": 4}
DEFAULT_SCALE = 0.5
DEFAULT_SECONDS = 20.0
# Val is four short scenes rather than one long one (the same 40 key frames): each scene places every
# detection class near the ego's start, so in 5 s all ten stay within the devkit's class ranges (the
# ground truth scored as a prediction gives mAP 1.0; one 20 s scene lost the bus and the trailer), and
# four layouts are four independent units for the intervals.
SPLIT_SECONDS = {"demo": DEFAULT_SECONDS, "train": DEFAULT_SECONDS, "val": 5.0}
KEY_FRAME_HZ = 2.0
JPEG_QUALITY = 90
ANNOTATION_RANGE_M = 75.0  # boxes farther than this from the ego are not annotated
LOCATION = "bevlm-world"
# Scene i of a split gets layout LAYOUT_CYCLE[i % 4], so that even the two demo scenes differ.
LAYOUT_CYCLE: tuple[str, ...] = ("intersection", "straight", "intersection", "curve")
T_EGO_FROM_LIDAR = make_transform(np.eye(3), LIDAR_MOUNT_EGO)


@dataclass(frozen=True)
class SplitConfig:
    """Everything that determines a split's bytes (plus ``workers``, which does not)."""

    split: str
    scenes: int
    seed: int
    scale: float = DEFAULT_SCALE
    seconds: float = DEFAULT_SECONDS
    workers: int = 2

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise ValueError(f"unknown split {self.split!r}; expected one of {SPLITS}")
        if self.scenes < 1:
            raise ValueError(f"need at least one scene, got {self.scenes}")
        if not 0.5 <= self.seconds <= 60.0:
            raise ValueError(f"scene length must be in [0.5, 60] s, got {self.seconds}")
        if self.workers < 1:
            raise ValueError(f"need at least one worker, got {self.workers}")
        make_rig(self.scale)  # validates the scale

    @property
    def version(self) -> str:
        return f"v1.0-{self.split}"

    @property
    def vehicle(self) -> str:
        """The log's vehicle name; it starts every file name, so it carries the split."""
        return f"bevlm-{self.split}"


def world_file(root: Path, split: str) -> Path:
    """Where ``generate_split`` writes the split's :class:`SplitConfig` (``read_split_config``)."""
    return Path(root) / f"world_{split}.json"


def read_split_config(root: Path, split: str) -> SplitConfig | None:
    """The config ``split`` under ``root`` was generated with; None when the split predates the file.
    ``scene_seed``/``build_scene`` rebuild its scenes from it exactly (the same arguments, the same world)."""
    path = world_file(root, split)
    if not path.is_file():
        return None
    fields = json.loads(path.read_text(encoding="utf-8"))
    try:
        return SplitConfig(**fields)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: not a split config ({e})") from None


def default_config(split: str, **overrides: object) -> SplitConfig:
    """The split's defaults (demo: 2 scenes of 20 s, seed 0, scale 0.5), with ``overrides`` applied."""
    values: dict[str, object] = {
        "split": split,
        "scenes": DEFAULT_SCENES[split],
        "seed": DEFAULT_SEED[split],
        "seconds": SPLIT_SECONDS[split],
    }
    values.update({k: v for k, v in overrides.items() if v is not None})
    return SplitConfig(**values)  # type: ignore[arg-type]


def scene_seed(config: SplitConfig, index: int) -> int:
    """The seed of scene ``index``: distinct across splits, split seeds and indices."""
    entropy = [SPLITS.index(config.split), config.seed, index]
    return int(np.random.SeedSequence(entropy).generate_state(1, dtype=np.uint32)[0])


def build_scene(config: SplitConfig, index: int) -> Scene:
    return make_scene(
        scene_seed(config, index),
        config.seconds,
        name=f"scene-{index:04d}",
        kind=LAYOUT_CYCLE[index % len(LAYOUT_CYCLE)],
    )


# ---------------------------------------------------------------------------------------------
# Rendering one key frame (runs in worker processes)


@dataclass(frozen=True)
class _Annotation:
    spec_token: str  # the agent's instance token in the simulation
    category: str
    center_global: np.ndarray  # (3,)
    size_lwh: tuple[float, float, float]
    yaw_global: float
    attributes: tuple[str, ...]
    visibility: int  # nuScenes level 1..4
    num_lidar_pts: int


@dataclass(frozen=True)
class _FrameRecord:
    scene_index: int
    timestamp: int
    T_global_from_ego: np.ndarray  # (4, 4)
    files: dict[str, str]  # channel -> file name relative to the dataroot
    annotations: tuple[_Annotation, ...]


def _log_name(config: SplitConfig, scene: Scene, log_index: int) -> str:
    """The log file name the builder gives log ``log_index`` (``<vehicle>-<date>-<nnnn>``)."""
    return f"{config.vehicle}-{_date(scene)}-{log_index:04d}"


def _date(scene: Scene) -> str:
    return dt.datetime.fromtimestamp(scene.start_us / 1e6, dt.UTC).strftime("%Y-%m-%d")


def visibility_level(fraction: float) -> int:
    """nuScenes visibility token: 1 = 0-40 %, 2 = 40-60 %, 3 = 60-80 %, 4 = 80-100 % visible."""
    return 1 + int(fraction >= 0.4) + int(fraction >= 0.6) + int(fraction >= 0.8)


def render_frame(
    scene: Scene, scene_index: int, t_us: int, log_name: str, scale: float, root: Path
) -> _FrameRecord:
    """Render, save and annotate one key frame of ``scene`` under ``root``."""
    rig = make_rig(scale)
    T_global_from_ego = scene.ego_pose(t_us)
    state = scene.state_at(t_us, T_global_from_ego)
    files: dict[str, str] = {}
    for name, image in render_cameras(state, rig).items():
        rel = f"samples/{name}/{log_name}__{name}__{t_us}.jpg"
        ok, jpeg = cv2.imencode(".jpg", image[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise RuntimeError(f"JPEG encoding failed for {rel}")
        _write_bytes(root / rel, jpeg.tobytes())
        files[name] = rel
    sweep = cast_lidar(state, T_EGO_FROM_LIDAR)
    rel = f"samples/{LIDAR_CHANNEL}/{log_name}__{LIDAR_CHANNEL}__{t_us}.pcd.bin"
    _write_bytes(root / rel, np.ascontiguousarray(sweep.points_lidar, dtype=np.float32).tobytes())
    files[LIDAR_CHANNEL] = rel

    hits = np.bincount(sweep.hit_agent[sweep.hit_agent >= 0], minlength=len(state.agents))
    visible = instance_visibility(state, rig)
    T_ego_from_global = invert_transform(T_global_from_ego)
    annotations = []
    for i, agent in enumerate(state.agents):
        center_ego = T_ego_from_global[:3, :3] @ agent.center_global + T_ego_from_global[:3, 3]
        fraction = visible.get(agent.spec.instance_token, 0.0)
        if np.hypot(center_ego[0], center_ego[1]) > ANNOTATION_RANGE_M or (hits[i] == 0 and fraction <= 0.0):
            continue
        annotations.append(
            _Annotation(
                spec_token=agent.spec.instance_token,
                category=agent.spec.category,
                center_global=agent.center_global,
                size_lwh=agent.spec.size_lwh,
                yaw_global=agent.yaw_global,
                attributes=(agent.attribute,) if agent.attribute else (),
                visibility=visibility_level(fraction),
                num_lidar_pts=int(hits[i]),
            )
        )
    return _FrameRecord(scene_index, t_us, T_global_from_ego, files, tuple(annotations))


def _write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


class _Reporter(Protocol):
    def put(self, item: int) -> None: ...


def _render_task(
    scene: Scene,
    scene_index: int,
    times: list[int],
    log_name: str,
    scale: float,
    root: Path,
    report: _Reporter,
) -> list[_FrameRecord]:
    """Render key frames ``times`` of one scene; ``report.put(1)`` after each (for the progress bar)."""
    records = []
    for t in times:
        records.append(render_frame(scene, scene_index, t, log_name, scale, root))
        report.put(1)
    return records


def _worker_init() -> None:
    # One process per core: OpenCV's own thread pool would only oversubscribe the cores.
    cv2.setNumThreads(1)


class _BarReporter:
    """Progress reports straight to a tqdm bar (when rendering inline)."""

    def __init__(self, bar: tqdm) -> None:
        self.bar = bar

    def put(self, item: int) -> None:
        self.bar.update(item)


# ---------------------------------------------------------------------------------------------
# The split


class _Runner:
    """Runs tasks inline (one worker) or in a pool of spawned processes; results come back in order."""

    def __init__(self, workers: int) -> None:
        self.pool: ProcessPoolExecutor | None = None
        self.manager: SyncManager | None = None
        if workers > 1:
            context = get_context("spawn")  # no fork: the caller may hold threads (the viewer does)
            self.pool = ProcessPoolExecutor(workers, mp_context=context, initializer=_worker_init)
            self.manager = context.Manager()

    def map(self, fn: Callable[..., object], arg_lists: list[tuple]) -> list:
        if self.pool is None:
            return [fn(*args) for args in arg_lists]
        return list(self.pool.map(fn, *zip(*arg_lists, strict=True))) if arg_lists else []

    def render(self, tasks: list[tuple], bar: tqdm) -> list[list[_FrameRecord]]:
        """``_render_task`` over ``tasks``, advancing ``bar`` per key frame."""
        if self.pool is None or self.manager is None:
            return [_render_task(*task, _BarReporter(bar)) for task in tasks]
        reports = self.manager.Queue()
        futures = [self.pool.submit(_render_task, *task, reports) for task in tasks]
        done = 0
        while done < bar.total:
            try:
                n = reports.get(timeout=0.5)
            except queue.Empty:
                if any(f.done() and f.exception() is not None for f in futures):
                    break  # a worker failed: result() below raises its error
                continue
            done += n
            bar.update(n)
        return [f.result() for f in futures]

    def close(self) -> None:
        """Stop the workers (waiting for running tasks); safe to call twice."""
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)
            self.pool = None
        if self.manager is not None:
            self.manager.shutdown()
            self.manager = None


def split_exists(root: Path, split: str) -> bool:
    """True when ``root`` holds a complete ``split`` (its version folder is moved in last)."""
    return (Path(root) / f"v1.0-{split}").is_dir()


def generate_split(
    out: Path | str, config: SplitConfig, overwrite: bool = False, progress: bool = True
) -> Path:
    """Generate ``config``'s split under ``out`` (see the module docstring); returns ``out``."""
    out = Path(out)
    if split_exists(out, config.split):
        if not overwrite:
            raise FileExistsError(
                f"{out / config.version} exists; pass overwrite=True (--overwrite) to replace it"
            )
        remove_split(out, config.split)
    out.mkdir(parents=True, exist_ok=True)
    staging = out / f".partial-{config.split}"
    shutil.rmtree(staging, ignore_errors=True)  # a previous interrupted run
    staging.mkdir()
    runner = _Runner(config.workers)
    try:
        if progress:
            print(f"{config.split}: simulating {config.scenes} scenes ...", file=sys.stderr)
        scenes = runner.map(build_scene, [(config, i) for i in range(config.scenes)])
        builder = NuScenesBuilder(config.version, token_seed=f"bevlm-world/{config.split}/{config.seed}")
        simulated = _render_all(config, scenes, builder, staging, runner, progress)
        builder_dir = builder.write(staging)
        _write_questions(config, scenes, simulated, staging, progress)
        # ``workers`` does not change the bytes: left out, so the file is the same for any worker count.
        fields = {k: v for k, v in dataclasses.asdict(config).items() if k != "workers"}
        world_file(staging, config.split).write_text(json.dumps(fields, indent=1), encoding="utf-8")
    except BaseException:
        runner.close()  # first: running workers still write into the staging folder
        shutil.rmtree(staging, ignore_errors=True)  # (a killed run's staging goes on the next run)
        raise
    finally:
        runner.close()
    # Move in: files first, the version folder last (its presence marks the split complete).
    for path in sorted(p for p in (staging / "samples").rglob("*") if p.is_file()):
        target = out / path.relative_to(staging)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(path, target)
    for name in (f"drivelm_{config.split}.json", f"ego3d_{config.split}.json", f"world_{config.split}.json"):
        os.replace(staging / name, out / name)
    os.replace(builder_dir, out / config.version)
    shutil.rmtree(staging)
    return out


def _render_all(
    config: SplitConfig,
    scenes: list[Scene],
    builder: NuScenesBuilder,
    root: Path,
    runner: _Runner,
    progress: bool,
) -> dict[str, str]:
    """Render every key frame and add logs, scenes, calibrations, samples and boxes to ``builder``.
    Returns annotation token -> the agent's instance token in the simulation."""
    rig = make_rig(config.scale)
    # Whole scenes per task where there are enough of them: each worker then builds the meshes of
    # only the scenes it renders (the renderer caches them per process).
    pieces = max(1, -(-config.workers // len(scenes)))
    tasks = []
    for i, scene in enumerate(scenes):
        times = scene.key_frame_times(KEY_FRAME_HZ)
        size = -(-len(times) // pieces)
        for k in range(0, len(times), size):
            tasks.append((scene, i, times[k : k + size], _log_name(config, scene, i), config.scale, root))
    total = sum(len(t[2]) for t in tasks)

    logs, scene_tokens, calibrations = [], [], []
    for scene in scenes:
        log = builder.add_log(LOCATION, date_captured=_date(scene), vehicle=config.vehicle)
        logs.append(log)
        scene_tokens.append(builder.add_scene(scene.name, scene.description, log))
        calib = {name: builder.add_calibration(name, cam.T_ego_from_cam, cam.K) for name, cam in rig.items()}
        calib[LIDAR_CHANNEL] = builder.add_calibration(LIDAR_CHANNEL, T_EGO_FROM_LIDAR, None)
        calibrations.append(calib)
    builder.add_map(logs)

    simulated: dict[str, str] = {}
    with tqdm(total=total, desc=f"{config.split}: rendering", unit="sample", disable=not progress) as bar:
        for records in runner.render(tasks, bar):
            for rec in records:
                calib = calibrations[rec.scene_index]
                files = {
                    ch: (rel, calib[ch], *((rig[ch].width, rig[ch].height) if ch in rig else (0, 0)))
                    for ch, rel in rec.files.items()
                }
                sample = builder.add_sample(
                    scene_tokens[rec.scene_index], rec.timestamp, rec.T_global_from_ego, files
                )
                for ann in rec.annotations:
                    token = builder.add_annotation(
                        sample,
                        ann.spec_token,
                        ann.category,
                        ann.center_global,
                        ann.size_lwh,
                        ann.yaw_global,
                        ann.attributes,
                        ann.visibility,
                        ann.num_lidar_pts,
                    )
                    simulated[token] = ann.spec_token
    return simulated


def _write_questions(
    config: SplitConfig, scenes: list[Scene], simulated: dict[str, str], root: Path, progress: bool
) -> None:
    """DriveLM and Ego3D files from the split as written (read back through ``NuScenes``)."""
    nusc = NuScenes(root, config.version)
    drivelm: dict[str, SceneQA] = {}
    ego3d: list[Ego3DItem] = []
    infos = nusc.scenes()
    for info, scene in tqdm(
        list(zip(infos, scenes, strict=True)),
        desc=f"{config.split}: questions",
        unit="scene",
        disable=not progress,
    ):
        samples: list[Sample] = [nusc.sample(token) for token in nusc.scene_samples(info.token)]
        by_spec = {a.spec.instance_token: a.spec.description for a in scene.agents}
        descriptions: dict[str, str] = {}
        for sample in samples:
            for box in sample.boxes:
                descriptions[box.instance_token] = by_spec[simulated[box.token]]
        hazards = {
            box.instance_token for s in samples for box in s.boxes if simulated[box.token] in scene.hazards
        }
        seed = scene.seed
        drivelm[info.token] = make_drivelm_scene(
            samples, scene.description, descriptions, seed, hazards=hazards
        )
        ego3d += make_ego3d_items(samples, descriptions, seed)
    save_drivelm(DriveLMFile(scenes=drivelm), root / f"drivelm_{config.split}.json")
    save_ego3d(ego3d, root / f"ego3d_{config.split}.json")


def remove_split(root: Path, split: str) -> None:
    """Delete a split from ``root``: its version folder first (so it stops looking complete), then the
    files its sample_data table lists and its question files."""
    root = Path(root)
    version_dir = root / f"v1.0-{split}"
    files: list[str] = []
    sample_data = version_dir / "sample_data.json"
    if sample_data.is_file():
        files = [record["filename"] for record in json.loads(sample_data.read_text(encoding="utf-8"))]
    trash = root / f".removing-{split}"
    shutil.rmtree(trash, ignore_errors=True)
    if version_dir.is_dir():
        os.replace(version_dir, trash)
    for rel in files:
        (root / rel).unlink(missing_ok=True)
    for name in (f"drivelm_{split}.json", f"ego3d_{split}.json", f"world_{split}.json"):
        (root / name).unlink(missing_ok=True)
    shutil.rmtree(trash, ignore_errors=True)


def ensure_demo(root: Path | str, progress: bool = True) -> Path:
    """The demo split under ``root``, generated with its defaults (and a progress bar) if missing."""
    root = Path(root)
    if not split_exists(root, "demo"):
        if progress:
            print(f"Generating the demo world under {root} (first start only) ...", file=sys.stderr)
        generate_split(root, default_config("demo"), progress=progress)
    return root
