"""The training loop every stage shares: distributed data parallel, gradient accumulation, a pure
step-indexed LR schedule, resumable atomic checkpoints, clean stops on SIGINT/SIGTERM, metrics.

Distributed: under ``torchrun --nproc_per_node=N`` each process takes a strided share of every global
batch (:func:`model.train.data.shard`), accumulates the gradient of ``sum(per-sample loss) /
global_batch`` over its share, and one all-reduce (SUM) of the flattened gradients gives every process
the gradient of the global-batch mean: DDP's averaging, done once per optimizer step. One flat
all-reduce is what ``DistributedDataParallel`` with ``no_sync`` accumulation amounts to here; doing it
by hand keeps frozen and stage-unused parameters out of the picture (no ``find_unused_parameters``).
Each micro-batch reseeds torch's RNG from (seed, stage, stream position), so dropout masks do not
depend on which process or which resume a sample ran in: with ``micro_batch=1`` a run gives the same
weights (up to float summation order) on 1 or N processes, and exactly the same after a resume.

Checkpoints (``OUT/train_state/step-NNNNNNNN/``): ``weights/`` (``model.lm.checkpoint`` format),
``optimizer.safetensors`` (AdamW moments and steps by parameter name) and ``state.json`` (step,
optimizer hyper-parameters, RNG states), written to a temporary sibling and renamed into place, so a
process killed mid-write leaves only a ``.tmp-*`` folder; resuming takes the newest checkpoint that
loads and verifies, falling back to older ones.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import math
import os
import random
import shutil
import signal
import sys
import time
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
import torch.distributed as dist
from safetensors.torch import load_file, save_file
from torch import Tensor, nn
from tqdm import tqdm

from model.data.atomic import atomic_write_text, staging_dir, swap_dir
from model.lm.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from model.train.config import LoopConfig, OptimConfig, Schedule
from model.train.data import Slot, global_batch, shard, total_steps

STATE_DIR = "train_state"
METRICS_FILE = "metrics.jsonl"
RUN_FILE = "run.json"
_STEP_PREFIX = "step-"


# ---------------------------------------------------------------------------------------------
# Processes


@dataclass(frozen=True)
class DistContext:
    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def init_distributed() -> DistContext:
    """One process, or (under torchrun: WORLD_SIZE > 1) the process group: NCCL on GPUs, gloo on CPU."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available()
    device = torch.device("cuda", local_rank) if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(device)
    if world_size > 1 and not dist.is_initialized():
        # Rank 0 validates and exports alone while the others wait at a barrier: minutes on a CPU.
        dist.init_process_group(backend="nccl" if use_cuda else "gloo", timeout=datetime.timedelta(hours=2))
    return DistContext(rank=rank, world_size=world_size, local_rank=local_rank, device=device)


def shutdown_distributed(ctx: DistContext) -> None:
    if ctx.distributed and dist.is_initialized():
        dist.destroy_process_group()


def barrier(ctx: DistContext) -> None:
    if ctx.distributed:
        dist.barrier()


# ---------------------------------------------------------------------------------------------
# What a stage gives the loop


@dataclass(frozen=True)
class ParamGroup:
    name: str
    params: list[tuple[str, nn.Parameter]]  # (unique name, parameter)
    lr: float  # peak learning rate of this group
    weight_decay: float


@dataclass(frozen=True, eq=False)
class StepLoss:
    total: Tensor  # () sum over the micro-batch's samples of each sample's loss (what is differentiated)
    parts: dict[str, float]  # sums over the samples of named figures (the same keys at every call)


class TrainableStage(Protocol):
    name: str  # the CLI stage name, e.g. "align"

    @property
    def num_items(self) -> int: ...

    def param_groups(self) -> list[ParamGroup]: ...

    def state_modules(self) -> dict[str, nn.Module]:
        """Every module whose state the run changes (saved in checkpoints, restored on resume)."""
        ...

    def train_mode(self) -> None: ...

    def loss(self, slots: list[Slot]) -> StepLoss: ...


@dataclass(frozen=True)
class TrainResult:
    steps_done: int
    total_steps: int
    interrupted: bool
    signum: int | None  # the signal that stopped it
    samples_per_s: float  # over the optimizer steps this process ran (excluding resumed ones)


