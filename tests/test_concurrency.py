"""Load on the viewer backend: 8 clients, each with its own Session and thread, ask 20 questions each
over several samples and both models (tiny LLM) at once. Every answer must reach the client that
asked, for the sample and question it asked, with the tokens the model gives that request when asked
alone; "busy" is an explicit status that a retry gets past; nothing deadlocks; memory stays bounded."""

from __future__ import annotations

import gc
import os
import statistics
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

import pytest
from test_session import LONG_Q, SHORT_Q, YES_NO_Q, TinySplit, make_backend, write_tiny_split

from app.session import MAX_LIVE_TURNS, Backend, ModelChoice, Session, SessionError, TurnStatus
from model.lm.bevlm import Answer

CLIENTS = 8
QUESTIONS = 20
WARMUP_QUESTIONS = 2
POOL = [YES_NO_Q, SHORT_Q, LONG_Q, "Is the road clear?", "What is behind the ego car?"]
# What write_tiny_split puts in the QA file (the same for every key frame).
GROUND_TRUTH = {
    YES_NO_Q: "Yes.",
    SHORT_Q: "Three.",
    LONG_Q: "The ego vehicle is going straight. The ego vehicle is driving slowly.",
}
CHOICES = [ModelChoice.BASELINE, ModelChoice.DISTILLED, ModelChoice.BOTH]
JOIN_TIMEOUT_S = 600.0  # far beyond the few seconds the load takes: hitting it means a deadlock
MAX_BUSY_RETRIES = 10_000


@dataclass(frozen=True)
class Request:
    client: int
    number: int
    scene: str
    sample_index: int
    sample_token: str
    choice: ModelChoice
    question: str


@dataclass(frozen=True)
class Outcome:
    """What came back, without holding the TurnResult (whose tensors would skew the memory check)."""

    request: Request
    question: str
    sample_token: str
    ground_truth: str | None
    answers: tuple[tuple[str, str, str, tuple[int, ...]], ...]  # (model, qa sample, qa question, token ids)
    busy_replies: int
    answer_s: float  # the successful call
    total_s: float  # from the first try, busy retries included


@pytest.fixture(scope="module")
def split(tmp_path_factory) -> TinySplit:
    return write_tiny_split(tmp_path_factory.mktemp("load_split"), scenes=2, samples_per_scene=3)


@pytest.fixture(scope="module")
def backend(split) -> Iterator[Backend]:
    b = make_backend(split, queue_size=4)
    yield b
    b.close()


def plan(split: TinySplit, client: int, numbers: range) -> list[Request]:
    """A fixed mix per client: every scene, sample, model choice and pool question comes up."""
    requests = []
    for n in numbers:
        scene = (client + n) % len(split.scene_names)
        index = (3 * client + n) % len(split.samples[scene])
        requests.append(
            Request(
                client=client,
                number=n,
                scene=split.scene_names[scene],
                sample_index=index,
                sample_token=split.samples[scene][index],
                choice=CHOICES[(client + 2 * n) % len(CHOICES)],
                question=POOL[(7 * client + n) % len(POOL)],
            )
        )
    return requests


def run_client(session: Session, requests: list[Request], outcomes: list[Outcome], errors: list[str]) -> None:
    try:
        for req in requests:
            if session.scene is None or session.scene.name != req.scene:
                session.open_scene(req.scene)
            session.select_sample(req.sample_index)
            session.set_model_choice(req.choice)
            if req.client % 2:
                session.encode_ahead()  # prefetch jobs compete with the questions
            t0 = time.perf_counter()
            busy = 0
            while True:
                result = session.ask(req.question, with_faithfulness=req.number % 5 == 0)
                if result.status is not TurnStatus.BUSY:
                    break
                assert "busy" in result.message, result.message  # explicit, and says so
                busy += 1
                assert busy < MAX_BUSY_RETRIES, "never got past busy"
                time.sleep(0.002 * min(busy, 10))
            total = time.perf_counter() - t0
            if not result.ok:
                errors.append(f"client {req.client} #{req.number}: {result.status}: {result.message}")
                continue
            outcomes.append(
                Outcome(
                    request=req,
                    question=result.question,
                    sample_token=result.sample_token,
                    ground_truth=result.ground_truth,
                    answers=tuple(
                        (a.model_name, a.qa.sample_token, a.qa.question, tuple(a.qa.answer.token_ids))
                        for a in result.answers
                    ),
                    busy_replies=busy,
                    answer_s=result.seconds,
                    total_s=total,
                )
            )
            if req.number % 7 == 3:  # a where-it-looked map too: a faithfulness job for the worker
                try:
                    session.heatmap()
                except SessionError as e:
                    assert "busy" in str(e), str(e)
        # The client's own chat holds exactly its own questions, in order.
        asked = [t.question for t in session.conversation.turns]
        mine = [o.question for o in outcomes if o.request.client == requests[0].client]
        if asked != mine:
            errors.append(f"client {requests[0].client}: chat {asked} != asked {mine}")
    except Exception as e:  # reported by the test, with the client
        errors.append(f"client {requests[0].client}: {type(e).__name__}: {e}")


