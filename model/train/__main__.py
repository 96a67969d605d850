"""``python -m model.train STAGE --data DIR --out OUT [--preset NAME] [--config FILE] [--init DIR]
[--val DIR] [--resume] [--steps N] [--seed S]``

The shipped checkpoints (``cpu`` preset, SmolLM2, a generated train/val split)::

    D="--data data/train --val data/val"
    python -m model.train detect  $D --out runs/detect
    python -m model.train align   $D --out runs/align   --init runs/detect
    python -m model.train distill $D --out runs/distill --init runs/align
    python -m model.train plan    $D --out checkpoints/baseline  --init runs/align
    python -m model.train plan    $D --out checkpoints/distilled --init runs/distill

Ablations: ``rand-aux`` (instead of distill, ``--init runs/align``); the VQA subsets with
``--config`` files such as ``{"distill": {"categories": ["behavior", "planning"], "loop": {"epochs": 3}}}``;
the downsampling variants with ``{"model": {"projector": {"downsample": "avg_pool"}}}`` (from align on).
A ``--config`` file may give any subset of the keys; it is applied on top of ``--preset`` (``cpu``).

Distributed: ``torchrun --nproc_per_node=N -m model.train ...`` (gloo on CPU, NCCL on GPUs); the global
batch (``loop.global_batch``) is the same for any N. Exit status: 0 done, 2 bad arguments/config/data,
130/143 stopped by SIGINT/SIGTERM after saving (``--resume`` continues).
"""

from __future__ import annotations

import os

# OpenMP threads that wait passively instead of spinning: on a CPU shared with other jobs, spinning
# threads starve each other (a detect sample measured 7-10 s with spinning, 2.5 s passive, 2 threads).
# Read once when torch loads its OpenMP runtime, so this must precede ``import torch``.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import dataclasses
import json
import math
import shutil
import signal
import sys
import time
from pathlib import Path

import torch

from model.config import ConfigError, config_to_dict
from model.data.sample import DataError
from model.data.split import TrainSplit
from model.lm.checkpoint import CONFIG_FILE, CheckpointError
from model.train.config import PRESETS, TrainConfig, load_config, preset
from model.train.loop import (
    METRICS_FILE,
    STATE_DIR,
    append_metrics,
    barrier,
    checkpoint_dirs,
    init_distributed,
    run_training,
    seed_everything,
    shutdown_distributed,
)
from model.train.stages import STAGES, build_stage, export_artifact, provenance_chain, stage_settings

VAL_FILE = "val.json"