# ---------------------------------------------------------------------------------------------
# Schedule and seeds


def lr_factor(step: int, total: int, optim: OptimConfig) -> float:
    """Multiplier of each group's peak lr at optimizer step ``step`` (0-based) of ``total``."""
    if step < optim.warmup_steps:
        return (step + 1) / optim.warmup_steps
    if optim.schedule is Schedule.CONSTANT:
        return 1.0
    progress = (step - optim.warmup_steps) / max(1, total - optim.warmup_steps)
    cosine = 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))
    return optim.min_lr_ratio + (1.0 - optim.min_lr_ratio) * cosine


def sample_seed(seed: int, stage: str, position: int) -> int:
    """The torch seed of the micro-batch starting at stream ``position``."""
    state = np.random.SeedSequence([seed, zlib.crc32(stage.encode()), position]).generate_state(2, np.uint32)
    return int(state[0]) << 32 | int(state[1])


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


# ---------------------------------------------------------------------------------------------
# Checkpoints


def checkpoint_dirs(out: Path) -> list[tuple[int, Path]]:
    """Complete checkpoints, newest first."""
    root = out / STATE_DIR
    found = []
    if root.is_dir():
        for path in root.iterdir():
            name = path.name
            if path.is_dir() and name.startswith(_STEP_PREFIX) and name[len(_STEP_PREFIX) :].isdigit():
                found.append((int(name[len(_STEP_PREFIX) :]), path))
    return sorted(found, reverse=True)


