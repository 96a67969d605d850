"""The byte-bounded LRU behind the viewer's caches, the budgets that size them, and the caches of a real
backend staying within their budgets while a tab walks through many key frames."""

from __future__ import annotations

import logging
import random
import threading

import numpy as np
import pytest
import torch
from test_session import YES_NO_Q, TinySplit, make_backend, write_tiny_split

from app.cache import MB, ByteLru, CacheBudgets
from app.models import BASELINE, DISTILLED
from app.qa import QaService, encoded_bytes, tensor_bytes
from app.session import image_bytes

# -- ByteLru ------------------------------------------------------------------------------------


def test_evicts_least_recently_used_until_the_new_entry_fits():
    cache: ByteLru[str, bytes] = ByteLru("test", 10, len)
    assert cache.put("a", b"aaaa") and cache.put("b", b"bbbb")
    assert not cache.full
    assert cache.get("a") == b"aaaa"  # a use: "b" is now the least recent
    assert cache.put("c", b"cccc")
    assert "b" not in cache and cache.get("a") == b"aaaa" and cache.get("c") == b"cccc"
    assert (len(cache), cache.bytes_used, cache.full) == (2, 8, True)
    assert cache.put("d", b"d" * 9)  # needs both out
    assert (len(cache), cache.bytes_used) == (1, 9) and cache.get("d") == b"d" * 9


def test_contains_is_not_a_use():
    cache: ByteLru[str, bytes] = ByteLru("test", 8, len)
    cache.put("a", b"aaaa")
    cache.put("b", b"bbbb")
    assert "a" in cache  # does not refresh "a"
    cache.put("c", b"cccc")
    assert "a" not in cache and "b" in cache and "c" in cache


def test_an_entry_over_the_whole_budget_is_not_kept():
    cache: ByteLru[str, bytes] = ByteLru("test", 10, len)
    cache.put("a", b"aaaa")
    assert not cache.put("big", b"x" * 11)
    assert "big" not in cache and cache.get("a") == b"aaaa"  # nothing was evicted for it
    assert (len(cache), cache.bytes_used, cache.full) == (1, 4, False)
    # Replacing a key by an oversize value drops the old value: it is stale.
    assert not cache.put("a", b"y" * 11)
    assert "a" not in cache and cache.bytes_used == 0


def test_overwriting_a_key_counts_only_its_new_size():
    cache: ByteLru[str, bytes] = ByteLru("test", 10, len)
    cache.put("a", b"aaaa")
    cache.put("b", b"bb")
    cache.put("a", b"aaaaaaa")  # 7 + 2 fit: nothing evicted, the old 4 bytes are gone
    assert (len(cache), cache.bytes_used, cache.full) == (2, 9, False)
    assert cache.get("a") == b"aaaaaaa"
    cache.put("a", b"a")
    assert cache.bytes_used == 3
    cache.put("c", b"cccccccc")  # 3 + 8 > 10: "b" goes, the least recent (an overwrite is a use of "a")
    assert "b" not in cache and "a" in cache and cache.bytes_used == 9


def test_zero_budget_keeps_nothing_and_clear_empties():
    off: ByteLru[str, bytes] = ByteLru("off", 0, len)
    assert not off.put("a", b"a") and len(off) == 0 and off.get("a") is None
    assert off.put("empty", b"")  # a zero-byte entry fits a zero budget
    cache: ByteLru[str, bytes] = ByteLru("test", 4, len)
    cache.put("a", b"aaa")
    cache.put("b", b"bbb")
    cache.clear()
    assert (len(cache), cache.bytes_used, cache.full) == (0, 0, False)
    with pytest.raises(ValueError, match="max_bytes"):
        ByteLru("bad", -1, len)


def test_first_fill_is_logged_once_with_the_budget(caplog):
    cache: ByteLru[int, bytes] = ByteLru("test", 3 * MB, len)
    with caplog.at_level(logging.INFO, logger="app.cache"):
        for key in range(10):
            cache.put(key, bytes(MB))
        cache.clear()
        for key in range(10):
            cache.put(key, bytes(MB))
    lines = [r.getMessage() for r in caplog.records if r.name == "app.cache"]
    assert len(lines) == 1, lines
    assert lines[0].startswith("test cache is full: 3 entries, 3.0 MB of its 3.0 MB budget")


