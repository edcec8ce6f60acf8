"""Per-row work over both cores, with bits that never depend on the cut.

The run-time kernels (vinn/runtime/step.py, vinn/runtime/activation.py) compute each row from its own
inputs alone, and so does a bf16 product on one thread (phase_table.Product). So a crowd's
rows are cut in two and the upper half runs on a second thread at the same time: numba
and oneDNN release the GIL. A controller's whole tick is cut so, once (Controller._tick_span:
steering, inputs, the network's pass, the pose), rather than each kernel: one handoff per
tick (a pass called on its own is cut once, PhaseTable.forward). PyTorch itself stays on one
thread throughout: oneDNN's own threading changes how it splits a product for some batch
sizes (on two threads, the first layer's product of 257 to 408 rows rounded some rows
otherwise than alone), which would give an avatar other bits in a crowd of that size.
"""
from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import torch

MIN_SPLIT_ROWS = 64  # below this, handing half the rows to another thread costs more than it saves
# per thread: whether a caller's rows are cut in two now (a server's two clocks each set
# their own), the helper thread that takes its upper halves (one per caller: neither waits
# on the other's half), and whether this thread is computing a half (no cutting within)
_local = threading.local()


def _pool() -> ThreadPoolExecutor:
    if not hasattr(_local, "pool"):
        _local.pool = ThreadPoolExecutor(1, thread_name_prefix="rows", initializer=torch.set_num_threads, initargs=(1,))
    return _local.pool


@contextmanager
def cores(both: bool):
    """Inside, PyTorch runs on one thread, and batches are cut in two halves that run at
    once where `both` (the controller sets it from ControllerConfig.parallel_rows)."""
    threads, before = torch.get_num_threads(), getattr(_local, "both", False)
    torch.set_num_threads(1)
    _local.both = both
    try:
        yield
    finally:
        _local.both = before
        torch.set_num_threads(threads)


def _halves(n: int) -> bool:
    return getattr(_local, "both", False) and n >= MIN_SPLIT_ROWS and not getattr(_local, "in_half", False)


def _half(fn, *args):
    _local.in_half = True
    try:
        return fn(*args)
    finally:
        _local.in_half = False


def over_rows(kernel, n: int, *args) -> None:
    """kernel(lo, hi, *args) over rows 0..n, in two halves at once where `cores` allows;
    within a half nothing is cut again."""
    if not _halves(n):
        kernel(0, n, *args)
        return
    upper = _pool().submit(_half, kernel, n // 2, n, *args)
    _half(kernel, 0, n // 2, *args)
    upper.result()


def split(fn, n: int) -> torch.Tensor:
    """fn(lo, hi), the rows lo..hi of a row-wise result (the network's pass), over rows
    0..n: in two halves at once where `cores` allows, concatenated. Within a half nothing
    is cut again (the pool's one thread would wait for itself)."""
    if not _halves(n):
        return fn(0, n)
    upper = _pool().submit(_half, fn, n // 2, n)
    lower = _half(fn, 0, n // 2)
    return torch.cat([lower, upper.result()])
