"""Soak: hours of use compressed into one run against a running ``serve.py``; prints JSON (last stdout line).

    .venv/bin/python bench/soak.py [--minutes 30] [--clients 4] [--window-minutes 5] [--warmup-minutes 5]
        [--url ws://HOST:PORT --pid PID] [--dataroot data/demo] [--json-out PATH]

Without ``--url`` it starts ``serve.py`` itself (SmolLM2, the shipped checkpoints, the demo world, a free
port) and stops it at the end; with ``--url`` it drives a server already running, whose process ``--pid``
gives for the memory figures. ``--clients`` raw websocket clients (``bench/viser_client.py``: the page's
own protocol, one tab each) ask the key frames' DriveLM questions across both scenes and every key frame,
with the baseline, the distilled and both models in turn, one question after another, until
``--minutes`` have passed; the questions in flight then finish.

Figures: the server's RSS every 10 s, and its growth from the end of the warm-up to the end. The
warm-up is the first ``--warmup-minutes``, or, for a server the soak starts, until the last of its
caches has logged that it is full when that comes later (``caches_full_s``): growth after that is not
a cache filling; answer latency (click to chat update) p50 / p95 per window of
``--window-minutes``; lost answers (no answer, or a failure, within the answer timeout), swapped answers
(a chat turn showing another question or another key frame's ground truth), busy replies. The goals:
RSS growth after warm-up <= 50 MB, last-window p95 <= 1.2 x the first, 0 lost, 0 swapped.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from viser_client import ViewerTab  # noqa: E402

from app.chat import clean_question, escape_markdown, safe_text  # noqa: E402
from app.config import DEMO_DATAROOT, resolve_dataset  # noqa: E402
from model.data.drivelm import QA_CATEGORIES, load_drivelm  # noqa: E402
from model.data.nuscenes import NuScenes  # noqa: E402

CHOICES = ("baseline", "distilled", "both")
QUESTIONS_PER_VISIT = 3
RSS_EVERY_S = 10.0
START_TIMEOUT_S = 1800.0  # the demo world is generated on a first start
ANSWER_TIMEOUT_S = 900.0  # the viewer's own bound on a question
GOAL_RSS_GROWTH_MB = 50.0
GOAL_P95_RATIO = 1.2
CACHE_FULL = re.compile(r"app\.cache: (.+?) cache is full")


@dataclass(frozen=True)
class Request:
    scene: str
    key_frame: int  # 1-based, as the slider
    choice: str
    question: str
    truth: str | None  # the QA file's answer for this key frame and question


@dataclass(frozen=True)
class Outcome:
    client: int
    request: Request
    finished_s: float  # since the start of the run
    seconds: float  # click to chat update
    answered: bool
    swapped: bool
    busy: bool
    status: str  # the status line when not answered


def plan(dataroot: Path) -> list[Request]:
    """Visits to the key frames with DriveLM questions, QUESTIONS_PER_VISIT questions each, the scenes
    interleaved and the model choice cycling: walked in order, it asks across samples and both models
    the way a person browsing would, and comes back to each key frame with its next questions."""
    paths = resolve_dataset(dataroot, None, None)
    if paths.drivelm is None:
        raise SystemExit(f"{dataroot}: no DriveLM file: the soak checks answers against it")
    dataset, drivelm = NuScenes(paths.dataroot, paths.version), load_drivelm(paths.drivelm)
    qa = {t: f for scene in drivelm.scenes.values() for t, f in scene.key_frames.items()}
    visits = []  # (position in its scene, scene order, scene name, 1-based key frame, questions)
    for order, scene in enumerate(dataset.scenes()):
        for index, token in enumerate(dataset.scene_samples(scene.token)):
            if token in qa:
                items = [item for c, item in qa[token].all_qa() if c in QA_CATEGORIES]
                # The ground truth the viewer shows: the first answer of the same question (case and
                # spacing aside) in the key frame; a QA file may repeat a question.
                truth: dict[str, str] = {}
                for item in items:
                    if item.answer is not None:
                        truth.setdefault(_key(item.question), item.answer)
                items = [(item.question, truth.get(_key(item.question))) for item in items]
                visits.append((index, order, scene.name, index + 1, items))
    visits.sort(key=lambda v: v[:2])
    requests: list[Request] = []
    for start in range(0, max((len(v[4]) for v in visits), default=0), QUESTIONS_PER_VISIT):
        for _, _, scene, key_frame, items in visits:
            for question, answer in items[start : start + QUESTIONS_PER_VISIT]:
                choice = CHOICES[len(requests) % len(CHOICES)]
                requests.append(Request(scene, key_frame, choice, question, answer))
    if not requests:
        raise SystemExit(f"{dataroot}: no key frame has DriveLM questions")
    return requests


def _key(question: str) -> str:
    return " ".join(safe_text(question).lower().split())


class CachesFull:
    """When each of the server's caches said it is full (``app.cache``'s one INFO line per cache), in
    seconds since ``t0``: after the last of them, memory that still grows is not a cache filling."""

    def __init__(self) -> None:
        self.t0 = time.monotonic()
        self.at_s: dict[str, float] = {}

    def watch(self, lines) -> None:
        for line in lines:  # also keeps the server's pipe drained
            match = CACHE_FULL.search(line)
            if match is not None:
                self.at_s.setdefault(match.group(1), round(time.monotonic() - self.t0, 1))


def start_server(args: argparse.Namespace, caches: CachesFull) -> tuple[subprocess.Popen, str]:
    """serve.py on a free port; (process, ws URL) once it says it is ready. Its later log lines go to
    ``caches``."""
    cmd = [sys.executable, str(REPO / "serve.py"), "--port", "0", "--dataroot", str(args.dataroot)]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + START_TIMEOUT_S
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.startswith("BEVLM Viewer ready: "):
            url = line.split()[3].replace("http://", "ws://")
            threading.Thread(target=caches.watch, args=(proc.stdout,), daemon=True).start()
            return proc, url
        if time.monotonic() > deadline:
            break
    proc.kill()
    raise SystemExit(f"serve.py did not start (exit {proc.wait()})")


def stop_server(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGINT)  # serve.py stops the server and the worker on Ctrl-C
    try:
        proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise ValueError(f"/proc/{pid}/status has no VmRSS")


def run_client(
    client: int,
    clients: int,
    url: str,
    requests: list[Request],
    t0: float,
    deadline: float,
    out: list[Outcome],
) -> None:
    with ViewerTab(url) as tab:
        k = client * len(requests) // clients  # the clients start at different places in the plan
        while time.monotonic() < deadline:
            req = requests[k % len(requests)]
            k += 1
            tab.select(req.scene, req.key_frame, req.choice)
            reply = tab.ask(req.question, timeout=ANSWER_TIMEOUT_S)
            expected_truth = None if req.truth is None else escape_markdown(req.truth)
            names = ("baseline", "distilled") if req.choice == "both" else (req.choice,)
            swapped = reply.ok and (
                reply.question_shown != escape_markdown(clean_question(req.question))
                or reply.ground_truth != expected_truth
                or tuple(reply.replies) != names
            )
            out.append(
                Outcome(
                    client=client,
                    request=req,
                    finished_s=time.monotonic() - t0,
                    seconds=reply.seconds,
                    answered=reply.ok,
                    swapped=swapped,
                    busy=not reply.ok and "busy" in reply.status,
                    status="" if reply.ok else reply.status[:300],
                )
            )


def percentile(values: list[float], q: int) -> float:
    if len(values) == 1:
        return values[0]
    return statistics.quantiles(values, n=100, method="inclusive")[q - 1]


def windows(outcomes: list[Outcome], window_s: float, run_s: float) -> list[dict]:
    """Latency per window of the ``run_s`` the clients asked for; the questions still in flight at the
    end, answered after it, count in the last window (alone they would make a window of a few
    answers that the last/first ratio would read)."""
    out = []
    count = max(1, math.ceil(run_s / window_s - 1e-9))
    for k in range(count):
        start = k * window_s
        end = math.inf if k == count - 1 else start + window_s
        inside = [o.seconds for o in outcomes if o.answered and start <= o.finished_s < end]
        out.append(
            {
                "from_min": round(start / 60, 2),
                "to_min": round((start + window_s) / 60, 2),
                "answers": len(inside),
                "p50_s": round(percentile(inside, 50), 2) if inside else None,
                "p95_s": round(percentile(inside, 95), 2) if inside else None,
            }
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0, help="how long the clients ask (default 30)")
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--window-minutes", type=float, default=5.0, help="latency window (default 5)")
    parser.add_argument("--warmup-minutes", type=float, default=5.0, help="RSS growth counts after it")
    parser.add_argument("--url", help="ws://HOST:PORT of a running serve.py (default: start one)")
    parser.add_argument("--pid", type=int, help="the running serve.py's process id (with --url)")
    parser.add_argument("--dataroot", type=Path, default=DEMO_DATAROOT, help="the served dataset")
    parser.add_argument("--json-out", type=Path)
    args = parser.parse_args()
    if args.minutes <= 0 or args.clients < 1 or args.window_minutes <= 0 or args.warmup_minutes < 0:
        parser.error("--minutes and --window-minutes must be > 0, --clients >= 1, --warmup-minutes >= 0")
    if (args.url is None) != (args.pid is None):
        parser.error("--url and --pid go together")

    requests = plan(args.dataroot)
    load_before = os.getloadavg()
    caches = CachesFull()
    proc, url = start_server(args, caches) if args.url is None else (None, args.url)
    pid = proc.pid if proc is not None else args.pid
    rss: list[tuple[float, float]] = []
    outcomes: list[Outcome] = []  # list.append is atomic under the GIL
    errors: list[str] = []
    stop = threading.Event()
    try:
        t0 = time.monotonic()
        caches.t0 = t0
        deadline = t0 + args.minutes * 60

        def sample_rss() -> None:
            while not stop.is_set():
                rss.append((round(time.monotonic() - t0, 1), round(rss_mb(pid), 1)))
                stop.wait(RSS_EVERY_S)

        def client(n: int) -> None:
            try:
                run_client(n, args.clients, url, requests, t0, deadline, outcomes)
            except Exception as e:  # a client that dies is a lost answer and a finding, not a crash
                errors.append(f"client {n}: {type(e).__name__}: {e}")

        sampler = threading.Thread(target=sample_rss, daemon=True)
        sampler.start()
        threads = [threading.Thread(target=client, args=(n,), daemon=True) for n in range(args.clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        duration_s = time.monotonic() - t0
        stop.set()
        sampler.join()
        rss.append((round(duration_s, 1), round(rss_mb(pid), 1)))
    finally:
        stop.set()
        if proc is not None:
            stop_server(proc)

    # Warm-up: --warmup-minutes, or until the last cache said it is full where that was later.
    warmup_end_s = max([args.warmup_minutes * 60, *caches.at_s.values()])
    warm = [mb for t, mb in rss if t >= warmup_end_s] or [rss[-1][1]]
    per_window = windows(outcomes, args.window_minutes * 60, args.minutes * 60)
    p95s = [w["p95_s"] for w in per_window if w["p95_s"] is not None]
    lost = sum(not o.answered and not o.busy for o in outcomes) + len(errors)
    swapped = sum(o.swapped for o in outcomes)
    growth = round(warm[-1] - warm[0], 1)
    ratio = round(p95s[-1] / p95s[0], 3) if len(p95s) >= 2 and p95s[0] else None
    figures = {
        "server": "started by the soak (SmolLM2, shipped checkpoints)" if proc is not None else url,
        "minutes": args.minutes,
        "duration_s": round(duration_s, 1),
        "clients": args.clients,
        "questions_in_plan": len(requests),
        "answers": sum(o.answered for o in outcomes),
        "lost": lost,
        "swapped": swapped,
        "busy": sum(o.busy for o in outcomes),
        "warmup_end_s": warmup_end_s,
        "caches_full_s": caches.at_s if proc is not None else "not seen: the server's log is its own (--url)",
        "rss_mb": {
            "start": rss[0][1],
            "after_warmup": warm[0],
            "end": rss[-1][1],
            "max": max(mb for _, mb in rss),
            "growth_after_warmup": growth,
        },
        "latency_windows": per_window,
        "p95_last_over_first": ratio,
        "goals": {
            "rss_growth_after_warmup_le_50_mb": growth <= GOAL_RSS_GROWTH_MB,
            "p95_last_le_1_2x_first": None if ratio is None else ratio <= GOAL_P95_RATIO,
            "none_lost": lost == 0,
            "none_swapped": swapped == 0,
        },
        "client_errors": errors,
        "not_answered": [asdict(o) for o in outcomes if not o.answered][:20],
        "rss_samples": rss,
        "load_average_before": [round(x, 2) for x in load_before],
        "load_average_after": [round(x, 2) for x in os.getloadavg()],
    }
    text = json.dumps(figures)
    if args.json_out is not None:
        args.json_out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
