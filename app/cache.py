"""The server's memory caches, bounded by bytes rather than by entry count.

An entry count lets a cache keep growing long after warm-up whenever its entries are larger than the
count was sized for (a soak measured +246 MB of RSS after five minutes); a byte budget fixes its
plateau. :class:`ByteLru` is that LRU; :class:`CacheBudgets` are the budgets ``serve.py`` sets.

Nothing here imports numpy or torch: ``app.config`` (read before torch loads, so a typo fails fast)
holds a :class:`CacheBudgets`. Each cache's owner passes the function that sizes its entries.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Generic, TypeVar

log = logging.getLogger(__name__)

MB = 2**20  # the budgets' unit, as app.qa prints sizes

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")


@dataclass(frozen=True)
class CacheBudgets:
    """Megabytes each of the server's caches may hold; 0 turns that cache off.

    Sized so that a full cache still serves tabs stepping between neighbouring key frames with both
    models without recomputing (shipped checkpoints, SmolLM2). Six 640 x 360 images are 4.1 MB a sample
    (96 MB: 24 samples, four tabs on three neighbouring frames each with room to spare); one model's
    encoded sample, mostly the prompt's KV cache, about 6 MB (48 MB: 7 or 8, a tab on both models with
    the shown frame, the prefetched next one and the one before); a frame's history BEV (128 x 50 x 50
    floats) 1.3 MB (16 MB: 13, both models on six frames). In all 160 MB; the entry counts they
    replace (48 samples of images, 8 encoded samples, 16 history BEVs per model) allowed about 290 MB.
    """

    images_mb: float = 96.0  # display-size camera images, per sample (app.session.Backend)
    encoded_mb: float = 48.0  # BEV tokens + prompt KV cache, per (model, sample) (app.qa.QaService)
    history_mb: float = 16.0  # history-free BEVs (the next frame's temporal input), per (model, sample)

    def __post_init__(self) -> None:
        for name in ("images_mb", "encoded_mb", "history_mb"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0 <= value < math.inf):
                raise ValueError(f"{name} must be a finite number of megabytes >= 0, got {value!r}")

    @property
    def images_bytes(self) -> int:
        return round(self.images_mb * MB)

    @property
    def encoded_bytes(self) -> int:
        return round(self.encoded_mb * MB)

    @property
    def history_bytes(self) -> int:
        return round(self.history_mb * MB)


DEFAULT_BUDGETS = CacheBudgets()


class ByteLru(Generic[K, V]):
    """A least-recently-used cache holding at most ``max_bytes`` by ``size_of`` its values.

    ``put`` evicts the least recently used entries until the new one fits; a value larger than the
    whole budget is not kept (the caller still has it). ``get`` counts as a use. Thread-safe: the
    viewer's GUI threads and its model worker share these caches. ``size_of`` runs outside the lock.
    The first eviction is logged once at INFO with the budget: from then on the cache holds about
    ``max_bytes`` and no more, which is when a soak's warm-up for it ends."""

    def __init__(self, name: str, max_bytes: int, size_of: Callable[[V], int]) -> None:
        if max_bytes < 0:
            raise ValueError(f"{name} cache: max_bytes must be >= 0, got {max_bytes}")
        self.name = name
        self.max_bytes = max_bytes
        self._size_of = size_of
        self._entries: OrderedDict[K, tuple[V, int]] = OrderedDict()  # key -> (value, its bytes)
        self._bytes = 0
        self._full = False
        self._announced = False  # the "full" line is logged once per cache, even across clear()
        self._lock = threading.Lock()

    def get(self, key: K) -> V | None:
        with self._lock:
            entry = self._entries.get(key)
            if entry is None:
                return None
            self._entries.move_to_end(key)
            return entry[0]

    def put(self, key: K, value: V) -> bool:
        """Keep ``value`` under ``key`` (replacing any value there); False when it alone is over budget."""
        size = self._size_of(value)
        announce = False
        with self._lock:
            old = self._entries.pop(key, None)
            if old is not None:  # a replaced value no longer counts, kept or not
                self._bytes -= old[1]
            if size > self.max_bytes:
                return False
            while self._bytes + size > self.max_bytes:
                _, (_, evicted) = self._entries.popitem(last=False)
                self._bytes -= evicted
                self._full = True
                if not self._announced:
                    self._announced = announce = True
            self._entries[key] = (value, size)
            self._bytes += size
            entries, used = len(self._entries), self._bytes
        if announce:  # logged outside the lock: a handler may be slow
            log.info(
                "%s cache is full: %d entries, %.1f MB of its %.1f MB budget; least recently used "
                "entries are evicted from now on",
                self.name,
                entries,
                used / MB,
                self.max_bytes / MB,
            )
        return True

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()
            self._bytes = 0
            self._full = False

    def __contains__(self, key: object) -> bool:
        """Whether ``key`` is held; not a use (the order is unchanged)."""
        with self._lock:
            return key in self._entries

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    @property
    def bytes_used(self) -> int:
        with self._lock:
            return self._bytes

    @property
    def full(self) -> bool:
        """True once an entry was evicted to make room (since creation or the last ``clear``)."""
        with self._lock:
            return self._full
