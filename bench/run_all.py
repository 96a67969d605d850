"""Run every benchmark in bench/, each in its own process, and write bench/RESULTS.md.

    .venv/bin/python bench/run_all.py [--quick] [--only NAME ...] [--repeats N] [--out PATH]

Each bench script is started as a subprocess with ``--json-out`` and its own repeat option (the default
count below, or ``--repeats``); its JSON object becomes a section of the report. A bench that crashes
or times out becomes a row with its error tail, a script that is not there a "skipped: not found" row,
so one bench cannot lose the others' figures. The report starts with the machine (CPU, cores, RAM,
torch, load average before and after, date, git commit), then a summary of the headline figures, then
every figure of every bench.

``--quick`` is a smoke test: one repeat and tiny sizes, written by default to a file in the temporary
folder so that it never replaces the real bench/RESULTS.md. Its figures say that the benches run, not
how fast.
"""

from __future__ import annotations

import os

# Inherited by every bench process; read when torch loads its OpenMP runtime (see bench/qa_latency.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import datetime  # noqa: E402
import enum  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import shlex  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
BENCH_DIR = REPO / "bench"
DEFAULT_OUT = BENCH_DIR / "RESULTS.md"
ERROR_TAIL_LINES = 25

# ---------------------------------------------------------------------------------------------
# What is run


@dataclasses.dataclass(frozen=True)
class Headline:
    """One figure of a bench's JSON shown in the summary."""

    label: str
    path: tuple[str, ...]  # keys into the bench's JSON object
    unit: str
    # Non-empty for a ratio of two timings taken side by side in one run of the bench: what was timed
    # against what. Such a ratio is not a quotient of figures from different runs or machines.
    side_by_side: str = ""


@dataclasses.dataclass(frozen=True)
class Bench:
    name: str
    script: str  # file name in bench/
    args: tuple[str, ...]  # a full run
    quick_args: tuple[str, ...]  # a --quick run
    repeats_flag: str | None  # the script's option for the number of timed repeats
    repeats: int  # its count in a full run (--quick: 1)
    medians: str  # what the figures are medians of, with {repeats}
    timeout_s: int
    headlines: tuple[Headline, ...] = ()


