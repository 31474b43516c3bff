"""Keep freed memory in the process between requests (glibc), so each request does not page it in again.

A served predict allocates and frees a few dozen arrays of about 1 MB (the kinematic prior's
per-cell arrays, the 6 x 192 x 192 heatmaps, the decoder's maps). With glibc's defaults the top
of the heap is handed back to the kernel once more than a few MB are free, and the next request
takes about a thousand page faults to get it back (measured in docs/model.md, Speed).
Raising the trim and mmap thresholds keeps that memory mapped; the process's footprint is
still its peak working set, which it reaches anyway.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

__all__ = ["keep_freed_memory"]

log = logging.getLogger(__name__)

_M_TRIM_THRESHOLD = -1  # glibc's mallopt parameter numbers (malloc.h)
_M_MMAP_THRESHOLD = -3
TRIM_THRESHOLD_BYTES = 128 << 20  # free heap kept before returning any to the kernel
MMAP_THRESHOLD_BYTES = 32 << 20  # below this, blocks come from the heap (glibc's maximum)

_done = False


def keep_freed_memory() -> bool:
    """Set the thresholds once per process; False (and nothing changed) where the C library is not glibc."""
    global _done
    if _done:
        return True
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    ok = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))
    ok = ok and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
    log.debug("malloc thresholds for serving: %s", "set" if ok else "refused")
    _done = ok
    return ok
