"""Load on the viewer backend with the real default models; prints JSON (last stdout line).

    .venv/bin/python bench/concurrency.py [--clients 8] [--questions 20] [--dataroot data/demo]
        [--llm smollm2] [--threads 2] [--waiting-line 16] [--json-out PATH]

``--clients`` threads, each with its own ``Session`` (a browser tab), ask ``--questions`` DriveLM
questions each, at once, over several key frames and with baseline, distilled and both models in turn:
SmolLM2 and the shipped checkpoints (``checkpoints/{baseline,distilled}``). The single model worker
answers them one job at a time behind its bounded queue; a question that finds the queue full waits in
the arrival-ordered waiting line (``--waiting-line`` places, the viewer's default; 0 turns it off), and
a client told "busy" waits a little and asks again, as a person would.

Figures: answer latency (``Session.ask`` of the answered call, queue and line wait included) and
latency with the busy retries, p50 / p95 / max, and the slowest client's worst latency with retries
(a starved tab shows here); busy replies; answers per second; answers whose question, sample or
models differ from the request (``mismatched``, must be 0); the RSS before and after; the load average
(the figures depend on what else runs on the machine).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads OpenMP (see bench/qa_latency.py)

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

FALLBACK_QUESTIONS = (  # for key frames without DriveLM questions
    "Are there moving cars to the front of the ego car?",
    "What are objects to the front left of the ego car?",
    "Predict the behavior of the ego vehicle.",
)
CHOICES = ("baseline", "distilled", "both")
BUSY_BACKOFF_S = 0.05
JOIN_TIMEOUT_S = 3600.0


@dataclass(frozen=True)
class ClientStats:
    answer_s: list[float]  # per answered question: the answering call
    total_s: list[float]  # per answered question: from the first try, busy retries included
    busy: int
    failed: list[str]
    mismatched: int


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataroot", type=Path, default=REPO / "data" / "demo")
    parser.add_argument("--llm", default="smollm2")
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--questions", type=int, default=20, help="per client")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument(
        "--waiting-line", type=int, default=None, help="places in the waiting line (default: the viewer's)"
    )
    parser.add_argument("--json-out", type=Path, help="also write the JSON object to this file")
    args = parser.parse_args()
    if args.clients < 1 or args.questions < 1:
        parser.error("--clients and --questions must be >= 1")
    if args.waiting_line is not None and args.waiting_line < 0:
        parser.error("--waiting-line must be >= 0")
    from app.config import ServeConfig

    waiting_line = ServeConfig().waiting_line if args.waiting_line is None else args.waiting_line

    import torch

    torch.set_num_threads(args.threads)
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    backend = _backend(args.dataroot, args.llm, waiting_line)
    startup_s = time.perf_counter() - t0
    rss_before = _rss_mb()
    try:
        stats: list[ClientStats | None] = [None] * args.clients
        threads = [
            threading.Thread(target=_client, args=(backend, c, args.questions, stats), name=f"client-{c}")
            for c in range(args.clients)
        ]
        t1 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=JOIN_TIMEOUT_S)
        wall_s = time.perf_counter() - t1
        stuck = [t.name for t in threads if t.is_alive()]
        models = {n: str(m.source) for n, m in backend.models.models.items()}
    finally:
        backend.close()
    done = [s for s in stats if s is not None]
    answer_s = [x for s in done for x in s.answer_s]
    total_s = [x for s in done for x in s.total_s]
    result = {
        "dataroot": str(args.dataroot),
        "llm": args.llm,
        "models": models,
        "threads": args.threads,
        "clients": args.clients,
        "questions_per_client": args.questions,
        "waiting_line": waiting_line,
        "startup_s": round(startup_s, 2),
        "answers": len(answer_s),
        "failed": [f for s in done for f in s.failed],
        "mismatched": sum(s.mismatched for s in done),
        "stuck_clients": stuck,
        "busy_replies": sum(s.busy for s in done),
        "wall_s": round(wall_s, 2),
        "answers_per_s": round(len(answer_s) / wall_s, 3) if wall_s > 0 else None,
        "answer_latency_s": _summary(answer_s),
        "latency_with_retries_s": _summary(total_s),
        "slowest_client_max_s": round(max(max(s.total_s) for s in done if s.total_s), 3)
        if any(s.total_s for s in done)
        else None,
        "rss_mb": {"before": round(rss_before), "after": round(_rss_mb())},
        "load_average": {
            "before": [round(x, 2) for x in load_before],
            "after": [round(x, 2) for x in os.getloadavg()],
        },
    }
    if args.json_out is not None:
        args.json_out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result))


def _backend(dataroot: Path, llm_arg: str, waiting_line: int):
    """What serve.py builds: the split, the LLM, the two checkpoints."""
    from app.config import DEFAULT_BASELINE, DEFAULT_DISTILLED, resolve_dataset
    from app.models import load_models
    from app.session import Backend
    from model.lm.llm import llm_spec_from_arg, load_llm

    if not dataroot.exists():
        from model.data.world.generate import ensure_demo

        ensure_demo(dataroot)
    paths = resolve_dataset(dataroot, None, None)
    llm = load_llm(llm_spec_from_arg(llm_arg, packed=True))
    models = load_models(llm, {"baseline": DEFAULT_BASELINE, "distilled": DEFAULT_DISTILLED})
    return Backend.open(paths, models, waiting_line=waiting_line)


def _client(backend, client: int, questions: int, out: list) -> None:
    """One tab: its own scene, a key frame and model choice per question, busy retried."""
    session = backend.new_session()
    names = backend.scene_names()
    session.open_scene(names[client % len(names)])
    answer_s, total_s, failed = [], [], []
    busy = mismatched = 0
    for n in range(questions):
        session.select_sample((3 * client + n) % session.num_samples)
        choice = CHOICES[(client + n) % len(CHOICES)]
        session.set_model_choice(choice)
        pool = [q.question for q in session.drivelm_questions()] or list(FALLBACK_QUESTIONS)
        question = pool[(client + 2 * n) % len(pool)]
        token = session.sample_token
        t0 = time.perf_counter()
        tries = 0
        while True:
            result = session.ask(question, with_faithfulness=False)  # the viewer scores faithfulness later
            if result.status.value != "busy":
                break
            busy += 1
            tries += 1
            time.sleep(BUSY_BACKOFF_S * min(tries, 20))
        if not result.ok:
            failed.append(f"client {client} #{n}: {result.status.value}: {result.message}")
            continue
        answer_s.append(result.seconds)
        total_s.append(time.perf_counter() - t0)
        expected_models = ["baseline", "distilled"] if choice == "both" else [choice]
        same = result.sample_token == token and [a.model_name for a in result.answers] == expected_models
        same = same and all(
            a.qa.sample_token == token and a.qa.question == result.question for a in result.answers
        )
        mismatched += not same
    out[client] = ClientStats(answer_s, total_s, busy, failed, mismatched)


def _summary(values: list[float]) -> dict | None:
    if not values:
        return None
    ordered = sorted(values)
    p95 = ordered[min(len(ordered) - 1, round(0.95 * (len(ordered) - 1)))]
    return {"p50": round(statistics.median(ordered), 3), "p95": round(p95, 3), "max": round(ordered[-1], 3)}


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


if __name__ == "__main__":
    main()
