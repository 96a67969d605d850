"""The viewer's model worker: one thread runs every BevLM call, in order, behind a bounded queue.

Why one thread: the two BevLMs share one frozen LLM whose attention implementation is switched per
call (``attention_implementation``), and CPU inference gains nothing from running two at once. Callers
(GUI threads, tests) get ``concurrent.futures.Future``s to wait on or poll; a full queue answers
:class:`QaBusy` at once instead of piling work up. Questions asked with ``wait=True`` (a tab's chat)
may instead take a place in a bounded waiting line, served in arrival order: without it, a tab told
"busy" retries with no place in line, and under load some tabs lose the race again and again.

Per (model, sample) the worker keeps the encoded BEV tokens and the KV cache of the prompt prefix
(:class:`EncodedSample`, LRU-bounded), so a follow-up question on the same key frame only runs the
question and the answer. ``prefetch`` encodes samples ahead (the next key frame while the user reads)
whenever no question is waiting; it never makes the queue busy.
"""

from __future__ import annotations

import enum
import logging
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass

import torch

from app.models import ModelSet
from model.assemble import LoadedBevLm
from model.bev.history import KeyFrameBev
from model.data.sample import Sample
from model.lm.attribution import AttributionMap, Faithfulness, faithfulness, raw_attention, relevancy, rollout
from model.lm.bevlm import Answer, BevPrefix

log = logging.getLogger(__name__)

Progress = Callable[[str], None]


class Method(enum.Enum):
    """Where-it-looked methods (model/lm/attribution.py)."""

    MEAN = "mean"  # captured attention, mean over a layer range and all heads
    ROLLOUT = "rollout"  # attention rollout through all layers
    RELEVANCY = "relevancy"  # gradient-weighted relevancy (Chefer et al.)


class QaBusy(RuntimeError):
    """The worker's queue is full; the message is meant for the user."""


@dataclass(frozen=True, eq=False)  # holds tensors: compare by identity
class EncodedSample:
    bev_tokens: torch.Tensor  # (1, N, hidden) projected BEV tokens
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


@dataclass
class _Job:
    run: Callable[[], object]
    future: Future
    label: str


