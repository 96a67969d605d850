"""app/heap.py: freed heap pages go back to the OS, and the worker gives them back between answers."""

from __future__ import annotations

import pytest
import torch

from app import heap


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        kb = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
    return kb / 1024


pytestmark = pytest.mark.skipif(not heap.available(), reason="no glibc malloc_trim here")


def test_freed_pages_below_a_live_block_are_given_back():
    # 96 MB of 48 kB tensors (under glibc's mmap threshold: they come from the heap), then one small
    # live block above them, so freeing them cannot shrink the heap from its top by itself.
    blocks = [torch.ones(12 * 1024) for _ in range(2048)]
    above = torch.ones(16)
    del blocks
    before = rss_mb()
    assert heap.release_free_heap(force=True)
    after = rss_mb()
    assert before - after > 48, (before, after)
    assert above.sum() == 16


def test_trims_are_spaced_unless_forced():
    assert heap.release_free_heap(force=True)
    assert not heap.release_free_heap()  # within MIN_INTERVAL_S of the last
    assert heap.release_free_heap(force=True)


def test_the_worker_gives_the_heap_back_between_answers(tmp_path, monkeypatch):
    from test_session import _tabs, make_backend, write_tiny_split
    from viewer_server import wait_until

    from app import qa
    from model.lm.llm import TinySpec, load_llm

    trims = []
    monkeypatch.setattr(qa, "release_free_heap", lambda: trims.append(1) or True)
    split = write_tiny_split(tmp_path / "split", scenes=1, samples_per_scene=2)
    backend = make_backend(split, load_llm(TinySpec()))
    try:
        (tab,) = _tabs(backend, split, 1)
        tab.select_sample(0)
        assert tab.ask("Is there a car to the front of the ego car?", with_faithfulness=False).ok
        wait_until(lambda: trims, timeout=10)  # the worker went idle after the answer and trimmed
    finally:
        backend.close()