def run_load(
    backend: Backend, split: TinySplit, numbers: range
) -> tuple[list[Outcome], list[str], list[Session]]:
    """Each client on its own thread and Session; the sessions are returned alive (they hold the turns)."""
    outcomes: list[Outcome] = []  # list.append is atomic under the GIL
    errors: list[str] = []
    sessions = [backend.new_session() for _ in range(CLIENTS)]
    threads = [
        threading.Thread(
            target=run_client,
            args=(sessions[c], plan(split, c, numbers), outcomes, errors),
            name=f"client-{c}",
            daemon=True,
        )
        for c in range(CLIENTS)
    ]
    for t in threads:
        t.start()
    deadline = time.monotonic() + JOIN_TIMEOUT_S
    for t in threads:
        t.join(timeout=max(0.0, deadline - time.monotonic()))
    stuck = [t.name for t in threads if t.is_alive()]
    assert not stuck, f"deadlock: {stuck} still running after {JOIN_TIMEOUT_S} s"
    return outcomes, errors, sessions


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def answers_holding_attention() -> int:
    gc.collect()
    # type() rather than isinstance: some objects in a torch process warn when asked for __class__.
    return sum(1 for o in gc.get_objects() if type(o) is Answer and o.attention is not None)


def percentile(values: list[float], q: float) -> float:
    return statistics.quantiles(values, n=100, method="inclusive")[round(q) - 1]


def test_eight_clients_twenty_questions_each(backend, split):
    _, warm_errors, _ = run_load(backend, split, range(WARMUP_QUESTIONS))
    assert not warm_errors, warm_errors
    rss_warm = rss_bytes()

    started = time.perf_counter()
    numbers = range(WARMUP_QUESTIONS, WARMUP_QUESTIONS + QUESTIONS)
    outcomes, errors, sessions = run_load(backend, split, numbers)
    wall = time.perf_counter() - started
    assert not errors, errors

    # Nothing lost: one answer per request, every request once.
    keys = sorted((o.request.client, o.request.number) for o in outcomes)
    expected = [(c, n) for c in range(CLIENTS) for n in numbers]
    assert keys == expected

    # Nothing swapped: each answer belongs to its own request ...
    for o in outcomes:
        req = o.request
        assert o.question == req.question and o.sample_token == req.sample_token, o
        assert o.ground_truth == GROUND_TRUTH.get(req.question), o
        assert [a[0] for a in o.answers] == list(req.choice.model_names), o
        assert all(a[1] == req.sample_token and a[2] == req.question for a in o.answers), o

    # Bounded memory: old turns drop their attention tensors; the RSS does not climb with the load.
    assert all(len(s.conversation.turns) == QUESTIONS for s in sessions)  # alive, holding every turn
    holding = answers_holding_attention()
    assert holding <= CLIENTS * 2 * MAX_LIVE_TURNS, holding
    growth_mb = (rss_bytes() - rss_warm) / 2**20
    assert growth_mb < 300, f"RSS grew {growth_mb:.0f} MB over {len(outcomes)} questions"

    # ... and holds the tokens the model gives that (model, sample, question) asked alone.
    reference: dict[tuple[str, str, str], tuple[int, ...]] = {}
    for o in outcomes:
        for model_name, sample_token, question, _ in o.answers:
            key = (model_name, sample_token, question)
            if key not in reference:
                qa = backend.qa.ask(model_name, sample_token, question, with_faithfulness=False).result(60)
                reference[key] = tuple(qa.answer.token_ids)
    for o in outcomes:
        for model_name, sample_token, question, token_ids in o.answers:
            assert token_ids == reference[(model_name, sample_token, question)], o
    assert len({reference[k] for k in reference}) > len(reference) // 2  # answers differ: the check bites

    answer_s = [o.answer_s for o in outcomes]
    total_s = [o.total_s for o in outcomes]
    busy = sum(o.busy_replies for o in outcomes)
    series = {"a": answer_s, "t": total_s}
    ms = {(name, q): percentile(v, q) * 1e3 for name, v in series.items() for q in (50, 95)}
    print(
        f"\n{CLIENTS} clients x {QUESTIONS} questions (tiny LLM): {len(outcomes)} answers in {wall:.1f} s, "
        f"{busy} busy replies retried; answer p50 {ms['a', 50]:.0f} ms, p95 {ms['a', 95]:.0f} ms; "
        f"with retries p50 {ms['t', 50]:.0f} ms, p95 {ms['t', 95]:.0f} ms; RSS growth {growth_mb:+.0f} MB"
    )
