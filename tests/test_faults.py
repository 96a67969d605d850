"""Faults at start and during training. The server refuses to start on a missing or corrupt checkpoint,
a missing LLM wheel or an unreadable dataroot with exactly one line on stderr saying what to fix (no
traceback). Real training processes killed with SIGKILL at seeded random moments (after a step,
inside a checkpoint write, inside the final export) resume with --resume to the weights of an
uninterrupted run, with every step logged once and no temporary files left."""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from test_session import TinySplit, write_tiny_checkpoint, write_tiny_split

import serve
from model.data.world.__main__ import main as generate_main
from model.lm.llm import SMOLLM2_PACKAGE
from model.train.__main__ import main as train_main
from model.train.loop import STATE_DIR

REPO = Path(__file__).resolve().parents[1]


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE", "PYTHONPATH": str(REPO)}


@pytest.fixture(scope="module")
def split(tmp_path_factory) -> TinySplit:
    return write_tiny_split(tmp_path_factory.mktemp("faults_split"), scenes=1, samples_per_scene=2)


@pytest.fixture(scope="module")
def good_checkpoint(tmp_path_factory) -> Path:
    return write_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "good")


def corrupt_copy(good: Path, where: Path, damage: Callable[[Path], None]) -> Path:
    shutil.copytree(good, where)
    damage(where)
    return where


def truncate_weights(d: Path) -> None:
    weights = d / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])


def truncate_weights_and_fix_hash(d: Path) -> None:
    """Torn weights whose recorded sha256 matches: the safetensors parser itself must refuse them."""
    truncate_weights(d)
    meta = json.loads((d / "config.json").read_text())
    meta["weights_sha256"] = hashlib.sha256((d / "model.safetensors").read_bytes()).hexdigest()
    (d / "config.json").write_text(json.dumps(meta))


def garbage_config(d: Path) -> None:
    (d / "config.json").write_bytes(b'{"format": "bevlm-checkpoint", \xff\xfe')


def config_without_llm_name(d: Path) -> None:
    meta = json.loads((d / "config.json").read_text())
    meta["llm"] = {}
    (d / "config.json").write_text(json.dumps(meta))


def config_with_bad_model(d: Path) -> None:
    meta = json.loads((d / "config.json").read_text())
    meta["config"]["model"]["encoder"]["channels"] = "wide"
    (d / "config.json").write_text(json.dumps(meta))


def run_serve(argv: list[str], capfd) -> tuple[int, list[str]]:
    """serve.main in this process, with everything written to fd 2 (C libraries and warnings too)."""
    code = serve.main(argv)
    return code, capfd.readouterr().err.splitlines()


def assert_one_line(code: int, err: list[str], *needles: str) -> None:
    assert code == serve.EXIT_USAGE, err
    assert len(err) == 1, err
    assert err[0].startswith("error: ") and "Traceback" not in err[0], err
    for needle in needles:
        assert needle in err[0], (needle, err[0])


# ---------------------------------------------------------------------------------------------
# Start-up faults


@pytest.mark.parametrize(
    ("damage", "needles"),
    [
        (truncate_weights, ["--baseline", "model.safetensors", "do not match the sha256"]),
        (truncate_weights_and_fix_hash, ["--baseline", "not a valid safetensors file"]),
        (garbage_config, ["--baseline", "config.json", "cannot read checkpoint config"]),
        (config_without_llm_name, ["--baseline", "'llm' must be null or"]),
        (config_with_bad_model, ["--baseline", "channels"]),
    ],
    ids=["truncated", "truncated-hash-fixed", "garbage-config", "llm-ref", "bad-model-config"],
)
def test_corrupt_checkpoint_refuses_to_start(split, good_checkpoint, tmp_path, capfd, damage, needles):
    bad = corrupt_copy(good_checkpoint, tmp_path / "bad", damage)
    argv = ["--dataroot", str(split.paths.dataroot), "--llm", "tiny",
            "--baseline", str(bad), "--distilled", str(good_checkpoint)]  # fmt: skip
    assert_one_line(*run_serve(argv, capfd), *needles)