def _fsync_tree(root: Path) -> None:
    for path in sorted(root.rglob("*")):
        if path.is_file():
            with path.open("rb") as f:
                os.fsync(f.fileno())
    for directory in [root, *(p for p in root.rglob("*") if p.is_dir())]:
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def save_train_state(
    out: Path,
    step: int,
    modules: dict[str, nn.Module],
    optimizer: torch.optim.Optimizer,
    names: list[list[str]],
    keep: int,
    extra: dict,
) -> Path:
    """Write checkpoint ``step`` atomically (temp folder + rename) and prune to the newest ``keep``."""
    root = out / STATE_DIR
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"{_STEP_PREFIX}{step:08d}"
    with staging_dir(final) as tmp:
        save_checkpoint(tmp / "weights", modules, config={"step": step})
        tensors, groups = _optimizer_tensors(optimizer, names)
        tensors["rng.torch"] = torch.get_rng_state()
        if torch.cuda.is_available():
            tensors["rng.cuda"] = torch.cuda.get_rng_state()
        save_file(tensors, tmp / "optimizer.safetensors")
        np_state = np.random.get_state()
        state = {
            "step": step,
            "param_groups": groups,
            "rng": {
                "python": _jsonable_python_rng(random.getstate()),
                "numpy": [np_state[0], np_state[1].tolist(), *(x for x in np_state[2:])],
            },
            **extra,
        }
        (tmp / "state.json").write_text(json.dumps(state, indent=1) + "\n")
        _fsync_tree(tmp)
        swap_dir(tmp, final)  # re-saving a step (a resumed run stopped at once) replaces it
        fd = os.open(root, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    for _, old in checkpoint_dirs(out)[keep:]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def _jsonable_python_rng(state: tuple) -> list:
    version, internal, gauss = state
    return [version, list(internal), gauss]


def _optimizer_tensors(optimizer: torch.optim.Optimizer, names: list[list[str]]) -> tuple[dict, list]:
    """AdamW state keyed by parameter name; hyper-parameters (JSON) per group, without param indices."""
    sd = optimizer.state_dict()
    tensors: dict[str, Tensor] = {}
    groups = []
    flat_names = [n for group in names for n in group]
    for index, state in sd["state"].items():
        for key, value in state.items():
            t = value if isinstance(value, Tensor) else torch.tensor(value)
            tensors[f"state.{flat_names[index]}.{key}"] = t.detach().cpu().contiguous().clone()
    for group, group_names in zip(sd["param_groups"], names, strict=True):
        hyper = {k: v for k, v in group.items() if k != "params"}
        groups.append(
            {"params": group_names, **{k: list(v) if isinstance(v, tuple) else v for k, v in hyper.items()}}
        )
    return tensors, groups


def load_train_state(
    path: Path, modules: dict[str, nn.Module], optimizer: torch.optim.Optimizer, names: list[list[str]]
) -> dict:
    """Restore modules, optimizer and RNGs from one checkpoint folder; returns its state.json."""
    state = json.loads((path / "state.json").read_text())
    load_checkpoint(path / "weights", modules)
    tensors = load_file(path / "optimizer.safetensors")
    saved_groups = state["param_groups"]
    if [g["params"] for g in saved_groups] != names:
        raise CheckpointError(f"{path}: optimizer groups hold other parameters than this run trains")
    flat_names = [n for group in names for n in group]
    opt_state: dict[int, dict[str, Tensor]] = {}
    for index, name in enumerate(flat_names):
        prefix = f"state.{name}."
        entries = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
        if entries:
            opt_state[index] = entries
    param_groups = []
    start = 0
    for group in saved_groups:
        n = len(group["params"])
        hyper = {k: tuple(v) if k == "betas" else v for k, v in group.items() if k != "params"}
        param_groups.append({**hyper, "params": list(range(start, start + n))})
        start += n
    optimizer.load_state_dict({"state": opt_state, "param_groups": param_groups})
    torch.set_rng_state(tensors["rng.torch"])
    if torch.cuda.is_available() and "rng.cuda" in tensors:
        torch.cuda.set_rng_state(tensors["rng.cuda"])
    version, internal, gauss = state["rng"]["python"]
    random.setstate((version, tuple(internal), gauss))
    np_name, np_keys, *np_rest = state["rng"]["numpy"]
    np.random.set_state((np_name, np.asarray(np_keys, dtype=np.uint32), *np_rest))
    return state


# ---------------------------------------------------------------------------------------------
# Stopping on signals


class StopFlag:
    """SIGINT/SIGTERM ask the loop to save and stop after the current micro-batch; a second signal
    aborts at once (KeyboardInterrupt / the default SIGTERM action)."""

    def __init__(self) -> None:
        self.signum: int | None = None

    def _handle(self, signum: int, frame) -> None:  # noqa: ARG002 (signal API)
        if self.signum is not None:
            signal.signal(signum, signal.SIG_DFL)
            signal.raise_signal(signum)
            return
        self.signum = signum
        print(
            f"\n{signal.Signals(signum).name}: saving a checkpoint and stopping (send it again to abort)",
            file=sys.stderr,
            flush=True,
        )

    @contextlib.contextmanager
    def installed(self) -> Iterator[StopFlag]:
        previous = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield self
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)


def _any_rank(flag: bool, ctx: DistContext) -> bool:
    if not ctx.distributed:
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=ctx.device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


# ---------------------------------------------------------------------------------------------
# Metrics


def append_metrics(out: Path, record: dict) -> None:
    with (out / METRICS_FILE).open("a", encoding="utf-8") as f:
        f.write(json.dumps(record) + "\n")


def _truncate_metrics(out: Path, stage: str, after_step: int) -> None:
    """Drop a stage's records of steps after ``after_step`` (they are redone after a resume)."""
    path = out / METRICS_FILE
    if not path.is_file():
        return
    kept = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line torn by a kill
        if record.get("stage") == stage and record.get("step", 0) > after_step:
            continue
        kept.append(line)
    atomic_write_text(path, "".join(k + "\n" for k in kept))


# ---------------------------------------------------------------------------------------------
# The loop


def _flat_all_reduce(params: list[nn.Parameter], ctx: DistContext) -> None:
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    offset = 0
    for p in params:
        n = p.numel()
        p.grad = flat[offset : offset + n].view_as(p).clone()
        offset += n


