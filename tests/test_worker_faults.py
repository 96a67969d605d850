"""Faults inside the model worker, injected where they happen: torch forward hooks on the shared LLM
make a call that is already running raise, give NaN logits, or hang past the job timeout. The question
concerned gets one clear sentence; the worker is never left dead or stuck, and the next question on
every tab is answered. A rollout, relevancy or faithfulness request whose memory, by the model's own
estimate, would exceed the server's cap is refused with the reason before anything runs."""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable, Iterator

import pytest
import torch
from test_session import TinySplit, _tabs, make_backend, write_tiny_split
from viewer_server import wait_until

from app.qa import QaLimits, QaRefused
from app.session import Backend, Session, SessionError, TurnStatus
from model.lm.attribution import LlmSizes, MapMethod, relevancy_bytes
from model.lm.llm import TinySpec, load_llm

TABS = 3
# The job timeout of the hang tests. Their other questions are on encoded key frames, which the tiny
# LLM answers in well under a second: the margin is for a busy machine.
HANG_TIMEOUT_S = 15.0
# SmolLM2-135M-Instruct, the default LLM (its config.json), in float32 as the viewer loads it.
SMOLLM2 = LlmSizes(layers=30, heads=9, hidden=576, intermediate=1536, element_bytes=4)


class Fault(Exception):
    """What the injected exception raises."""


@pytest.fixture(scope="module")
def split(tmp_path_factory) -> TinySplit:
    return write_tiny_split(tmp_path_factory.mktemp("worker_faults_split"), scenes=1, samples_per_scene=3)


@pytest.fixture(scope="module")
def llm():
    return load_llm(TinySpec())


@pytest.fixture()
def backend(split, llm) -> Iterator[Backend]:
    """A fresh worker and cache per test: the hooks below count the calls of one question."""
    b = make_backend(split, llm)
    yield b
    b.close()


@pytest.fixture()
def hang_backend(split, llm) -> Iterator[Backend]:
    b = make_backend(split, llm, limits=QaLimits(job_timeout_s=HANG_TIMEOUT_S))
    yield b
    b.close()


def tabs(backend: Backend, split: TinySplit) -> list[Session]:
    """TABS sessions, each on its own key frame (nothing encoded yet: the first question runs every pass)."""
    sessions = _tabs(backend, split, TABS)
    for n, session in enumerate(sessions):
        session.select_sample(n)
    return sessions


@contextlib.contextmanager
def inside(module: torch.nn.Module, fault: Callable[[torch.Tensor], torch.Tensor | None], on_call: int = 2):
    """Run ``fault`` on ``module``'s output at its ``on_call``-th forward after this point, once.

    The second call of the LLM's final norm is the first decoding step of an answer whose prefix was just
    encoded: the fault hits a model call that is already running."""
    calls = [0]

    def hook(_module, _inputs, output):
        calls[0] += 1
        if calls[0] == on_call:
            return fault(output)
        return None

    handle = module.register_forward_hook(hook)
    try:
        yield calls
    finally:
        handle.remove()


def final_norm(backend: Backend) -> torch.nn.Module:
    return backend.models.llm.model.model.norm


def one_sentence(message: str) -> bool:
    return "\n" not in message and "Traceback" not in message and 0 < len(message) < 300


def assert_every_tab_answers(sessions: list[Session]) -> None:
    for n, session in enumerate(sessions):
        result = session.ask(f"Is the road clear, tab {n}?", with_faithfulness=True)
        assert result.ok, (n, result.message)
        assert result.answers[0].qa.sample_token == session.sample_token


def raise_fault(_output: torch.Tensor) -> None:
    raise Fault("injected fault in the final norm")


def nan_logits(output: torch.Tensor) -> torch.Tensor:
    return torch.full_like(output, float("nan"))


@pytest.mark.parametrize(
    ("fault", "reason"),
    [
        (raise_fault, "injected fault in the final norm"),
        (nan_logits, "its output was not a number (NaN logits)"),
    ],
    ids=["exception", "nan-logits"],
)
def test_a_fault_inside_a_running_call_fails_that_question_only(backend, split, fault, reason):
    sessions = tabs(backend, split)
    with inside(final_norm(backend), fault) as calls:
        result = sessions[0].ask("What is in front of the ego car?")
    assert calls[0] >= 2  # it fired inside the answer, after the prefix
    assert result.status is TurnStatus.FAILED
    assert result.message.startswith(f"the model failed: {reason}") and one_sentence(result.message)
    assert sessions[0].conversation.turns == []  # nothing half-answered is shown
    assert_every_tab_answers(sessions)