def test_missing_checkpoint_dir_refuses_to_start(split, good_checkpoint, tmp_path, capfd):
    argv = ["--dataroot", str(split.paths.dataroot), "--llm", "tiny",
            "--baseline", str(good_checkpoint), "--distilled", str(tmp_path / "typo")]  # fmt: skip
    assert_one_line(*run_serve(argv, capfd), "--distilled", "typo", "no such checkpoint directory")


def test_missing_default_checkpoint_refuses_to_start(split, good_checkpoint, tmp_path, capfd, monkeypatch):
    """Not only a typed path: a deleted shipped checkpoint is refused too (no random-weight viewer)."""
    monkeypatch.setattr(serve, "DEFAULT_DISTILLED", tmp_path / "checkpoints" / "distilled")
    argv = ["--dataroot", str(split.paths.dataroot), "--llm", "tiny", "--baseline", str(good_checkpoint)]
    assert_one_line(*run_serve(argv, capfd), "--distilled", "no such checkpoint directory", "git checkout")


def test_missing_llm_wheel_refuses_to_start(split, good_checkpoint, monkeypatch, capfd):
    # None in sys.modules is how importlib spells "not installed": find_spec returns None for it.
    monkeypatch.setitem(sys.modules, SMOLLM2_PACKAGE, None)
    argv = ["--dataroot", str(split.paths.dataroot), "--llm", "smollm2",
            "--baseline", str(good_checkpoint), "--distilled", str(good_checkpoint)]  # fmt: skip
    assert_one_line(*run_serve(argv, capfd), "--llm smollm2", "not installed", "pip install")


def test_dataroot_that_is_a_file_refuses_to_start(split, capfd):
    a_file = split.paths.dataroot / split.paths.version / "sample.json"
    assert_one_line(*run_serve(["--dataroot", str(a_file), "--llm", "tiny"], capfd), "not a directory")


def test_corrupt_table_refuses_to_start_before_loading_the_llm(split, tmp_path, capfd):
    root = tmp_path / "data"
    shutil.copytree(split.paths.dataroot, root)
    table = root / split.paths.version / "sample.json"
    table.write_text(table.read_text()[:-20])
    # --llm smollm2 with the wheel present would take seconds to load: the data is read first.
    code, err = run_serve(["--dataroot", str(root), "--llm", "smollm2"], capfd)
    assert_one_line(code, err, "--dataroot", "sample.json", "malformed JSON")


def test_corrupt_qa_file_refuses_to_start(split, tmp_path, capfd):
    qa = tmp_path / "qa.json"
    qa.write_text('{"scene": {"key_frames": 3}}')
    code, err = run_serve(
        ["--dataroot", str(split.paths.dataroot), "--drivelm", str(qa), "--llm", "tiny"], capfd
    )
    assert_one_line(code, err, "--dataroot", "qa.json")


def test_bad_option_is_one_line(capfd):
    assert_one_line(*run_serve(["--port", "eighty"], capfd), "--port", "invalid int value")
    assert_one_line(*run_serve(["--no-such-option"], capfd), "unrecognized arguments")


def _as_nobody() -> list[str] | None:
    """A command prefix that runs as an unprivileged user (root reads through chmod 000), or None."""
    if os.geteuid() != 0:
        return []
    setpriv = shutil.which("setpriv")
    return None if setpriv is None else [setpriv, "--reuid=65534", "--regid=65534", "--clear-groups"]


# What serve.py imports before it checks the dataroot, copied for a user who may not read the checkout.
SERVE_SOURCES = ("serve.py", "app", "model")


def _interpreter_for(prefix: list[str], env: dict[str, str], cwd: Path) -> str | None:
    """This Python, or the one its venv was made from, if ``prefix``'s user can start it and import serve.

    A venv inside a checkout only root can read cannot be started by another user; the base interpreter
    can still run serve.py up to the dataroot check, which needs the standard library only."""
    base = getattr(sys, "_base_executable", sys.executable)
    for candidate in dict.fromkeys([sys.executable, base]):
        try:
            probe = subprocess.run(
                [*prefix, candidate, "-c", "import serve"], cwd=cwd, env=env, capture_output=True, timeout=60
            )
        except OSError:  # not executable for that user
            continue
        if probe.returncode == 0:
            return candidate
    return None


