"""Training throughput per stage at a preset (default ``cpu``, SmolLM2) and the wall time the shipped
checkpoints would take at the planned split size. Prints one JSON object.

    python bench/train_speed.py [--data DIR] [--preset cpu] [--samples 3] [--scenes 6 --seconds 20]
        [--json-out PATH]

Each stage is built exactly as ``python -m model.train`` builds it (untrained weights: the cost does not
depend on them) and timed per sample: forward + backward of the stage's loss (what a training step is
made of; the optimizer step is negligible beside it), after one warm-up sample. Frozen-encoder stages
(align, plan) are timed on cached BEV, and the one-off cost of filling the cache is timed separately.
Without ``--data`` a small train split (1 scene of 4 s, camera scale 0.5) is generated into a temp folder.
"""

from __future__ import annotations

import os

# OpenMP threads that wait passively instead of spinning: on a CPU shared with other jobs, spinning
# threads starve each other (a detect sample measured 7-10 s with spinning, 2.5 s passive, 2 threads).
# Read once when torch loads its OpenMP runtime, so this must precede ``import torch``.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import atexit
import json
import math
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.bev.history import FrozenBev  # noqa: E402
from model.config import config_to_dict  # noqa: E402
from model.data.split import TrainSplit  # noqa: E402
from model.data.world.__main__ import main as generate_main  # noqa: E402
from model.train.config import ValConfig, preset  # noqa: E402
from model.train.data import Slot, total_steps  # noqa: E402
from model.train.loop import DistContext  # noqa: E402
from model.train.stages import (  # noqa: E402
    AlignStage,
    DetectStage,
    DistillStage,
    PlanStage,
    export_artifact,
    read_init,
    validate_qa,
)


def time_samples(stage, indices: list[int]) -> list[float]:
    """Seconds per sample of loss + backward, warm-up sample excluded."""
    stage.train_mode()
    out = []
    for n, index in enumerate(indices):
        t0 = time.perf_counter()
        stage.loss([Slot(position=n, epoch=0, index=index)]).total.backward()
        if n > 0:
            out.append(time.perf_counter() - t0)
    return out


def time_cache(source: FrozenBev, split: TrainSplit, count: int) -> float:
    """Seconds per sample to fill a frozen-BEV cache (eval forward, with the history forward)."""
    items = split.items[1 : 1 + count]
    source.get(split.items[:1])  # warm-up
    t0 = time.perf_counter()
    for item in items:
        source.get([item])
    return (time.perf_counter() - t0) / len(items)