class QaService:
    """The single inference worker. Create once per server; ``close`` stops it."""

    def __init__(
        self,
        models: ModelSet,
        load_sample: Callable[[str], Sample],
        *,
        queue_size: int = 4,
        cache_entries: int = 8,
        max_new_tokens: int = 32,
        prefetch_slots: int = 4,
        waiting_line: int = 0,
        max_wait_s: float = 900.0,
    ) -> None:
        if queue_size < 1 or cache_entries < 1 or max_new_tokens < 1:
            raise ValueError("queue_size, cache_entries and max_new_tokens must be >= 1")
        if waiting_line < 0 or max_wait_s <= 0:
            raise ValueError("waiting_line must be >= 0 and max_wait_s > 0")
        self.models = models
        self._load_sample = load_sample
        self._queue_size = queue_size
        self._waiting_line = waiting_line
        self._max_wait_s = max_wait_s
        self._line: deque[object] = deque()  # tickets of the questions waiting for a queue slot, oldest first
        self._cache_entries = cache_entries
        self.max_new_tokens = max_new_tokens
        self._jobs: deque[_Job] = deque()
        self._prefetch: deque[tuple[str, str]] = deque(maxlen=prefetch_slots)  # (model, sample), newest last
        self._encoded: OrderedDict[tuple[str, str], EncodedSample] = OrderedDict()
        # Per model, the encoder's history rule with its own LRU of the frames' history-free BEVs
        # (the next key frame's temporal input); used by the worker thread only.
        self._bev = {
            name: KeyFrameBev(
                vm.model.encode,
                vm.model.encoder,
                load_sample,
                vm.image_hw,
                vm.uses_history,
                max_entries=2 * cache_entries,
            )
            for name, vm in models.models.items()
        }
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._loop, name="bevlm-worker", daemon=True)
        self._thread.start()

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
        self, qa: QaAnswer, method: Method, per_token: bool = False, progress: Progress | None = None
    ) -> Future[AttributionMap]:
        """Rollout or relevancy map of an answer (mean attention needs no worker: see ``mean_map``)."""
        if method is Method.MEAN:
            raise ValueError("mean attention is computed from the answer itself: use mean_map")
        job = self._job(
            lambda: self._attribute(qa, method, per_token, progress), f"{method.value} {qa.model_name}"
        )
        self._submit([job])
        return job.future

    def faithfulness(
        self,
        qa: QaAnswer,
        bev_map: torch.Tensor,
        upto_token: int | None = None,
        progress: Progress | None = None,
    ) -> Future[Faithfulness]:
        """Knock-out faithfulness of ``bev_map`` (h, w) for the answer, or for its tokens 0..upto_token."""
        job = self._job(
            lambda: self._faithfulness(qa, bev_map, upto_token, progress), f"faithfulness {qa.model_name}"
        )
        self._submit([job])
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
        with self._cond:
            return (model_name, sample_token) in self._encoded

    def close(self) -> None:
        with self._cond:
            self._closed = True
            for job in self._jobs:
                job.future.cancel()
            self._jobs.clear()
            self._cond.notify_all()
        self._thread.join(timeout=30)

    @staticmethod
    def mean_map(qa: QaAnswer, layers: range | None = None) -> AttributionMap:
        """Mean captured attention over ``layers`` (default all): cheap, any thread."""
        return raw_attention(qa.answer, layers=layers)

    # -- queue ----------------------------------------------------------------------------------

    @staticmethod
    def _job(run: Callable[[], object], label: str) -> _Job:
        return _Job(run=run, future=Future(), label=label)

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

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._closed and not self._jobs and not self._prefetch:
                    self._cond.wait()
                if self._closed:
                    return
                job = self._jobs.popleft() if self._jobs else None
                key = self._prefetch.pop() if job is None else None
                if job is not None and self._line:
                    self._cond.notify_all()  # a queue slot is free: the head of the line may move up
            if job is not None:
                if not job.future.set_running_or_notify_cancel():
                    continue
                try:
                    job.future.set_result(job.run())
                except BaseException as e:  # reported to the caller through the future
                    log.exception("model job %s failed", job.label)
                    job.future.set_exception(e)
            elif key is not None:
                try:
                    self._encoded_sample(*key)
                except Exception:  # a prefetch failure shows up again, with its message, when asked
                    log.exception("prefetch of %s for %s failed", key[1], key[0])

    # -- work (worker thread only) --------------------------------------------------------------

    def _encoded_sample(
        self, model_name: str, sample_token: str, progress: Progress | None = None
    ) -> EncodedSample:
        key = (model_name, sample_token)
        with self._cond:
            hit = self._encoded.get(key)
            if hit is not None:
                self._encoded.move_to_end(key)
                return hit
        _report(progress, f"{model_name}: encoding the six cameras into BEV…")
        t0 = time.perf_counter()
        vm = self.model(model_name)
        sample = self._load_sample(sample_token)
        with torch.no_grad():
            bev = self._bev[model_name].features(sample)
            bev_tokens = vm.model.tokens(bev)  # (1, N, hidden)
            _report(progress, f"{model_name}: reading the BEV tokens…")
            prefix = vm.model.prefill(bev_tokens)
        encoded = EncodedSample(bev_tokens=bev_tokens, prefix=prefix, encode_s=time.perf_counter() - t0)
        with self._cond:
            self._encoded[key] = encoded
            while len(self._encoded) > self._cache_entries:
                self._encoded.popitem(last=False)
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
        if with_faithfulness and answer.token_ids:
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
        )

    def _attribute(
        self, qa: QaAnswer, method: Method, per_token: bool, progress: Progress | None
    ) -> AttributionMap:
        vm = self.model(qa.model_name)
        encoded = self._encoded_sample(qa.model_name, qa.sample_token, progress)
        if not qa.answer.token_ids:
            return qa.attention  # nothing was generated: the (empty) mean map says so already
        _report(progress, f"{qa.model_name}: computing {method.value}…")
        if method is Method.ROLLOUT:
            return rollout(vm.model, encoded.bev_tokens, qa.question, qa.answer)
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


def _report(progress: Progress | None, text: str) -> None:
    if progress is None:
        return
    try:
        progress(text)
    except Exception:  # a broken progress display must not fail the model job
        log.exception("progress callback failed")
