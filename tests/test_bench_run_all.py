"""bench/run_all.py: the report assembled from canned bench JSON, a bench that crashes or is missing, and
one ``--quick`` end-to-end run of the cheapest bench (render)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

from run_all import BENCHES, Bench, BenchResult, Machine, Status, render_report, run_bench  # noqa: E402

BY_NAME = {b.name: b for b in BENCHES}
LOAD = (1.5, 1.25, 1.0)

MACHINE = Machine(
    cpu_model="Test CPU | 3 GHz",
    logical_cores=2,
    usable_cores=2,
    ram_gib=23.6,
    python="3.11.7",
    torch="2.13.0+cpu",
    torch_threads=2,
    omp_wait_policy="PASSIVE",
    date_utc="2026-01-02 03:04 UTC",
    git_commit="abc1234 + uncommitted changes",
    load_before=(0.25, 0.5, 0.75),
    load_after=(1.75, 1.5, 1.25),
    total_wall_s=812.0,
)

QA_FIGURES = {
    "threads": 2,
    "repeats": 3,
    "first_answer_s": 2.2512,
    "followup_answer_s": 1.2207,
    "reprefill_answer_s": 2.0631,
    "cache_speedup": 1.6901,
    "cache_speedup_2500": None,
    "decode_tokens_per_s": 17.5,
    "cpu_s": {"first_answer_s": 2.1, "cache_speedup": 1.72},
}
OVERLAY_FIGURES = {
    "boxes": 40,
    "ours": {"decode_and_boxes_ms": 20.5, "boxes_and_heatmap_ms": 31.0},
    "devkit": {"render_sample_data_ms": 348.5, "repeats": 3},
    "speedup_vs_devkit": 17.0,
}


def _ok(name: str, figures: dict, repeats: int = 3) -> BenchResult:
    return BenchResult(
        bench=BY_NAME[name],
        status=Status.OK,
        command=f"python bench/{name}.py --json-out PATH",
        figures=figures,
        repeats=repeats,
        wall_s=42.0,
        load_before=LOAD,
        load_after=LOAD,
    )


def _section(report: str, name: str) -> str:
    """The text of ``## name`` up to the next second-level heading."""
    start = report.index(f"\n## {name}\n")
    end = report.find("\n## ", start + 1)
    return report[start : end if end >= 0 else None]


def test_report_has_machine_summary_side_by_side_ratios_and_every_figure():
    results = [
        _ok("qa_latency", QA_FIGURES),
        _ok("overlays", OVERLAY_FIGURES),
        BenchResult(
            bench=BY_NAME["concurrency"],
            status=Status.SKIPPED,
            command="",
            figures=None,
            repeats=3,
            wall_s=0.0,
            load_before=LOAD,
            load_after=LOAD,
            message="concurrency.py not found",
        ),
    ]
    report = render_report(MACHINE, results, quick=False)

    machine = _section(report, "Machine")
    assert "Test CPU \\| 3 GHz" in machine  # a pipe in a value does not split the table cell
    assert "2 logical, 2 usable" in machine and "23.6 GiB" in machine
    assert "2.13.0+cpu, 2 threads" in machine and "OMP_WAIT_POLICY=PASSIVE" in machine
    assert "0.25 0.50 0.75 / 1.75 1.50 1.25" in machine
    assert "2026-01-02 03:04 UTC" in machine and "abc1234 + uncommitted changes" in machine
    assert "812 s" in machine
    assert "Quick smoke run" not in report

    summary = _section(report, "Summary")
    assert "| qa_latency | prefix-cache speed-up, 625 BEV tokens | 1.6901 x | side by side |" in summary
    assert "| qa_latency | prefix-cache speed-up, 2,500 BEV tokens | n/a | side by side |" in summary
    assert "| qa_latency | follow-up on the cached BEV prefix | 1.2207 s |  |" in summary
    assert "| overlays | speed-up vs nuscenes-devkit | 17.0 x | side by side |" in summary
    assert "| concurrency | skipped: concurrency.py not found | | |" in summary

    ratios = _section(report, "Ratios measured side by side")
    assert "qa_latency `cache_speedup`" in ratios and "overlays `speedup_vs_devkit`" in ratios
    # the two cache speed-ups, the 4-bit decode speed-up and the devkit ratio, nothing else
    assert ratios.count("\n- ") == 5

    qa = _section(report, "qa_latency")
    assert "every time is the median of 3 runs" in qa
    assert "`python bench/qa_latency.py --json-out PATH`" in qa
    assert "| `first_answer_s` | 2.2512 |" in qa
    assert "| `cpu_s.cache_speedup` | 1.72 |" in qa  # nested figures flattened with dotted keys
    assert "| `cache_speedup_2500` | n/a |" in qa
    overlays = _section(report, "overlays")
    assert "| `devkit.render_sample_data_ms` | 348.5 |" in overlays
    assert "devkit: the median of 3 runs" in overlays
    assert "skipped: concurrency.py not found" in _section(report, "concurrency")