BENCHES: tuple[Bench, ...] = (
    Bench(
        name="datagen",
        script="datagen.py",
        args=(),
        quick_args=("--scenes", "1", "--seconds", "2"),
        repeats_flag="--repeats",
        repeats=3,
        medians="`wall_s` and `cpu_s` are medians of {repeats} generations of the whole split "
        "(each in `wall_s_runs`); `per_frame_s` means over 3 warm key frames",
        timeout_s=1200,
        headlines=(
            Headline("demo split, wall", ("wall_s",), "s"),
            Headline("demo split, CPU (process + workers)", ("cpu_s",), "s"),
            Headline("images written", ("images_per_s",), "images/s"),
        ),
    ),
    Bench(
        name="render",
        script="render.py",
        args=(),
        quick_args=("--frames", "1"),
        repeats_flag="--repeats",
        repeats=3,
        medians="medians of {repeats} timed passes over the frames",
        timeout_s=600,
        headlines=(
            Headline("cameras 800x450, one core", ("images_per_cpu_s_800x450",), "images per CPU s"),
            Headline("cameras 800x450, wall", ("images_per_s_800x450",), "images/s"),
            Headline("LIDAR, one core", ("lidar_sweeps_per_cpu_s",), "sweeps per CPU s"),
        ),
    ),
    Bench(
        name="qa_latency",
        script="qa_latency.py",
        args=(),
        quick_args=("--skip-2500", "--max-new-tokens", "4"),
        repeats_flag="--repeats",
        repeats=3,
        medians="every time is the median of {repeats} runs after one warm-up of its path",
        timeout_s=1800,
        headlines=(
            Headline("first answer (encode + prefill + answer)", ("first_answer_s",), "s"),
            Headline("follow-up on the cached BEV prefix", ("followup_answer_s",), "s"),
            Headline("follow-up re-prefilling the BEV tokens", ("reprefill_answer_s",), "s"),
            Headline(
                "prefix-cache speed-up, 625 BEV tokens",
                ("cache_speedup",),
                "x",
                "`reprefill_answer_s` / `followup_answer_s`: the same question answered on the cached "
                "BEV prefix and by re-prefilling the 625 BEV tokens, timed one after the other in one "
                "process",
            ),
            Headline(
                "prefix-cache speed-up, 2,500 BEV tokens",
                ("cache_speedup_2500",),
                "x",
                "`reprefill_2500_s` / `followup_2500_s`: as above with 2,500 BEV tokens, in the same process",
            ),
            Headline("decode, 4-bit linears (the default)", ("decode_tokens_per_s",), "tokens/s"),
            Headline("decode, fp32 (the reference)", ("decode_fp32_tokens_per_s",), "tokens/s"),
            Headline(
                "decode speed-up of the 4-bit path",
                ("decode_speedup_vs_fp32",),
                "x",
                "`decode_tokens_per_s` / `decode_fp32_tokens_per_s`: the same follow-up decoded on SmolLM2's "
                "4-bit linears and on its fp32 weights, one after the other in one process",
            ),
            Headline(
                "decode, torch's int4 kernel on the same weights",
                ("decode_int4pack_tokens_per_s",),
                "tokens/s",
            ),
            Headline(
                "decode speed-up of the C kernel over torch's int4",
                ("decode_speedup_vs_int4pack",),
                "x",
                "`decode_tokens_per_s` / `decode_int4pack_tokens_per_s`: the same follow-up on the same "
                "4-bit weights, model/lm/q4_kernel.c against torch's int4pack, in turns in one process",
            ),
            Headline("decode bandwidth bound, 4-bit path", ("bandwidth_bound_tokens_per_s",), "tokens/s"),
            Headline("greedy answers equal to the fp32 path", ("answers_equal_fp32_share",), "share"),
            Headline("the same without that recheck", ("answers_equal_fp32_share_no_recheck",), "share"),
            Headline("decoding steps decided again on fp32", ("recheck_share",), "share"),
            Headline("llama.cpp decode, same GGUF and threads", ("llamacpp_tokens_per_s",), "tokens/s"),
            Headline("prefill 625 BEV tokens, default path", ("prefill_bev_625_s",), "s"),
            Headline("prefill 625 BEV tokens, fp32 path", ("prefill_bev_625_fp32_s",), "s"),
        ),
    ),
    Bench(
        name="overlays",
        script="overlays.py",
        args=(),
        quick_args=("--repeats", "2"),
        repeats_flag="--devkit-repeats",
        repeats=3,
        medians="ours: medians of `--repeats` runs (default 20); devkit: the median of {repeats} runs "
        "after a warm-up",
        timeout_s=1200,
        headlines=(
            Headline("ours: decode + boxes, six cameras", ("ours", "decode_and_boxes_ms"), "ms"),
            Headline("ours: boxes + heatmap, six cameras", ("ours", "boxes_and_heatmap_ms"), "ms"),
            Headline("devkit render_sample_data, six cameras", ("devkit", "render_sample_data_ms"), "ms"),
            Headline(
                "speed-up vs nuscenes-devkit",
                ("speedup_vs_devkit",),
                "x",
                "devkit `render_sample_data_ms` / our `decode_and_boxes_ms`: the same six JPEGs and 40 "
                "boxes, written once and rendered by both in one run (the devkit in .venv-devkit)",
            ),
        ),
    ),
    Bench(
        name="viewer",
        script="viewer.py",
        # The devkit comparison is the overlays bench; the viewer's copy of it would only repeat it.
        args=("--skip-overlays",),
        quick_args=("--skip-overlays", "--switches", "2", "--replays", "1"),
        repeats_flag="--questions",
        repeats=3,
        medians="sample switches: medians over `--switches` samples (cold, default 10) and two passes "
        "over them (warm); follow-ups: medians of {repeats} questions; first answers are single timings",
        timeout_s=1200,
        headlines=(
            Headline("sample switch, warm", ("sample_switch_ms", "warm_median"), "ms"),
            Headline("sample switch, cold", ("sample_switch_ms", "cold_median"), "ms"),
            Headline("sample switch, world shown", ("sample_switch_ms", "with_world_median"), "ms"),
            Headline(
                "question -> answer + heatmap, first",
                ("question_ms", "sample_0", "first_answer_and_heatmap_ms"),
                "ms",
            ),
            Headline(
                "question -> answer + heatmap, follow-up",
                ("question_ms", "sample_0", "follow_up_answer_and_heatmap_median_ms"),
                "ms",
            ),
            Headline("rollout map after an answer", ("maps_s", "rollout_s"), "s"),
            Headline("relevancy map after an answer", ("maps_s", "relevancy_s"), "s"),
            Headline("answer-token switch", ("maps_s", "token_switch_s"), "s"),
            Headline("faithfulness after an answer", ("maps_s", "faithfulness_s"), "s"),
            Headline("counterfactual round trip", ("counterfactual_s", "median_s"), "s"),
            Headline("closed-loop replay, both planners", ("closed_loop_replay_s", "median_s"), "s"),
        ),
    ),
    Bench(
        name="train_speed",
        script="train_speed.py",
        args=(),
        quick_args=("--preset", "tiny"),
        repeats_flag="--samples",
        repeats=3,
        medians="per stage, the median of {repeats} timed samples after a warm-up",
        timeout_s=3600,
        headlines=(
            Headline("detect", ("stages", "detect", "samples_per_s"), "samples/s"),
            Headline("align", ("stages", "align", "samples_per_s"), "samples/s"),
            Headline("distill", ("stages", "distill", "samples_per_s"), "samples/s"),
            Headline("plan", ("stages", "plan", "samples_per_s"), "samples/s"),
            Headline("estimated full training", ("estimated_wall_h",), "h"),
        ),
    ),
    Bench(
        name="concurrency",
        script="concurrency.py",
        # 8 clients x 20 questions on SmolLM2 is ~160 serialized answers (minutes): one run, whose
        # latency percentiles are over its answers.
        args=("--clients", "8", "--questions", "20"),
        quick_args=("--clients", "2", "--questions", "2"),
        repeats_flag=None,
        repeats=1,
        medians="one run of 8 clients x 20 questions; p50/p95 over its answers",
        headlines=(
            Headline("answer p50", ("answer_latency_s", "p50"), "s"),
            Headline("answer p95", ("answer_latency_s", "p95"), "s"),
            Headline("with busy retries p95", ("latency_with_retries_s", "p95"), "s"),
            Headline("throughput", ("answers_per_s",), "answers/s"),
        ),
        timeout_s=1800,
    ),
    Bench(
        name="soak",
        script="soak.py",
        # A short soak, so that the report says the server holds up over minutes of use; the 30-minute
        # one is `python bench/soak.py` on its own. `duration_s` says how long it ran.
        args=("--minutes", "10", "--window-minutes", "2", "--warmup-minutes", "2"),
        quick_args=("--minutes", "1", "--window-minutes", "0.5", "--warmup-minutes", "0.25"),
        repeats_flag=None,
        repeats=1,
        medians="one soak of `duration_s` seconds against serve.py (SmolLM2, shipped checkpoints, 4 "
        "websocket tabs); p50/p95 per window over its answers",
        headlines=(
            Headline("soak length", ("duration_s",), "s"),
            Headline("answers", ("answers",), "answers"),
            Headline("lost", ("lost",), "answers"),
            Headline("swapped", ("swapped",), "answers"),
            Headline("RSS growth after warm-up", ("rss_mb", "growth_after_warmup"), "MB"),
            Headline("p95 last window / first", ("p95_last_over_first",), "x"),
        ),
        timeout_s=3600,
    ),
)


