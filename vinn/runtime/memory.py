"""Memory faulted in ahead of use, from any thread, without changing its contents.

A first touch of fresh memory is a page fault per page, in 2 MB steps where NumPy asks
for huge pages (its arrays of 4 MB or more): written first inside a tick, that is the
real-time clock's time (docs/contract.md). MADV_POPULATE_WRITE
(Linux 5.14 and later) maps the pages writable ahead, leaving every byte as it is, so it
is safe beside a thread that writes the same memory; elsewhere it does nothing.
"""
from __future__ import annotations

import ctypes
import mmap

import numpy as np

_MADV_POPULATE_WRITE = 23
try:
    _libc = ctypes.CDLL(None, use_errno=True)
    _libc.madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
except (OSError, AttributeError):  # not a libc with madvise
    _libc = None


STEP = 2 << 20  # bytes faulted in per call: the kernel holds the process's memory map while it
# populates, so another thread's mmap or munmap (a NumPy array's malloc) waits for the call


def populate(a: np.ndarray) -> bool:
    """Fault in the whole pages of a (contiguous) array; False where the system cannot."""
    if _libc is None or not a.nbytes:
        return False
    page = mmap.PAGESIZE
    lo = (a.ctypes.data + page - 1) // page * page
    hi = (a.ctypes.data + a.nbytes) // page * page
    for at in range(lo, hi, STEP):  # ctypes drops the GIL
        if _libc.madvise(at, min(STEP, hi - at), _MADV_POPULATE_WRITE) != 0:
            return False
    return True