def test_quick_report_says_so_and_failed_bench_shows_its_error_tail():
    failed = BenchResult(
        bench=BY_NAME["train_speed"],
        status=Status.FAILED,
        command="python bench/train_speed.py --preset tiny --samples 1 --json-out PATH",
        figures=None,
        repeats=1,
        wall_s=3.0,
        load_before=LOAD,
        load_after=LOAD,
        message="exit status 1\nTraceback (most recent call last):\nValueError: no train split",
    )
    render = _ok("render", {"images_per_cpu_s_800x450": 30.5}, repeats=1)
    report = render_report(MACHINE, [render, failed], quick=True)
    assert "Quick smoke run" in report and "run_all.py --quick" in report
    assert "| train_speed | failed: exit status 1 | | |" in _section(report, "Summary")
    section = _section(report, "train_speed")
    assert "ValueError: no train split" in section and "```" in section
    assert "medians of 1 timed passes" in _section(report, "render")


def test_a_missing_script_is_skipped_and_a_crashing_one_fails_with_its_tail(tmp_path):
    crash = tmp_path / "crash.py"
    crash.write_text("import sys\nprint('half way')\nraise SystemExit('bench broke: no data')\n")
    no_json = tmp_path / "silent.py"
    no_json.write_text("import sys\nprint('figures only on stdout')\n")

    def bench(script: str) -> Bench:
        return Bench(
            name=script.removesuffix(".py"),
            script=script,
            args=(),
            quick_args=(),
            repeats_flag=None,
            repeats=1,
            medians="",
            timeout_s=60,
        )

    missing = run_bench(bench("absent.py"), 1, quick=False, bench_dir=tmp_path)
    assert missing.status is Status.SKIPPED and missing.message == "absent.py not found"

    crashed = run_bench(bench("crash.py"), 1, quick=False, bench_dir=tmp_path)
    assert crashed.status is Status.FAILED and crashed.figures is None
    assert crashed.message.startswith("exit status 1")
    assert "half way" in crashed.message and "bench broke: no data" in crashed.message

    silent = run_bench(bench("silent.py"), 1, quick=False, bench_dir=tmp_path)
    assert silent.status is Status.FAILED and "no --json-out file" in silent.message


def test_every_bench_script_defines_the_options_run_all_passes():
    """--json-out, the repeat option and the full / --quick options: a script without one of them would
    fail every run with an argparse error."""
    for bench in BENCHES:
        script = REPO / "bench" / bench.script
        if not script.is_file():
            continue  # reported as skipped
        text = script.read_text()
        flags = {a for a in bench.args + bench.quick_args if a.startswith("--")} | {"--json-out"}
        if bench.repeats_flag is not None:
            flags.add(bench.repeats_flag)
        for flag in sorted(flags):
            assert f'"{flag}"' in text, f"{bench.script} has no {flag} option"


@pytest.mark.timeout(120)
def test_quick_end_to_end_on_render(tmp_path):
    out = tmp_path / "RESULTS.md"
    script = REPO / "bench" / "run_all.py"
    cmd = [sys.executable, str(script), "--quick", "--only", "render", "--out", str(out)]
    proc = subprocess.run(
        cmd,
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    report = out.read_text()
    assert "## Machine" in report and "Quick smoke run" in report
    render = report[report.index("\n## render\n") :]
    assert render.count("\n## ") == 1  # only render ran
    assert "ok in" in render and "--frames 1 --repeats 1" in render
    assert "| `images_per_cpu_s_800x450` |" in render and "| `lidar_points_per_sweep` |" in render
    assert str(out) in proc.stderr