def test_nan_in_a_map_pass_fails_that_map_with_a_sentence(backend, split):
    session = tabs(backend, split)[0]
    assert session.ask("What is behind the ego car?", with_faithfulness=False).ok
    session.set_method(MapMethod.ROLLOUT)
    with inside(final_norm(backend), nan_logits, on_call=1), pytest.raises(SessionError) as caught:
        session.heatmap(with_faithfulness=False)
    message = str(caught.value)
    assert message == "the model failed: its output was not a number (NaN logits)", message
    assert session.heatmap(with_faithfulness=False) is not None  # the same map, asked again, is drawn


def test_a_hung_call_is_given_up_and_the_worker_goes_on(hang_backend, split, caplog):
    backend = hang_backend
    sessions = tabs(backend, split)
    assert_every_tab_answers(sessions)  # every key frame encoded: the hang is in an answer's first step
    release = threading.Event()
    entered = threading.Event()

    def hang(_output: torch.Tensor) -> None:
        entered.set()
        release.wait(timeout=600)

    caplog.set_level(logging.WARNING, logger="app.qa")
    try:
        with inside(final_norm(backend), hang, on_call=1):
            result = sessions[0].ask("What is in front of the ego car?")
            assert entered.is_set()
            assert result.status is TurnStatus.FAILED, result.message
            given_up = f"it did not finish within {HANG_TIMEOUT_S:.0f} s and was given up; try again"
            assert result.message == f"the model failed: {given_up}"
            # The stuck thread is still inside the call: a fresh worker answers every tab meanwhile.
            assert not release.is_set()
            assert_every_tab_answers(sessions)
    finally:
        release.set()
    # The stuck call returns at last; its result is dropped, and the worker still serves.
    wait_until(lambda: "its result is dropped" in caplog.text, 120, "the stuck call's end")
    assert_every_tab_answers(sessions)


def test_a_hung_prefetch_is_given_up_too(hang_backend, split):
    backend = hang_backend
    session = tabs(backend, split)[2]
    assert session.ask("Is there a car?").ok  # the encoder runs once: the next ask is quick
    release = threading.Event()
    entered = threading.Event()

    def hang(_output: torch.Tensor) -> None:
        entered.set()
        release.wait(timeout=600)

    try:
        with inside(final_norm(backend), hang, on_call=1):
            session.backend.qa.prefetch(["distilled"], [session.sample_token])  # its prefill hangs
            assert entered.wait(timeout=60)
            assert session.ask("Is there a truck?").ok  # the baseline, encoded: no wait on the encoder
    finally:
        release.set()


def test_a_base_exception_in_a_prefetch_does_not_kill_the_worker(backend, split):
    """A BaseException that is no Exception (SystemExit from a library, say) inside a prefetch used to end
    the worker thread: every later question then waited its whole timeout."""
    session = tabs(backend, split)[1]
    fired = threading.Event()

    def exit_(_output: torch.Tensor) -> None:
        fired.set()
        raise SystemExit("a library called sys.exit")

    with inside(final_norm(backend), exit_, on_call=1):
        session.encode_ahead()
        assert fired.wait(timeout=60)
    assert session.ask("Is there a truck?").ok


# ---------------------------------------------------------------------------------------------
# Memory cap


def test_relevancy_over_the_memory_cap_is_refused_before_it_allocates(split):
    backend = make_backend(split, limits=QaLimits(memory_cap_bytes=2**16))  # relevancy needs more
    try:
        session = tabs(backend, split)[0]
        assert session.ask("What is in front of the ego car?", with_faithfulness=False).ok
        forwards = [0]
        llm = backend.models.llm.model.model  # what every BevLM call runs
        counter = llm.register_forward_pre_hook(lambda *_: forwards.__setitem__(0, forwards[0] + 1))
        try:
            session.set_method(MapMethod.RELEVANCY)
            with pytest.raises(SessionError) as caught:
                session.heatmap(with_faithfulness=False)
            with pytest.raises(QaRefused):
                backend.qa.attribute(session.last_turn.answers[0].qa, MapMethod.RELEVANCY)
        finally:
            counter.remove()
        message = str(caught.value)
        assert message.startswith("relevancy of this answer (")
        assert "over this server's limit of 64 kB" in message
        assert one_sentence(message)
        assert forwards[0] == 0  # refused before any model call, so before it allocated
        session.set_method(MapMethod.MEAN)  # mean attention needs no pass: still drawn
        assert session.heatmap(with_faithfulness=False) is not None
    finally:
        backend.close()


def test_the_default_cap_refuses_relevancy_at_2500_tokens_and_runs_the_shipped_sizes():
    cap = QaLimits().memory_cap_bytes
    prompt = 80  # system prompt, BEV markers, question and answer: about 60 to 80 tokens with SmolLM2
    at_2500 = relevancy_bytes(SMOLLM2, 2500 + prompt)
    assert at_2500 > cap  # about 18 GB: refused
    assert relevancy_bytes(SMOLLM2, 625 + prompt) < cap  # the 25 x 25 grid: about 1.7 GB
    assert relevancy_bytes(SMOLLM2, 100 + prompt) < cap  # the shipped checkpoints' 10 x 10 grid
