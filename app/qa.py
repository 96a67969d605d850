"""The viewer's model worker: one thread runs every BevLM call, in order, behind a bounded queue.

Why one thread: the two BevLMs share one frozen LLM whose attention implementation is switched per
call (``attention_implementation``), and CPU inference gains nothing from running two at once. Callers
(GUI threads, tests) get ``concurrent.futures.Future``s to wait on or poll; a full queue answers
:class:`QaBusy` at once instead of piling work up. Questions asked with ``wait=True`` (a tab's chat)
may instead take a place in a bounded waiting line, served in arrival order: without it, a tab told
"busy" retries with no place in line, and under load some tabs lose the race again and again. Map
requests (rollout, relevancy, faithfulness) always wait in that line: a tab asks for them right after
its answer, and with four tabs asking they were refused busy, leaving the map without its score and
the status line saying "busy" under an answered question.

Per (model, sample) the worker keeps the encoded BEV tokens and the KV cache of the prompt prefix
(:class:`EncodedSample`, in an LRU of at most ``CacheBudgets.encoded_mb``), so a follow-up question on
the same key frame only runs the question and the answer. ``prefetch`` encodes samples ahead (the next
key frame while the user reads) whenever no question is waiting; it never makes the queue busy.

Faults inside a model call never take the worker down (:class:`QaLimits`): an exception fails that
request only; output that is not a number (NaN logits) fails it with a message saying so; a request
that runs past ``job_timeout_s`` is failed by a watchdog, which leaves the stuck thread behind and
starts a fresh worker for the queue (a thread cannot be killed from outside: until its call returns
it may still run beside the new worker, and what it returns is dropped). A rollout, relevancy or
faithfulness request whose memory, by the model's own estimate, would exceed ``memory_cap_bytes`` is
refused (:class:`QaRefused`) before anything is queued or allocated.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass

import torch

from app.cache import DEFAULT_BUDGETS, ByteLru, CacheBudgets
from app.heap import release_free_heap
from app.models import ModelSet
from model.assemble import LoadedBevLm
from model.bev.history import KeyFrameBev
from model.data.sample import Sample
from model.lm.attribution import (
    AttributionMap,
    Faithfulness,
    LlmSizes,
    MapMethod,
    faithfulness,
    faithfulness_bytes,
    raw_attention,
    relevancy,
    relevancy_bytes,
    rollout,
    rollout_bytes,
    scored_length,
    tam_bytes,
    token_activation_map,
)
from model.lm.bevlm import Answer, BevPrefix

log = logging.getLogger(__name__)

Progress = Callable[[str], None]


class QaBusy(RuntimeError):
    """The worker's queue is full; the message is meant for the user."""


class QaRefused(RuntimeError):
    """A request this server will not run at all (over its memory cap); the message says why."""


class QaTimeout(RuntimeError):
    """A model call ran past the job timeout and was given up; the message is meant for the user."""


class QaNonFinite(RuntimeError):
    """The model's output was not a number (NaN or infinite logits); the message is meant for the user."""


@dataclass(frozen=True)
class QaLimits:
    """What one model request may take before the worker gives it up or refuses it."""

    # A job running longer than this is failed and its thread abandoned. Far above the slowest honest
    # job (per-token relevancy on SmolLM2 with a busy CPU: about a minute), so it only catches hangs.
    job_timeout_s: float = 300.0
    # Largest rollout / relevancy / faithfulness allocation, by the model's estimate, this server runs.
    memory_cap_bytes: int = 4 * 2**30

    def __post_init__(self) -> None:
        if not (self.job_timeout_s > 0 and self.memory_cap_bytes > 0):
            raise ValueError("job_timeout_s and memory_cap_bytes must be > 0")


