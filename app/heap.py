"""Give the heap's free pages back to the operating system.

Answering allocates and frees tensors of many sizes on several threads (the model worker, viser's
handlers, image encoding). glibc's malloc keeps what is freed inside its arenas for reuse, so a
server's resident memory climbs for as long as it runs although nothing stays alive: in a 30-minute
soak with every cache full, ``malloc_trim(0)`` on the running server took its RSS from 2,063 MB to
1,479 MB. The worker calls :func:`release_free_heap` when it goes idle, so the figure a user watches
is what the server holds.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import threading
import time

# Between two trims: a trim walks every arena (a few ms for this server), and back-to-back answers
# would pay it for pages the next answer takes again.
MIN_INTERVAL_S = 5.0


def _malloc_trim() -> ctypes._CFuncPtr | None:
    """glibc's ``malloc_trim``, or None on a C library without it (musl, macOS)."""
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        trim = ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError):
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


_TRIM = _malloc_trim()
_lock = threading.Lock()
_last = float("-inf")


def available() -> bool:
    return _TRIM is not None


def release_free_heap(force: bool = False) -> bool:
    """Return the free heap pages to the OS, at most once per :data:`MIN_INTERVAL_S` unless ``force``;
    True when a trim ran."""
    global _last
    if _TRIM is None:
        return False
    with _lock:
        now = time.monotonic()
        if not force and now - _last < MIN_INTERVAL_S:
            return False
        _last = now
    _TRIM(0)
    return True
