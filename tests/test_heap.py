"""app/heap.py: freed heap pages go back to the OS, and the worker gives them back between answers."""

from __future__ import annotations

import os

import pytest

from app import heap

pytestmark = pytest.mark.skipif(not heap.available(), reason="no glibc malloc_trim here")


_TRIM_BELOW_A_LIVE_BLOCK = """
import sys
import torch
sys.path.insert(0, {repo!r})
from app import heap
def rss_mb():
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) / 1024
# 96 MB of 48 kB blocks (under glibc's mmap threshold: they come from the heap), then one small live
# block above them, so freeing them cannot shrink the heap from its top by itself.
blocks = [torch.ones(12 * 1024) for _ in range(2048)]
above = torch.ones(16)
del blocks
before = rss_mb()
assert heap.release_free_heap(force=True)
print(before, rss_mb(), int(above.sum()))
"""


def run_fresh(script: str, **fields: object) -> str:
    """stdout of ``script`` (formatted with ``fields`` and ``repo``) in a fresh interpreter with the repo
    importable: glibc's heap layout and its mmap threshold are process-wide, so what other tests left in
    this process must not count."""
    import subprocess
    import sys
    from pathlib import Path

    env = {k: v for k, v in os.environ.items() if k != "MALLOC_MMAP_THRESHOLD_"}
    code = script.format(repo=str(Path(__file__).resolve().parents[1]), **fields)
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return run.stdout


def test_freed_pages_below_a_live_block_are_given_back():
    before, after, live = run_fresh(_TRIM_BELOW_A_LIVE_BLOCK).split()
    assert float(before) - float(after) > 48, (before, after)
    assert live == "16"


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


_MAPPINGS_AFTER_A_FREE = """
import ctypes, ctypes.util, sys
import numpy as np
sys.path.insert(0, {repo!r})
from app import heap
if {fix}:
    assert heap.fix_mmap_threshold()
class MallInfo2(ctypes.Structure):  # glibc's struct mallinfo2: ten size_t fields
    _fields_ = [(n, ctypes.c_size_t) for n in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
        "keepcost")]
mallinfo2 = ctypes.CDLL(ctypes.util.find_library("c")).mallinfo2
mallinfo2.restype = MallInfo2
SIZE = 2 << 20
first = np.ones(SIZE, dtype=np.uint8)
del first  # with glibc's dynamic threshold, this free raises the threshold past 2 MB
before = mallinfo2().hblks  # blocks served by mmap
live = [np.ones(SIZE, dtype=np.uint8) for _ in range(8)]
print(mallinfo2().hblks - before)
"""


@pytest.mark.parametrize("fix", [False, True])
def test_a_fixed_mmap_threshold_keeps_large_blocks_out_of_the_arenas(fix):
    """glibc's default raises its mmap threshold when a mapped block is freed, and the next blocks of that
    size come from the heap, where a trim cannot return pages they share; fixed, each is its own
    mapping."""
    out = run_fresh(_MAPPINGS_AFTER_A_FREE, fix=fix)
    assert int(out.split()[-1]) == (8 if fix else 0), out


def test_a_threshold_the_user_set_is_kept(monkeypatch):
    monkeypatch.setenv("MALLOC_MMAP_THRESHOLD_", "262144")
    assert not heap.fix_mmap_threshold()