def test_unreadable_dataroot_refuses_to_start(split):
    prefix = _as_nobody()
    if prefix is None:
        pytest.skip("running as root without setpriv: chmod 000 does not stop root from reading")
    # Under /tmp (world-traversable) rather than pytest's private temp folder, so that the unprivileged
    # user reaches the dataroot and finds it locked. The sources go there too: the checkout itself may
    # sit in a folder only root can read (a clone under mktemp -d).
    base = Path(tempfile.mkdtemp(prefix="bevlm-unreadable-"))
    locked = base / "dataroot"
    try:
        os.chmod(base, 0o755)
        code = base / "code"
        code.mkdir()
        for name in SERVE_SOURCES:
            source = REPO / name
            if source.is_dir():
                shutil.copytree(source, code / name, ignore=shutil.ignore_patterns("__pycache__"))
            else:
                shutil.copy2(source, code / name)
        for path in code.rglob("*"):  # a checkout cloned under umask 077 would copy as owner-only
            path.chmod(0o755 if path.is_dir() else 0o644)
        env = {**_env(), "PYTHONPATH": str(code), "PYTHONDONTWRITEBYTECODE": "1", "HOME": str(base)}
        python = _interpreter_for(prefix, env, base)
        if python is None:
            pytest.skip(f"the unprivileged user can start neither {sys.executable} nor its base interpreter")
        shutil.copytree(split.paths.dataroot, locked)
        os.chmod(locked, 0)
        proc = subprocess.run(
            [*prefix, python, str(code / "serve.py"), "--dataroot", str(locked), "--llm", "tiny"],
            cwd=base,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
    finally:
        if locked.exists():
            os.chmod(locked, 0o755)
        shutil.rmtree(base)
    err = proc.stderr.splitlines()
    assert_one_line(proc.returncode, err, "--dataroot", "not readable", "permissions")


def test_the_real_entry_point_exits_2_with_one_line(split, good_checkpoint, tmp_path):
    bad = corrupt_copy(good_checkpoint, tmp_path / "bad", truncate_weights)
    proc = subprocess.run(
        [sys.executable, str(REPO / "serve.py"), "--dataroot", str(split.paths.dataroot), "--llm", "tiny",
         "--baseline", str(good_checkpoint), "--distilled", str(bad)],
        cwd=REPO, env=_env(), capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert_one_line(proc.returncode, proc.stderr.splitlines(), "--distilled", "sha256")


# ---------------------------------------------------------------------------------------------
# Training killed at random moments

STEPS = 6
# A checkpoint after every step, so that writes (and the pruning of old ones) are frequent moments.
TRAIN_CONFIG = {"detect": {"loop": {"checkpoint_every": 1}}}


@pytest.fixture(scope="module")
def world_split(tmp_path_factory) -> Path:
    """One 3-second generated scene (6 key frames) at camera scale 0.1, as the training tests use."""
    out = tmp_path_factory.mktemp("train_split")
    args = ["--out", str(out), "--split", "train", "--scenes", "1", "--seed", "0", "--scale", "0.1"]
    assert generate_main([*args, "--seconds", "3", "--workers", "1", "--quiet"]) == 0
    return out


def train_args(data: Path, out: Path, config: Path) -> list[str]:
    return ["detect", "--preset", "tiny", "--data", str(data), "--out", str(out), "--steps", str(STEPS),
            "--config", str(config)]  # fmt: skip


def metric_steps(out: Path) -> list[int]:
    path = out / "metrics.jsonl"
    if not path.is_file():
        return []
    steps = []
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line torn by the kill
        if record.get("stage") == "detect" and "event" not in record:
            steps.append(record["step"])
    return steps


def has_entry(folder: Path, prefix: str) -> bool:
    try:
        return any(entry.name.startswith(prefix) for entry in os.scandir(folder))
    except FileNotFoundError:
        return False


@dataclass
class Trial:
    """One training process and the moment to kill it at."""

    name: str
    out: Path
    moment: Callable[[], bool]
    proc: subprocess.Popen
    killed: bool = False


def kill_at_moments(trials: list[Trial], timeout: float = 240.0) -> None:
    """SIGKILL each trial's process at a moment where its ``moment()`` holds (unless it ends first).

    The processes run side by side. A process is frozen (SIGSTOP) when its moment is seen and killed only
    if the moment still holds, so a short window (a checkpoint being written) is hit while it is open."""
    deadline = time.monotonic() + timeout
    pending = list(trials)
    while pending:
        assert time.monotonic() < deadline, f"moments never came: {[t.name for t in pending]}"
        for trial in list(pending):
            if trial.proc.poll() is not None:
                pending.remove(trial)
            elif trial.moment():
                os.kill(trial.proc.pid, signal.SIGSTOP)
                if trial.moment():
                    trial.proc.kill()
                    trial.proc.wait()
                    trial.killed = True
                    pending.remove(trial)
                else:
                    os.kill(trial.proc.pid, signal.SIGCONT)
        time.sleep(0.001)


def after(delay: float) -> Callable[[], bool]:
    """A moment ``delay`` seconds after the first time it is asked about."""
    start: list[float] = []

    def moment() -> bool:
        if not start:
            start.append(time.monotonic())
        return time.monotonic() - start[0] >= delay

    return moment


def test_training_killed_at_random_moments_resumes_to_the_same_weights(world_split, tmp_path, capsys):
    config = tmp_path / "train.json"
    config.write_text(json.dumps(TRAIN_CONFIG))
    rng = random.Random(7)
    k_step, k_write, step_delay = rng.randint(1, STEPS - 2), rng.randint(1, STEPS - 2), rng.uniform(0, 0.2)

    def moment_for(name: str, out: Path) -> Callable[[], bool]:
        if name == "step":  # a random time after a random step was logged
            later = after(step_delay)
            return lambda: len(metric_steps(out)) >= k_step and later()
        if name == "checkpoint-write":  # inside a checkpoint write (its temp folder), after a random step
            return lambda: len(metric_steps(out)) >= k_write and has_entry(out / STATE_DIR, ".step-")
        return lambda: has_entry(out, ".export.tmp-")  # inside the export of the final artifact

    trials = []
    for name in ("step", "checkpoint-write", "export"):
        out = tmp_path / name
        proc = subprocess.Popen(
            [sys.executable, "-m", "model.train", *train_args(world_split, out, config)],
            cwd=REPO, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        trials.append(Trial(name, out, moment_for(name, out), proc))
    # Watched while the reference trains beside them: a trial that ended unwatched would miss its moment.
    watcher = threading.Thread(target=kill_at_moments, args=(trials,), daemon=True)
    watcher.start()
    assert train_main(train_args(world_split, tmp_path / "straight", config)) == 0
    expected = load_file(tmp_path / "straight" / "model.safetensors")
    watcher.join()

    for trial in trials:
        name, out = trial.name, trial.out
        assert trial.killed, f"{name}: the run ended before its moment came"
        if name == "checkpoint-write":
            assert has_entry(out / STATE_DIR, ".step-")  # the torn write is really there
        if name == "export":
            assert has_entry(out, ".export.tmp-")
        assert train_main([*train_args(world_split, out, config), "--resume"]) == 0, name
        capsys.readouterr()
        assert metric_steps(out) == list(range(1, STEPS + 1)), (name, metric_steps(out))  # none lost or twice
        assert not (out / STATE_DIR).exists(), name  # finished: only the artifact is kept
        leftovers = [p.name for p in out.iterdir() if p.name.startswith(".")]
        assert not leftovers, (name, leftovers)
        got = load_file(out / "model.safetensors")
        assert got.keys() == expected.keys(), name
        for key in expected:
            torch.testing.assert_close(got[key], expected[key], rtol=0, atol=1e-6, msg=f"{name}: {key}")