@dataclass(frozen=True, eq=False)  # holds tensors: compare by identity
class EncodedSample:
    bev_tokens: torch.Tensor  # (1, N, hidden) projected BEV tokens
    # (rows, cols) on the BEV grid: how each cell shares its token's value when a token-grid map is
    # shown on the BEV grid (``TokenDownsampler.cell_weights``)
    cell_weights: torch.Tensor
    prefix: BevPrefix  # KV cache of system prompt + BEV block
    encode_s: float  # wall time it took to build


@dataclass(frozen=True, eq=False)
class QaAnswer:
    """One model's answer to one question about one sample, with what the worker computed for it."""

    model_name: str
    sample_token: str
    question: str
    answer: Answer
    attention: AttributionMap  # mean attention over all layers (whole answer and per token)
    faithfulness: Faithfulness | None  # of ``attention.whole``; None when not requested or no tokens
    encode_s: float  # 0 when the sample's BEV prefix came from the cache
    answer_s: float  # generation + mean map
    faithfulness_s: float
    cell_weights: torch.Tensor  # (rows, cols): its sample's ``EncodedSample.cell_weights``


@dataclass
class _Job:
    run: Callable[[], object]
    future: Future
    label: str


@dataclass(frozen=True)
class _Running:
    """What the worker thread of ``generation`` is doing now, for the watchdog."""

    label: str
    started: float  # time.monotonic()
    future: Future | None  # None for a prefetch
    generation: int