def checkpoint_mb(modules: dict) -> float:
    return sum(t.numel() * t.element_size() for m in modules.values() for t in m.state_dict().values()) / 1e6


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, help="a train split (default: generate a small one)")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--samples", type=int, default=3, help="timed samples per stage (after one warm-up)")
    parser.add_argument("--scenes", type=int, default=6, help="planned train split: scenes")
    parser.add_argument("--seconds", type=float, default=20.0, help="planned train split: seconds per scene")
    parser.add_argument("--json-out", type=Path, help="also write the JSON object to this file")
    args = parser.parse_args()

    config = preset(args.preset)
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    tmp = Path(tempfile.mkdtemp(prefix="train-speed-"))
    atexit.register(shutil.rmtree, tmp, True)  # the split and stage artifacts (tens of MB), also on errors
    data = args.data
    if data is None:
        data = tmp / "data"
        generate_main(["--out", str(data), "--split", "train", "--scenes", "1", "--seconds", "4", "--quiet"])
    split = TrainSplit(data, config.data)
    ctx = DistContext(rank=0, world_size=1, local_rank=0, device=torch.device("cpu"))
    torch.manual_seed(config.seed)
    n = args.samples + 1
    load_before = os.getloadavg()

    timings: dict[str, dict] = {}
    detect = DetectStage(config, split, ctx, None)
    timings["detect"] = {"per_sample_s": time_samples(detect, list(range(1, n + 1)))}
    export_artifact(tmp / "detect", detect.export_modules(), config_to_dict(config), None)

    t0 = time.perf_counter()
    align = AlignStage(
        config, split, ctx, read_init(tmp / "detect", config, "align", ("encoder", "detection"))
    )
    llm_load_s = time.perf_counter() - t0
    frozen = FrozenBev(
        align.encoder, split, config.model.encoder.image_hw, config.model.history, ctx.device, True
    )
    cache_s = time_cache(frozen, split, args.samples)
    align.bev.get(align.items[:n])  # timed on cached BEV, as every epoch after the first runs
    timings["align"] = {"per_sample_s": time_samples(align, list(range(n)))}
    t0 = time.perf_counter()
    validate_qa(
        align.bevlm,
        align.bev.get,
        split,
        ValConfig(max_samples=2, max_yes_no_per_sample=config.val.max_yes_no_per_sample),
        config.seed,
    )
    val_qa_s = (time.perf_counter() - t0) / 2
    export_artifact(tmp / "align", align.export_modules(), config_to_dict(config), align.llm)
    del align

    distill = DistillStage(
        config, split, ctx, read_init(tmp / "align", config, "distill", ("projector",)), False
    )
    timings["distill"] = {"per_sample_s": time_samples(distill, list(range(n)))}
    export_artifact(tmp / "distill", distill.export_modules(), config_to_dict(config), distill.llm)
    del distill

    plan = PlanStage(config, split, ctx, read_init(tmp / "distill", config, "plan", ("encoder",)))
    plan.bev.get(plan.items[:n])
    timings["plan"] = {"per_sample_s": time_samples(plan, list(range(n)))}
    size_mb = checkpoint_mb(plan.export_modules())

    # Planned split: scenes x (seconds x 2 Hz + 1) key frames; QA on every key frame (the generator's).
    n_train = args.scenes * (round(args.seconds * 2) + 1)
    wall: dict[str, float] = {}
    for name, section in (
        ("detect", config.detect),
        ("align", config.align),
        ("distill", config.distill),
        ("plan", config.plan),
    ):
        t = statistics.median(timings[name]["per_sample_s"])
        steps = total_steps(n_train, section.loop.epochs, section.loop.global_batch, section.loop.steps)
        samples = steps * section.loop.global_batch
        timings[name].update(
            samples_per_s=1.0 / t, planned_steps=steps, planned_samples=samples, planned_train_s=samples * t
        )
        wall[name] = samples * t
    vs = config.val.max_samples
    wall["align"] += n_train * cache_s + llm_load_s + vs * (val_qa_s + cache_s)
    wall["distill"] += llm_load_s + vs * (val_qa_s + 2 * cache_s)
    wall["detect"] += vs * cache_s
    plan_once = wall["plan"] + n_train * cache_s + vs * cache_s
    wall["plan"] = 2 * plan_once  # baseline and distilled
    result = {
        "preset": args.preset,
        "llm": config.model.llm,
        "threads": torch.get_num_threads(),
        "load_average_before_after": [round(load_before[0], 2), round(os.getloadavg()[0], 2)],
        "bench_split_samples": len(split.items),
        "stages": {
            name: {
                k: (round(v, 3) if isinstance(v, float) else v) for k, v in t.items() if k != "per_sample_s"
            }
            | {"per_sample_s": [round(x, 3) for x in t["per_sample_s"]]}
            for name, t in timings.items()
        },
        "frozen_bev_cache_s_per_sample": round(cache_s, 3),
        "val_qa_s_per_sample": round(val_qa_s, 3),
        "llm_load_s": round(llm_load_s, 2),
        "planned_train_samples": n_train,
        "estimated_wall_s": {k: round(v) for k, v in wall.items()} | {"total": round(sum(wall.values()))},
        "estimated_wall_h": round(sum(wall.values()) / 3600, 2),
        "checkpoint_mb_each": round(size_mb, 2),
        "checkpoints_mb_total": round(2 * size_mb, 2),
    }
    print(json.dumps(result, indent=2))
    if args.json_out is not None:
        args.json_out.write_text(json.dumps(result))
    return 0 if all(math.isfinite(x) for t in timings.values() for x in t["per_sample_s"]) else 1


if __name__ == "__main__":
    sys.exit(main())