# ---------------------------------------------------------------------------------------------
# What comes back


class Status(enum.Enum):
    OK = "ok"
    FAILED = "failed"
    SKIPPED = "skipped"


@dataclasses.dataclass(frozen=True)
class BenchResult:
    bench: Bench
    status: Status
    command: str  # as run, for the report
    figures: dict | None  # the bench's JSON object (a failed bench may still have written one)
    repeats: int
    wall_s: float
    load_before: tuple[float, float, float]
    load_after: tuple[float, float, float]
    message: str = ""  # skipped: why; failed: the exit status or timeout and the output's tail


@dataclasses.dataclass(frozen=True)
class Machine:
    cpu_model: str
    logical_cores: int
    usable_cores: int  # this process's CPU affinity
    ram_gib: float
    python: str
    torch: str
    torch_threads: int  # torch's default in a fresh process; each bench reports the threads it set
    omp_wait_policy: str
    date_utc: str
    git_commit: str
    load_before: tuple[float, float, float]
    load_after: tuple[float, float, float]
    total_wall_s: float


def run_bench(bench: Bench, repeats: int, quick: bool, bench_dir: Path = BENCH_DIR) -> BenchResult:
    """Run one bench script in its own process and collect its JSON."""
    script = bench_dir / bench.script
    load_before = os.getloadavg()
    if not script.is_file():
        return BenchResult(
            bench=bench,
            status=Status.SKIPPED,
            command="",
            figures=None,
            repeats=repeats,
            wall_s=0.0,
            load_before=load_before,
            load_after=load_before,
            message=f"{script.name} not found",
        )
    with tempfile.TemporaryDirectory(prefix=f"bench_{bench.name}_") as tmp:
        json_path = Path(tmp) / "result.json"
        cmd = [sys.executable, str(script), *(bench.quick_args if quick else bench.args)]
        if bench.repeats_flag is not None:
            cmd += [bench.repeats_flag, str(repeats)]
        cmd += ["--json-out", str(json_path)]
        t0 = time.perf_counter()
        failure, output = _run(cmd, bench.timeout_s)
        wall_s = time.perf_counter() - t0
        figures = None
        if json_path.is_file():
            try:
                figures = json.loads(json_path.read_text())
            except json.JSONDecodeError as e:
                failure = failure or f"its --json-out file is not JSON ({e})"
        elif not failure:
            failure = "it wrote no --json-out file"
    message = ""
    if failure:
        message = failure + "\n" + "\n".join(output.rstrip().splitlines()[-ERROR_TAIL_LINES:])
    return BenchResult(
        bench=bench,
        status=Status.FAILED if failure else Status.OK,
        command=shlex.join(["python", _rel(script), *cmd[2:-1], "PATH"]),
        figures=figures,
        repeats=repeats,
        wall_s=wall_s,
        load_before=load_before,
        load_after=os.getloadavg(),
        message=message,
    )