class QaService:
    """The single inference worker. Create once per server; ``close`` stops it."""

    def __init__(
        self,
        models: ModelSet,
        load_sample: Callable[[str], Sample],
        *,
        queue_size: int = 4,
        caches: CacheBudgets = DEFAULT_BUDGETS,
        max_new_tokens: int = 32,
        prefetch_slots: int = 4,
        waiting_line: int = 0,
        max_wait_s: float = 900.0,
        limits: QaLimits | None = None,
    ) -> None:
        if queue_size < 1 or max_new_tokens < 1:
            raise ValueError("queue_size and max_new_tokens must be >= 1")
        if waiting_line < 0 or max_wait_s <= 0:
            raise ValueError("waiting_line must be >= 0 and max_wait_s > 0")
        self.models = models
        self._load_sample = load_sample
        self._queue_size = queue_size
        self._waiting_line = waiting_line
        self._max_wait_s = max_wait_s
        self._line: deque[object] = deque()  # tickets of the questions waiting for a queue slot, oldest first
        self.max_new_tokens = max_new_tokens
        self._jobs: deque[_Job] = deque()
        self._prefetch: deque[tuple[str, str]] = deque(maxlen=prefetch_slots)  # (model, sample), newest last
        # (model, sample token) -> its encoded sample
        self._encoded: ByteLru[tuple[str, str], EncodedSample] = ByteLru(
            "encoded-sample", caches.encoded_bytes, encoded_bytes
        )
        # Per model, the encoder's history rule; the frames' history-free BEVs (the next key frame's
        # temporal input) of both models share one budget. Used by the worker thread, and by a given-up
        # one still running beside it, which the cache's lock keeps safe.
        self._history: ByteLru[tuple[str, str], torch.Tensor] = ByteLru(
            "history-BEV", caches.history_bytes, tensor_bytes
        )
        self._bev = {
            name: KeyFrameBev(
                vm.model.encode,
                vm.model.encoder,
                load_sample,
                vm.image_hw,
                vm.uses_history,
                cache=_ModelBevs(self._history, name),
            )
            for name, vm in models.models.items()
        }
        self._limits = limits if limits is not None else QaLimits()
        self._sizes = {name: LlmSizes.of(vm.model) for name, vm in models.models.items()}
        # Logits that are not numbers decode as token 0 (often the stop token) and would read as an
        # empty answer: one guard per distinct output head (the two BevLMs share the LLM's) fails the
        # call instead.
        heads = {id(h): h for h in (vm.model.llm.get_output_embeddings() for vm in models.models.values())}
        self._guards = [head.register_forward_hook(_refuse_non_finite) for head in heads.values()]
        self._cond = threading.Condition()
        self._closed = False
        self._stopped = threading.Event()  # set by close: the watchdog ends
        self._generation = 0  # of the worker thread that owns the queue; older ones were given up
        self._running: _Running | None = None
        self._thread = self._start_worker()
        self._watchdog = threading.Thread(target=self._watch, name="bevlm-watchdog", daemon=True)
        self._watchdog.start()

    # -- public API (any thread) ----------------------------------------------------------------

    def model(self, name: str) -> LoadedBevLm:
        try:
            return self.models.models[name]
        except KeyError:
            raise ValueError(f"unknown model {name!r}; choose one of {list(self.models.models)}") from None

    def ask(
        self,
        model_name: str,
        sample_token: str,
        question: str,
        progress: Progress | None = None,
        with_faithfulness: bool = True,
        wait: bool = False,
    ) -> Future[QaAnswer]:
        """Queue a question; the future resolves to a :class:`QaAnswer`. Raises QaBusy when full."""
        return self.ask_many([model_name], sample_token, question, progress, with_faithfulness, wait)[0]

    def ask_many(
        self,
        model_names: Sequence[str],
        sample_token: str,
        question: str,
        progress: Progress | None = None,
        with_faithfulness: bool = True,
        wait: bool = False,
    ) -> list[Future[QaAnswer]]:
        """The same question to several models, queued all together or not at all (QaBusy).

        With ``wait``, a full queue does not answer busy at once: the call blocks in the waiting line
        (``progress`` hears how many requests are ahead) until its turn, and is busy only when the
        line is full too, or after ``max_wait_s``."""
        for name in model_names:
            self.model(name)
        jobs = [
            self._job(
                lambda name=name: self._answer(name, sample_token, question, progress, with_faithfulness),
                f"answer {name}",
            )
            for name in model_names
        ]
        self._submit(jobs, wait, progress)
        return [job.future for job in jobs]

    def attribute(
        self, qa: QaAnswer, method: MapMethod, per_token: bool = False, progress: Progress | None = None
    ) -> Future[AttributionMap]:
        """Rollout or relevancy map of an answer (mean attention needs no worker: see ``mean_map``).
        QaRefused when its memory estimate is over the cap."""
        if method is MapMethod.MEAN:
            raise ValueError("mean attention is computed from the answer itself: use mean_map")
        self._check_memory(method.value, qa.model_name, qa.question, len(qa.answer.token_ids))
        job = self._job(
            lambda: self._attribute(qa, method, per_token, progress), f"{method.value} {qa.model_name}"
        )
        self._submit([job], wait=True, progress=progress)
        return job.future

    def faithfulness(
        self,
        qa: QaAnswer,
        bev_map: torch.Tensor,
        upto_token: int | None = None,
        progress: Progress | None = None,
    ) -> Future[Faithfulness]:
        """Knock-out faithfulness of ``bev_map`` (h, w) for the answer, or for its tokens 0..upto_token.
        QaRefused when its memory estimate is over the cap."""
        ids = qa.answer.token_ids if upto_token is None else qa.answer.token_ids[: upto_token + 1]
        self._check_memory("faithfulness", qa.model_name, qa.question, len(ids))
        job = self._job(
            lambda: self._faithfulness(qa, bev_map, upto_token, progress), f"faithfulness {qa.model_name}"
        )
        self._submit([job], wait=True, progress=progress)
        return job.future

    def prefetch(self, model_names: Sequence[str], sample_tokens: Sequence[str]) -> None:
        """Encode these samples ahead for these models when idle (newest requests first; never busy)."""
        with self._cond:
            for token in reversed(sample_tokens):
                for name in model_names:
                    key = (name, token)
                    if key in self._encoded:
                        continue
                    if key in self._prefetch:
                        self._prefetch.remove(key)
                    self._prefetch.append(key)
            self._cond.notify_all()  # the worker and the waiting line share the condition

    def is_cached(self, model_name: str, sample_token: str) -> bool:
        return (model_name, sample_token) in self._encoded

    def close(self) -> None:
        with self._cond:
            self._closed = True
            for job in self._jobs:
                job.future.cancel()
            self._jobs.clear()
            self._cond.notify_all()
            thread = self._thread
        self._stopped.set()
        thread.join(timeout=30)
        self._watchdog.join(timeout=30)
        for guard in self._guards:
            guard.remove()

    @staticmethod
    def mean_map(qa: QaAnswer, layers: range | None = None) -> AttributionMap:
        """Mean captured attention over ``layers`` (default all): cheap, any thread."""
        return raw_attention(qa.answer, layers=layers)

    # -- queue ----------------------------------------------------------------------------------

    @staticmethod
    def _job(run: Callable[[], object], label: str) -> _Job:
        return _Job(run=run, future=Future(), label=label)

    def _memory(self, what: str, model_name: str, question: str, answer_tokens: int) -> tuple[int, int]:
        """(tokens scored, bytes) that ``what`` ("rollout", "relevancy", "tam", "faithfulness") would take."""
        length = scored_length(self.model(model_name).model, question, answer_tokens)
        estimate = {
            "rollout": rollout_bytes,
            "relevancy": relevancy_bytes,
            "tam": tam_bytes,
            "faithfulness": faithfulness_bytes,
        }
        return length, estimate[what](self._sizes[model_name], length)

    def _check_memory(self, what: str, model_name: str, question: str, answer_tokens: int) -> None:
        length, needed = self._memory(what, model_name, question, answer_tokens)
        cap = self._limits.memory_cap_bytes
        if needed > cap:
            raise QaRefused(
                f"{what} of this answer ({length:,} tokens) would need about {_size(needed)}, over this "
                f"server's limit of {_size(cap)}, so it was not run"
            )

    def _submit(self, jobs: list[_Job], wait: bool = False, progress: Progress | None = None) -> None:
        ticket: object | None = None
        reported: int | None = None
        deadline = time.monotonic() + self._max_wait_s
        try:
            while True:
                with self._cond:
                    if self._closed:
                        raise QaBusy("the model worker has stopped")
                    first = self._line[0] is ticket if self._line else ticket is None
                    if first and len(self._jobs) + len(jobs) <= self._queue_size:
                        self._jobs.extend(jobs)
                        self._cond.notify_all()
                        return
                    if ticket is None:
                        if not wait or len(self._line) >= self._waiting_line:
                            raise QaBusy(
                                f"the model is busy ({len(self._jobs)} requests queued, {len(self._line)} "
                                "waiting in line); try again in a moment"
                            )
                        ticket = object()
                        self._line.append(ticket)
                    ahead = len(self._jobs) + self._line.index(ticket)
                    if ahead == reported:
                        left = deadline - time.monotonic()
                        if left <= 0:
                            raise QaBusy(f"waited {self._max_wait_s:.0f} s for the model; try again later")
                        self._cond.wait(timeout=min(left, 1.0))
                        continue
                reported = ahead  # reported outside the lock: the callback updates the GUI
                _report(progress, f"waiting for the model: {ahead} request{'s' if ahead != 1 else ''} ahead…")
        finally:
            if ticket is not None:
                with self._cond:
                    self._line.remove(ticket)
                    self._cond.notify_all()

    def _start_worker(self) -> threading.Thread:
        """A worker thread for the current generation (called under the lock, or before anything runs)."""
        thread = threading.Thread(
            target=self._loop, args=(self._generation,), name=f"bevlm-worker-{self._generation}", daemon=True
        )
        thread.start()
        return thread

    def _loop(self, generation: int) -> None:
        while True:
            with self._cond:
                while (
                    not self._closed
                    and generation == self._generation
                    and not self._jobs
                    and not self._prefetch
                ):
                    self._cond.wait()
                if self._closed or generation != self._generation:
                    return
                job = self._jobs.popleft() if self._jobs else None
                key = self._prefetch.pop() if job is None else None
                if job is not None and self._line:
                    self._cond.notify_all()  # a queue slot is free: the head of the line may move up
                if job is not None and not job.future.set_running_or_notify_cancel():
                    continue
                label = job.label if job is not None else f"prefetch of {key[1]} for {key[0]}"
                future = job.future if job is not None else None
                self._running = _Running(label, time.monotonic(), future, generation)
            result: object = None
            error: BaseException | None = None
            try:  # everything is caught: whatever a model call raises, this thread goes on serving
                result = job.run() if job is not None else self._encoded_sample(*key)
            except BaseException as e:
                error = e
            with self._cond:
                if generation != self._generation:  # given up by the watchdog, which failed the future
                    log.warning("model job %s ended after it was given up; its result is dropped", label)
                    return
                self._running = None
            if error is not None:
                # A prefetch failure shows up again, with its message, when the sample is asked about.
                log.error("model job %s failed", label, exc_info=error)
            if future is not None:
                if error is None:
                    future.set_result(result)
                else:
                    future.set_exception(error)
            with self._cond:
                idle = not self._jobs and not self._prefetch
            if idle:  # between answers, not inside one: give back what the call freed
                release_free_heap()

    def _watch(self) -> None:
        """Fail a job that runs past the timeout and hand the queue to a fresh worker thread."""
        timeout = self._limits.job_timeout_s
        while not self._stopped.wait(min(1.0, timeout / 4)):
            with self._cond:
                running = self._running
                if running is None or time.monotonic() - running.started <= timeout:
                    continue
                self._generation += 1  # the stuck thread drops whatever it returns later
                self._running = None
                self._thread = self._start_worker()
            log.error(
                "model job %s ran past %.0f s: given up; a new worker serves the queue",
                running.label,
                timeout,
            )
            if running.future is not None:
                running.future.set_exception(
                    QaTimeout(f"it did not finish within {timeout:.0f} s and was given up; try again")
                )

    # -- work (worker thread only) --------------------------------------------------------------

    def _encoded_sample(
        self, model_name: str, sample_token: str, progress: Progress | None = None
    ) -> EncodedSample:
        key = (model_name, sample_token)
        hit = self._encoded.get(key)
        if hit is not None:
            return hit
        _report(progress, f"{model_name}: encoding the six cameras into BEV…")
        t0 = time.perf_counter()
        vm = self.model(model_name)
        sample = self._load_sample(sample_token)
        with torch.no_grad():
            bev = self._bev[model_name].features(sample)
            bev_tokens = vm.model.tokens(bev)  # (1, N, hidden)
            weights = vm.model.downsampler.cell_weights(bev)  # a viewable model reads BEV tokens
            _report(progress, f"{model_name}: reading the BEV tokens…")
            prefix = vm.model.prefill(bev_tokens)
        encoded = EncodedSample(
            bev_tokens=bev_tokens, cell_weights=weights, prefix=prefix, encode_s=time.perf_counter() - t0
        )
        self._encoded.put(key, encoded)
        return encoded

    def _answer(
        self,
        model_name: str,
        sample_token: str,
        question: str,
        progress: Progress | None,
        with_faithfulness: bool,
    ) -> QaAnswer:
        cached = self.is_cached(model_name, sample_token)
        encoded = self._encoded_sample(model_name, sample_token, progress)
        _report(progress, f"{model_name}: answering…")
        vm = self.model(model_name)
        t0 = time.perf_counter()
        answer = vm.model.answer(encoded.prefix, question, max_new_tokens=self.max_new_tokens)
        attention = raw_attention(answer)
        answer_s = time.perf_counter() - t0
        faith, faith_s = None, 0.0
        # Over the memory cap the score is left out here; asked for on its own, it is refused with why.
        _, needed = self._memory("faithfulness", model_name, question, len(answer.token_ids))
        if with_faithfulness and answer.token_ids and needed <= self._limits.memory_cap_bytes:
            _report(progress, f"{model_name}: checking faithfulness…")
            t1 = time.perf_counter()
            faith = faithfulness(vm.model, encoded.bev_tokens, question, answer.token_ids, attention.whole)
            faith_s = time.perf_counter() - t1
        return QaAnswer(
            model_name=model_name,
            sample_token=sample_token,
            question=question,
            answer=answer,
            attention=attention,
            faithfulness=faith,
            encode_s=0.0 if cached else encoded.encode_s,
            answer_s=answer_s,
            faithfulness_s=faith_s,
            cell_weights=encoded.cell_weights,
        )

    def _attribute(
        self, qa: QaAnswer, method: MapMethod, per_token: bool, progress: Progress | None
    ) -> AttributionMap:
        vm = self.model(qa.model_name)
        encoded = self._encoded_sample(qa.model_name, qa.sample_token, progress)
        if not qa.answer.token_ids:
            return qa.attention  # nothing was generated: the (empty) mean map says so already
        _report(progress, f"{qa.model_name}: computing {method.value}…")
        if method is MapMethod.ROLLOUT:
            return rollout(vm.model, encoded.bev_tokens, qa.question, qa.answer)
        if method is MapMethod.TAM:
            return token_activation_map(vm.model, encoded.bev_tokens, qa.question, qa.answer)
        return relevancy(vm.model, encoded.bev_tokens, qa.question, qa.answer, per_token=per_token)

    def _faithfulness(
        self, qa: QaAnswer, bev_map: torch.Tensor, upto_token: int | None, progress: Progress | None
    ) -> Faithfulness:
        vm = self.model(qa.model_name)
        encoded = self._encoded_sample(qa.model_name, qa.sample_token, progress)
        ids = qa.answer.token_ids if upto_token is None else qa.answer.token_ids[: upto_token + 1]
        if not ids:
            raise ValueError("the answer has no tokens to score")
        _report(progress, f"{qa.model_name}: checking faithfulness…")
        return faithfulness(vm.model, encoded.bev_tokens, qa.question, ids, bev_map)