def with_overrides(config: TrainConfig, stage: str, steps: int | None, seed: int | None) -> TrainConfig:
    if seed is not None:
        config = dataclasses.replace(config, seed=seed)
    if steps is not None:
        section = "distill" if stage == "rand-aux" else stage
        block = getattr(config, section)
        loop = dataclasses.replace(block.loop, steps=steps)
        config = dataclasses.replace(config, **{section: dataclasses.replace(block, loop=loop)})
    return config


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m model.train",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("stage", choices=STAGES)
    parser.add_argument("--preset", default="cpu", choices=sorted(PRESETS), help="base config (default: cpu)")
    parser.add_argument("--config", type=Path, help="JSON applied on top of the preset (any subset of keys)")
    parser.add_argument(
        "--data", type=Path, required=True, help="nuScenes-format train split (+ DriveLM QA file)"
    )
    parser.add_argument(
        "--out", type=Path, required=True, help="run folder: checkpoints, metrics, the artifact"
    )
    parser.add_argument("--init", type=Path, help="the previous stage's --out (see the table in stages.py)")
    parser.add_argument(
        "--val", type=Path, help="a validation split measured at the end (written to OUT/val.json)"
    )
    parser.add_argument(
        "--resume", action="store_true", help="continue from the newest good checkpoint in --out"
    )
    parser.add_argument("--steps", type=int, help="optimizer steps instead of the count from loop.epochs")
    parser.add_argument("--seed", type=int, help="overrides the config's seed")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    argv_text = " ".join(sys.argv[1:] if argv is None else argv)
    try:
        config = with_overrides(
            load_config(args.config, preset(args.preset)), args.stage, args.steps, args.seed
        )
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    threads_before = torch.get_num_threads()  # restored on return: main() also runs in-process (tests)
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    ctx = init_distributed()
    try:
        seed_everything(config.seed)
        try:
            split = TrainSplit(args.data, config.data)
            val_split = (
                TrainSplit(args.val, dataclasses.replace(config.data, max_samples=None)) if args.val else None
            )
            stage = build_stage(args.stage, config, split, ctx, args.init)
            if val_split is not None and args.stage in ("align", "distill"):
                val_split.with_qa()  # fail now, not after hours of training
        except (ConfigError, DataError, CheckpointError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        loop, optim = stage_settings(args.stage, config)
        if (args.out / CONFIG_FILE).is_file() and not checkpoint_dirs(args.out):
            # A finished run keeps no train_state (see below); there is nothing to continue.
            if ctx.is_main:
                print(f"{args.out}: holds a finished artifact; choose another --out", file=sys.stderr)
            return 0 if args.resume else 2
        run = {
            "stage": args.stage,
            "config": config_to_dict(config),
            "data": str(args.data.resolve()),
            "init": None if args.init is None else str(args.init.resolve()),
        }
        started = time.time()

        def snapshot(step: int) -> None:
            """The artifact as it stands at ``step``, kept beside the run for a learning curve."""
            where = {"step": step, "time": time.time(), "train_s": _train_seconds(args.out, args.stage)}
            config_dict = {**config_to_dict(config), "snapshot": where}
            export_artifact(
                args.out / SNAPSHOT_DIR / f"step-{step:08d}",
                stage.export_modules(),
                config_dict,
                stage.llm_ref,
            )

        result = run_training(
            stage, loop, optim, args.out, config.seed, ctx, args.resume, run, on_snapshot=snapshot
        )
        if result.interrupted:
            return 128 + (result.signum or signal.SIGINT)
        if ctx.is_main:
            provenance = {
                "stage": args.stage,
                "command": f"python -m model.train {argv_text}",
                "data": str(args.data),
                "version": split.version,
                "drivelm": None if split.drivelm_path is None else split.drivelm_path.name,
                "items": stage.num_items,
                "init": None if args.init is None else str(args.init),
                "chain": provenance_chain(stage.init),
                "steps": result.steps_done,
                "global_batch": loop.global_batch,
                "world_size": ctx.world_size,
                "samples_per_s": result.samples_per_s,
                # Optimizer-step time summed over the run's metrics (across resumes) and this process's.
                "train_s": _train_seconds(args.out, args.stage),
                "wall_s": time.time() - started,
                "machine": _machine(ctx),
                "val_data": None if args.val is None else str(args.val),
                "val": None,
            }
            modules = stage.export_modules()
            # Exported before validating, so a failing validation cannot cost the training.
            config_dict = config_to_dict(config)
            export_artifact(args.out, modules, {**config_dict, "provenance": provenance}, stage.llm_ref)
            if val_split is not None:
                val = _json_safe(stage.validate(val_split, config.val))
                (args.out / VAL_FILE).write_text(json.dumps(val, indent=2) + "\n")
                record = {"stage": args.stage, "step": result.steps_done, "event": "val", **val}
                append_metrics(args.out, record)
                provenance = {**provenance, "val": val, "wall_s": time.time() - started}
                export_artifact(args.out, modules, {**config_dict, "provenance": provenance}, stage.llm_ref)
            append_metrics(args.out, {"stage": args.stage, "step": result.steps_done, "event": "end"})
            # The artifact is complete: drop the resumable state (it would bloat shipped checkpoints).
            shutil.rmtree(args.out / STATE_DIR, ignore_errors=True)
            print(json.dumps({k: provenance[k] for k in SUMMARY_KEYS}, indent=2))
        barrier(ctx)
        return 0
    finally:
        shutdown_distributed(ctx)
        torch.set_num_threads(threads_before)


# Where ``loop.snapshot_every`` puts the intermediate artifacts (``OUT/snapshots/step-N``).
SNAPSHOT_DIR = "snapshots"
SUMMARY_KEYS = ("stage", "steps", "samples_per_s", "train_s", "wall_s", "world_size", "val")


def _train_seconds(out: Path, stage: str) -> float:
    records = [json.loads(line) for line in (out / METRICS_FILE).read_text().splitlines() if line.strip()]
    return float(sum(r.get("step_s", 0.0) for r in records if r.get("stage") == stage))


def _json_safe(values: dict) -> dict:
    """NaN (a figure with nothing to average) as null, so the files stay strict JSON."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in values.items()}


def _machine(ctx) -> str:
    if ctx.device.type == "cuda":
        return f"{ctx.world_size} x {torch.cuda.get_device_name(ctx.device)}"
    return f"{ctx.world_size} process(es) x {torch.get_num_threads()} threads, {os.cpu_count()} CPUs"


if __name__ == "__main__":
    sys.exit(main())
