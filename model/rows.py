"""Per-row kernels over both cores.

The run-time kernels (model/tick.py, model/activation.py) compute each row from its own
inputs alone, so the rows can be cut anywhere and an avatar's bits never depend on the
cut. A crowd's rows are cut in two and the upper half runs on a second thread (numba
releases the GIL), while PyTorch's own threads, which run the products before and after,
are idle. Small batches stay on the calling thread: the controller sets PyTorch to one
thread for them (ControllerConfig.parallel_rows), and that is the rule read here.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import torch

MIN_SPLIT_ROWS = 64  # below this, handing half the rows to another thread costs more than it saves
_POOL = ThreadPoolExecutor(1, thread_name_prefix="rows")


def over_rows(kernel, n: int, *args) -> None:
    """kernel(lo, hi, *args) over rows 0..n, in two halves at once where PyTorch may use
    more than one thread."""
    if n < MIN_SPLIT_ROWS or torch.get_num_threads() < 2:
        kernel(0, n, *args)
        return
    upper = _POOL.submit(kernel, n // 2, n, *args)
    kernel(0, n // 2, *args)
    upper.result()