def _run(cmd: list[str], timeout_s: int) -> tuple[str, str]:
    """(failure, stdout + stderr); failure is "" when the command exited with status 0. The bench runs in
    a session of its own so that a timeout also ends its worker processes (datagen's pool, the devkit)."""
    proc = subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        stdout, stderr = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate()
        return f"timed out after {timeout_s} s", stdout + stderr
    return (f"exit status {proc.returncode}" if proc.returncode != 0 else ""), stdout + stderr


def _rel(path: Path) -> str:
    try:
        return str(path.relative_to(REPO))
    except ValueError:
        return str(path)


def machine_info(load_before: tuple[float, float, float]) -> Machine:
    """The machine as it is now; ``load_after`` and ``total_wall_s`` are filled in after the run."""
    import torch

    return Machine(
        cpu_model=_cpu_model(),
        logical_cores=os.cpu_count() or 0,
        usable_cores=len(os.sched_getaffinity(0)),
        ram_gib=round(_meminfo_kib("MemTotal") / 2**20, 1),
        python=platform.python_version(),
        torch=torch.__version__,
        torch_threads=torch.get_num_threads(),
        omp_wait_policy=os.environ["OMP_WAIT_POLICY"],
        date_utc=datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        git_commit=_git_commit(),
        load_before=load_before,
        load_after=load_before,
        total_wall_s=0.0,
    )


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _meminfo_kib(field: str) -> int:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _git_commit() -> str:
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, check=True).stdout

    try:
        commit = git("rev-parse", "--short", "HEAD").strip()
        dirty = git("status", "--porcelain", "--untracked-files=no").strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"
    return commit + (" + uncommitted changes" if dirty else "")


# ---------------------------------------------------------------------------------------------
# The report (a pure function of what came back)


def render_report(machine: Machine, results: Sequence[BenchResult], quick: bool) -> str:
    lines = ["# Benchmark results", ""]
    lines.append(
        f"Written by `python bench/run_all.py{' --quick' if quick else ''}` on {machine.date_utc}. "
        "Each bench ran in its own process, one after the other."
    )
    if quick:
        lines.append("")
        lines.append(
            "**Quick smoke run**: one repeat and tiny sizes; these figures show that the benches run, "
            "not how fast they are."
        )
    lines += ["", "## Machine", "", "| | |", "| --- | --- |"]
    lines += [
        f"| CPU | {_cell(machine.cpu_model)} |",
        f"| cores | {machine.logical_cores} logical, {machine.usable_cores} usable by this run |",
        f"| RAM | {machine.ram_gib} GiB |",
        f"| Python / torch | {machine.python} / {machine.torch}, {machine.torch_threads} threads by default, "
        f"OMP_WAIT_POLICY={machine.omp_wait_policy} |",
        f"| load average (1/5/15 min) before / after | {_load(machine.load_before)} / "
        f"{_load(machine.load_after)} |",
        f"| date | {machine.date_utc} |",
        f"| git commit | {_cell(machine.git_commit)} |",
        f"| total wall time | {machine.total_wall_s:.0f} s |",
        "",
    ]

    lines += ["## Summary", "", "| bench | figure | value | |", "| --- | --- | --- | --- |"]
    for result in results:
        if result.status is not Status.OK:
            reason = result.message.splitlines()[0] if result.message else ""
            lines.append(f"| {result.bench.name} | {result.status.value}: {_cell(reason)} | | |")
            continue
        for headline in result.bench.headlines:
            value = _lookup(result.figures, headline.path)
            mark = "side by side" if headline.side_by_side else ""
            figure = "n/a" if value is None else f"{_value(value)} {headline.unit}"
            lines.append(f"| {result.bench.name} | {_cell(headline.label)} | {figure} | {mark} |")
        if not result.bench.headlines:
            lines.append(f"| {result.bench.name} | see its section | | |")
    lines.append("")

    side_by_side = [(r, h) for r in results for h in r.bench.headlines if h.side_by_side]
    if side_by_side:
        lines += [
            "## Ratios measured side by side",
            "",
            "These ratios divide two timings taken in the same run of one bench, on the same inputs, one "
            "after the other; they are not quotients of figures from different runs.",
            "",
        ]
        lines += [f"- {r.bench.name} `{'.'.join(h.path)}`: {h.side_by_side}." for r, h in side_by_side]
        lines.append("")

    for result in results:
        lines += _bench_section(result)
    return "\n".join(lines).rstrip() + "\n"


