"""Give the heap's free pages back to the operating system.

Answering allocates and frees tensors of many sizes on several threads (the model worker, viser's
handlers, image encoding). glibc's malloc keeps what is freed inside its arenas for reuse, so a
server's resident memory climbs for as long as it runs although nothing stays alive: in a 30-minute
soak with every cache full, ``malloc_trim(0)`` on the running server took its RSS from 2,063 MB to
1,479 MB. The worker calls :func:`release_free_heap` when it goes idle, so the figure a user watches
is what the server holds.

A trim cannot return a page that still holds one live block, and a long-running server ends up with
many such pages: glibc's mmap threshold is dynamic, so once a large block served by ``mmap`` is freed,
blocks up to that size come from the arenas from then on, and the cached camera images, mosaics and KV
prefixes (0.5-4 MB each) get interleaved there with short-lived buffers. The server therefore fixes
the threshold at :data:`MMAP_THRESHOLD_BYTES` at start (:func:`fix_mmap_threshold`): every block
above it is a mapping of its own, returned whole when freed. In 30-minute soaks (``bench/soak.py``)
the RSS grew 45.7 MB from the end of the warm-up to the end with 1 MB, and had grown 76-86 MB without a
fixed threshold; 256 kB held it flatter still (-0.8 MB, and 160 MB lower throughout) but made a first
answer ~20 % slower (the prefill's activations are page-faulted afresh on every call), where 1 MB costs
nothing measurable. ``MALLOC_MMAP_THRESHOLD_=262144`` chooses the lower figure.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import threading
import time

# Between two trims: a trim walks every arena (a few ms for this server), and back-to-back answers
# would pay it for pages the next answer takes again.
MIN_INTERVAL_S = 5.0


def _libc_function(name: str, argtypes: list, restype) -> ctypes._CFuncPtr | None:
    """The C library's function ``name`` (glibc's ``malloc_trim``, ``mallopt``), or None on a C library
    without it (musl, macOS)."""
    library = ctypes.util.find_library("c")
    if library is None:
        return None
    try:
        function = getattr(ctypes.CDLL(library), name)
    except (OSError, AttributeError):
        return None
    function.argtypes, function.restype = argtypes, restype
    return function


_TRIM = _libc_function("malloc_trim", [ctypes.c_size_t], ctypes.c_int)
_MALLOPT = _libc_function("mallopt", [ctypes.c_int, ctypes.c_int], ctypes.c_int)
MMAP_THRESHOLD_BYTES = 1 << 20
_M_MMAP_THRESHOLD = -3  # mallopt's parameter number in glibc's malloc.h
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


def fix_mmap_threshold(nbytes: int = MMAP_THRESHOLD_BYTES) -> bool:
    """Serve every block of ``nbytes`` or more by a mapping of its own, from now on (see the module
    docstring). A threshold the user set (``MALLOC_MMAP_THRESHOLD_``) is kept. True when it was set."""
    if "MALLOC_MMAP_THRESHOLD_" in os.environ or _MALLOPT is None:
        return False
    return _MALLOPT(_M_MMAP_THRESHOLD, nbytes) == 1