def _reduce_parts(parts: dict[str, float], ctx: DistContext) -> dict[str, float]:
    if not ctx.distributed:
        return parts
    keys = sorted(parts)
    t = torch.tensor([parts[k] for k in keys], dtype=torch.float64, device=ctx.device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return dict(zip(keys, t.tolist(), strict=True))


def check_run_matches(out: Path, run: dict) -> None:
    """``OUT/run.json`` must describe the same run (stage, config, data, init, seed) to resume it."""
    path = out / RUN_FILE
    if not path.is_file():
        return
    saved = json.loads(path.read_text())
    diffs = [k for k in sorted(set(saved) | set(run)) if saved.get(k) != run.get(k)]
    if diffs:
        raise SystemExit(
            f"{out}: holds a run that differs in {diffs}; resume with the same arguments or use another --out"
        )


def run_training(
    stage: TrainableStage,
    loop: LoopConfig,
    optim: OptimConfig,
    out: Path,
    seed: int,
    ctx: DistContext,
    resume: bool,
    run: dict,
    on_snapshot: Callable[[int], None] | None = None,
) -> TrainResult:
    """Train ``stage`` to its planned number of optimizer steps (or until a signal). Rank 0 writes
    ``OUT/run.json``, checkpoints and ``OUT/metrics.jsonl``, and calls ``on_snapshot(step)`` after the
    checkpoints of every ``loop.snapshot_every`` steps but the last (the caller exports that one)."""
    out.mkdir(parents=True, exist_ok=True)
    steps = total_steps(stage.num_items, loop.epochs, loop.global_batch, loop.steps)
    if loop.global_batch % (ctx.world_size * loop.micro_batch):
        raise SystemExit(
            f"loop.global_batch={loop.global_batch} must be a multiple of processes ({ctx.world_size}) x "
            f"micro_batch ({loop.micro_batch})"
        )
    run = {**run, "total_steps": steps, "global_batch": loop.global_batch}

    groups = stage.param_groups()
    names = [[n for n, _ in g.params] for g in groups]
    params = [p for g in groups for _, p in g.params]
    if len({id(p) for p in params}) != len(params):
        raise ValueError(f"{stage.name}: a parameter appears in two optimizer groups")
    optimizer = torch.optim.AdamW(
        [{"params": [p for _, p in g.params], "lr": g.lr, "weight_decay": g.weight_decay} for g in groups],
        betas=optim.betas,
    )
    peak_lrs = [g.lr for g in groups]
    modules = stage.state_modules()

    start_step = 0
    existing = checkpoint_dirs(out)
    if existing and not resume:
        raise SystemExit(
            f"{out}: already holds checkpoints (step {existing[0][0]}); pass --resume to continue, "
            "or choose another --out"
        )
    unreadable: list[Path] = []
    if resume:
        check_run_matches(out, run)
        for step_done, path in existing:
            try:
                load_train_state(path, modules, optimizer, names)
            except (CheckpointError, OSError, ValueError, KeyError, RuntimeError) as e:
                if ctx.is_main:
                    print(f"skipping unreadable checkpoint {path}: {e}", file=sys.stderr)
                unreadable.append(path)
                continue
            start_step = step_done
            if ctx.is_main:
                print(f"resuming {stage.name} from {path} (step {step_done} of {steps})", file=sys.stderr)
            break
    barrier(ctx)  # every process has read the checkpoints before rank 0 tidies them
    if ctx.is_main:
        _tidy_state_dir(out, unreadable)
        (out / RUN_FILE).write_text(json.dumps(run, indent=2) + "\n")
        _truncate_metrics(out, stage.name, start_step)
    _broadcast_state(modules, ctx)
    barrier(ctx)

    stop = StopFlag()
    done = start_step
    ran_samples, ran_time = 0, 0.0
    per_rank = loop.global_batch // ctx.world_size
    progress = tqdm(
        total=steps,
        initial=start_step,
        desc=stage.name,
        unit="step",
        disable=not ctx.is_main,
        dynamic_ncols=True,
    )
    interrupted = False
    with stop.installed():
        for step in range(start_step, steps):
            t0 = time.perf_counter()
            factor = lr_factor(step, steps, optim)
            for group, peak in zip(optimizer.param_groups, peak_lrs, strict=True):
                group["lr"] = peak * factor
            stage.train_mode()
            optimizer.zero_grad(set_to_none=True)
            mine = shard(
                global_batch(step, stage.num_items, loop.global_batch, seed), ctx.rank, ctx.world_size
            )
            parts: dict[str, float] = {}
            for i in range(0, per_rank, loop.micro_batch):
                micro = mine[i : i + loop.micro_batch]
                torch.manual_seed(sample_seed(seed, stage.name, micro[0].position))
                result = stage.loss(micro)
                (result.total / loop.global_batch).backward()
                for k, v in result.parts.items():
                    parts[k] = parts.get(k, 0.0) + v
                if _any_rank(stop.signum is not None, ctx):
                    interrupted = True
                    break
            if interrupted:
                optimizer.zero_grad(set_to_none=True)  # the step is redone after --resume
                break
            if ctx.distributed:
                _flat_all_reduce(params, ctx)
            grad_norm = None  # before clipping; only measured when clipping
            if optim.grad_clip is not None:
                grad_norm = float(torch.nn.utils.clip_grad_norm_(params, optim.grad_clip))
            optimizer.step()
            done = step + 1
            parts = _reduce_parts(parts, ctx)
            dt = time.perf_counter() - t0
            ran_samples += loop.global_batch
            ran_time += dt
            means = {k: v / loop.global_batch for k, v in parts.items()}
            if ctx.is_main:
                progress.update(1)
                progress.set_postfix(
                    loss=f"{means.get('loss', float('nan')):.4f}", sps=f"{loop.global_batch / dt:.2f}"
                )
                if done % loop.log_every == 0 or done == steps:
                    append_metrics(
                        out,
                        {
                            "stage": stage.name,
                            "step": done,
                            "epoch": done * loop.global_batch / stage.num_items,
                            **means,
                            "lr": [g["lr"] for g in optimizer.param_groups],
                            "grad_norm": grad_norm,
                            "samples_per_s": loop.global_batch / dt,
                            "step_s": dt,
                            "time": time.time(),
                        },
                    )
            if done % loop.checkpoint_every == 0 or done == steps:
                _save(out, done, modules, optimizer, names, loop, ctx, steps)
                snapshot = loop.snapshot_every is not None and done % loop.snapshot_every == 0
                if snapshot and done < steps and on_snapshot is not None and ctx.is_main:
                    on_snapshot(done)
    progress.close()
    if interrupted:
        _save(out, done, modules, optimizer, names, loop, ctx, steps)
        if ctx.is_main:
            print(f"{stage.name}: stopped at step {done} of {steps}; --resume continues", file=sys.stderr)
    return TrainResult(
        steps_done=done,
        total_steps=steps,
        interrupted=interrupted,
        signum=stop.signum,
        samples_per_s=ran_samples / ran_time if ran_time > 0 else float("nan"),
    )


def _save(out, step, modules, optimizer, names, loop, ctx, steps) -> None:
    existing = checkpoint_dirs(out)
    if ctx.is_main and not (existing and existing[0][0] == step):  # an interrupt right after a save
        save_train_state(out, step, modules, optimizer, names, loop.keep_checkpoints, {"total_steps": steps})
    barrier(ctx)


def _tidy_state_dir(out: Path, unreadable: list[Path]) -> None:
    """Remove the temp folders of interrupted writes; set unreadable checkpoints aside (renamed, not
    deleted) so they neither shadow good ones nor count towards ``keep_checkpoints``."""
    root = out / STATE_DIR
    if not root.is_dir():
        return
    # staging_dir's ".step-N.tmp-*" and swap_dir's ".step-N.old-*", and ".tmp-*" of older versions.
    for pattern in (".*.tmp-*", ".*.old-*", ".tmp-*"):
        for path in root.glob(pattern):
            shutil.rmtree(path, ignore_errors=True)
    for path in unreadable:
        os.replace(path, root / f".unreadable-{path.name}-{int(time.time())}")


def _broadcast_state(modules: dict[str, nn.Module], ctx: DistContext) -> None:
    """Rank 0's weights to every process (they are built from the same seed; this makes it certain)."""
    if not ctx.distributed:
        return
    for module in modules.values():
        for tensor in module.state_dict().values():
            dist.broadcast(tensor, src=0)