class _ModelBevs:
    """One model's view of the history BEVs the models share in one byte-bounded cache, keyed by
    (model, sample token): the :class:`~model.bev.history.BevCache` its :class:`KeyFrameBev` keeps."""

    def __init__(self, cache: ByteLru[tuple[str, str], torch.Tensor], model_name: str) -> None:
        self._cache, self._model_name = cache, model_name

    def get(self, token: str) -> torch.Tensor | None:
        return self._cache.get((self._model_name, token))

    def put(self, token: str, bev: torch.Tensor) -> None:
        self._cache.put((self._model_name, token), bev)


def tensor_bytes(tensor: torch.Tensor) -> int:
    return tensor.element_size() * tensor.nelement()


def encoded_bytes(encoded: EncodedSample) -> int:
    """Bytes of the tensors one cached :class:`EncodedSample` holds: its BEV tokens, cell weights and
    the prompt's keys and values at every layer (the bulk: about 6 MB for SmolLM2)."""
    kv = sum(tensor_bytes(k) + tensor_bytes(v) for k, v in encoded.prefix.layers)
    return tensor_bytes(encoded.bev_tokens) + tensor_bytes(encoded.cell_weights) + kv


def _refuse_non_finite(_module: torch.nn.Module, _inputs: tuple, logits: torch.Tensor) -> None:
    """Forward hook on an output head: NaN or infinite logits fail the model call."""
    if not bool(torch.isfinite(logits).all()):
        raise QaNonFinite("its output was not a number (NaN logits)")


def _size(n: int) -> str:
    if n >= 2**30 // 10:
        return f"{n / 2**30:.1f} GB"
    return f"{n / 2**20:.0f} MB" if n >= 2**20 else f"{n / 2**10:.0f} kB"


def _report(progress: Progress | None, text: str) -> None:
    if progress is None:
        return
    try:
        progress(text)
    except Exception:  # a broken progress display must not fail the model job
        log.exception("progress callback failed")