def test_concurrent_puts_and_gets_keep_the_books_right():
    budget = 5_000
    cache: ByteLru[int, bytes] = ByteLru("test", budget, len)
    errors: list[BaseException] = []

    def work(seed: int) -> None:
        rng = random.Random(seed)
        try:
            for _ in range(3_000):
                key = rng.randrange(40)
                if rng.random() < 0.5:
                    cache.put(key, bytes(rng.randrange(1, 600)))
                else:
                    value = cache.get(key)
                    assert value is None or len(value) > 0
                assert cache.bytes_used <= budget
        except BaseException as e:
            errors.append(e)

    threads = [threading.Thread(target=work, args=(seed,)) for seed in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    assert not errors
    held = [cache.get(key) for key in range(40)]
    kept = [value for value in held if value is not None]
    assert len(kept) == len(cache) and sum(map(len, kept)) == cache.bytes_used <= budget


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf"), "48"])
def test_budgets_must_be_finite_megabytes(bad):
    with pytest.raises(ValueError, match="images_mb"):
        CacheBudgets(images_mb=bad)


def test_default_budgets_total_well_below_the_290_mb_the_entry_counts_allowed():
    budgets = CacheBudgets()
    assert budgets.images_bytes == 96 * MB and budgets.encoded_bytes == 48 * MB
    assert budgets.images_mb + budgets.encoded_mb + budgets.history_mb <= 200


# -- the backend's caches -----------------------------------------------------------------------

SAMPLE_IMAGES_MB = 6 * 160 * 90 * 3 / MB  # one tiny-split sample's six camera images


@pytest.fixture(scope="module")
def long_split(tmp_path_factory) -> TinySplit:
    return write_tiny_split(tmp_path_factory.mktemp("cache_split"), scenes=2, samples_per_scene=5)


def test_image_cache_stays_under_a_tiny_budget(long_split):
    budget_mb = 2.5 * SAMPLE_IMAGES_MB  # room for two samples
    backend = make_backend(long_split, caches=CacheBudgets(images_mb=budget_mb))
    try:
        session = backend.new_session()
        first = None
        for scene in long_split.scene_names:
            session.open_scene(scene)
            for index in range(session.num_samples):
                view = session.select_sample(index)
                assert image_bytes(view.images) == pytest.approx(SAMPLE_IMAGES_MB * MB)
                first = first if first is not None else {k: v.copy() for k, v in view.images.items()}
                assert backend._images.bytes_used <= budget_mb * MB
        assert len(backend._images) == 2 and backend._images.full
        session.open_scene(long_split.scene_names[0])  # evicted long ago: decoded again, the same
        assert all(np.array_equal(session.view().images[k], first[k]) for k in first)
    finally:
        backend.close()


def test_encoded_and_history_caches_stay_under_their_budgets(long_split):
    backend = make_backend(long_split)
    services: list[QaService] = []
    try:
        tokens = [t for scene in long_split.samples for t in scene]
        reference = backend.qa.ask(BASELINE, tokens[1], YES_NO_Q).result(timeout=300)
        entry = backend.qa._encoded.get((BASELINE, tokens[1]))
        history = backend.qa._history.get((BASELINE, tokens[0]))  # tokens[1]'s history
        assert entry is not None and history is not None
        # Room for two entries of each, whatever the tiny model's sizes are.
        budgets = CacheBudgets(
            encoded_mb=2.5 * encoded_bytes(entry) / MB, history_mb=2.5 * tensor_bytes(history) / MB
        )
        length = backend.qa.max_new_tokens
        small = QaService(backend.models, backend.sample, caches=budgets, max_new_tokens=length)
        off = QaService(
            backend.models,
            backend.sample,
            caches=CacheBudgets(encoded_mb=0, history_mb=0),
            max_new_tokens=length,
        )
        services += [small, off]
        for token in tokens:
            for name in (BASELINE, DISTILLED):
                small.ask(name, token, YES_NO_Q, with_faithfulness=False).result(timeout=300)
                assert small._encoded.bytes_used <= budgets.encoded_bytes
                assert small._history.bytes_used <= budgets.history_bytes
        assert len(small._encoded) == 2 and small._encoded.full
        assert len(small._history) == 2  # one budget for both models
        # Whatever is cached or not, the answers are the same.
        for service in (small, off):
            again = service.ask(BASELINE, tokens[1], YES_NO_Q).result(timeout=300)
            assert again.answer.token_ids == reference.answer.token_ids
            assert torch.allclose(again.attention.whole, reference.attention.whole)
            assert again.faithfulness is not None and reference.faithfulness is not None
        assert len(off._encoded) == 0 and len(off._history) == 0
    finally:
        for service in services:
            service.close()
        backend.close()


# -- serve.py -----------------------------------------------------------------------------------


@pytest.mark.parametrize("flag", ["--image-cache-mb", "--encoded-cache-mb", "--history-cache-mb"])
@pytest.mark.parametrize("value", ["-1", "abc", "nan", "inf"])
def test_serve_refuses_bad_cache_budgets_with_one_line(flag, value, capsys):
    import serve

    assert serve.main([flag, value]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(err) == 1 and flag in err[0], err


def test_serve_passes_cache_budgets_on():
    import serve

    config = serve.parse_args(
        ["--image-cache-mb", "64", "--encoded-cache-mb", "0", "--history-cache-mb", "8.5"]
    )
    assert config.caches == CacheBudgets(images_mb=64.0, encoded_mb=0.0, history_mb=8.5)
    assert serve.parse_args([]).caches == CacheBudgets()