def _bench_section(result: BenchResult) -> list[str]:
    bench = result.bench
    lines = [f"## {bench.name}", ""]
    if result.status is Status.SKIPPED:
        return lines + [f"skipped: {result.message}", ""]
    lines.append(f"`{result.command}`")
    lines.append("")
    lines.append(
        f"{result.status.value} in {result.wall_s:.0f} s; load average before / after: "
        f"{_load(result.load_before)} / {_load(result.load_after)}. "
        f"Medians: {bench.medians.format(repeats=result.repeats)}."
    )
    lines.append("")
    if result.status is Status.FAILED:
        lines += ["Error:", "", "```", result.message, "```", ""]
    if result.figures is not None:
        lines += ["| figure | value |", "| --- | --- |"]
        lines += [f"| `{key}` | {_cell(_value(value))} |" for key, value in _flatten(result.figures)]
        lines.append("")
    return lines


def _flatten(figures: dict, prefix: str = "") -> list[tuple[str, object]]:
    """(dotted key, leaf value) pairs in the JSON's order; lists stay whole."""
    out: list[tuple[str, object]] = []
    for key, value in figures.items():
        if isinstance(value, dict) and value:
            out += _flatten(value, f"{prefix}{key}.")
        else:
            out.append((f"{prefix}{key}", value))
    return out


def _lookup(figures: dict | None, path: tuple[str, ...]) -> object:
    value: object = figures
    for key in path:
        if not isinstance(value, dict) or key not in value:
            return None
        value = value[key]
    return value


def _value(value: object) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, list):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return json.dumps(value)
    return str(value)


def _cell(text: str) -> str:
    """Text safe inside a markdown table cell."""
    return text.replace("|", "\\|").replace("\n", " ")


def _load(load: tuple[float, float, float]) -> str:
    return " ".join(f"{x:.2f}" for x in load)


# ---------------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    names = [b.name for b in BENCHES]
    parser.add_argument("--quick", action="store_true", help="smoke test: one repeat, tiny sizes")
    parser.add_argument("--only", nargs="+", choices=names, metavar="NAME", help=f"a subset of {names}")
    parser.add_argument("--repeats", type=int, help="repeats of every bench (default: each bench's own)")
    parser.add_argument(
        "--out", type=Path, help=f"the report (default {_rel(DEFAULT_OUT)}; --quick: a temp file)"
    )
    args = parser.parse_args(argv)
    if args.repeats is not None and args.repeats < 1:
        parser.error("--repeats must be at least 1")
    out = args.out or (Path(tempfile.gettempdir()) / "bevlm_RESULTS_quick.md" if args.quick else DEFAULT_OUT)
    benches = [b for b in BENCHES if args.only is None or b.name in args.only]

    load_before = os.getloadavg()
    t0 = time.perf_counter()
    machine = machine_info(load_before)
    results = []
    for k, bench in enumerate(benches, 1):
        repeats = args.repeats or (1 if args.quick else bench.repeats)
        print(f"[{k}/{len(benches)}] {bench.name} ...", file=sys.stderr, flush=True)
        result = run_bench(bench, repeats, args.quick)
        print(f"    {result.status.value} in {result.wall_s:.0f} s", file=sys.stderr, flush=True)
        results.append(result)
    machine = dataclasses.replace(
        machine, load_after=os.getloadavg(), total_wall_s=round(time.perf_counter() - t0, 1)
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render_report(machine, results, args.quick))
    print(f"wrote {out}", file=sys.stderr)
    return 0 if all(r.status is not Status.FAILED for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
