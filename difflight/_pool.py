"""The host's share of a vectorized batch (:func:`difflight.fit_batch`), spread over the
host's cores in threads.

A vmapped solve of 128 targets at 256^2 takes 4.2 ms a fit on an H200, but each member's
setup (reading and checking the target, the first guess from the image) and diagnostics
(Jacobian, Gram matrix, robust covariance, image metrics, goodness) took 37 + 122 ms of one
host core (``experiments/results/batch-profile-gpu-h200-s14.md``): the host, not the
device, limited the batch to 6 fits/s. That work is numpy, scipy and scikit-image on whole
images, which release the GIL, so members run side by side in a thread pool. The first
member runs alone before the others: it fills the caches the others read (the scene's
rasterization, the compiled diagnostics), which would otherwise be built once per thread.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

__all__ = ["host_map", "host_workers"]

T = TypeVar("T")
R = TypeVar("R")

# More threads than this lose to the GIL: on an H200 host with 16 cores, a batch of 128 at
# 256^2 (experiments/batch_profile.py, session 20) made 7.9 fits/s on 1 thread, 15.0 on 4,
# 12.8 on 8 and 9.4 on 16 (the diagnostics' time per fit, summed over threads: 81, 137,
# 326 and 835 ms).
_MAX_WORKERS = 4


def host_workers(n: int) -> int:
    """Threads for ``n`` members: the cores this process may use, at most 4 and ``n``;
    ``DIFFLIGHT_HOST_THREADS`` overrides (1: one after another)."""
    env = os.environ.get("DIFFLIGHT_HOST_THREADS")
    if env:
        try:
            cores = max(1, int(env))
        except ValueError:
            raise ValueError(f"DIFFLIGHT_HOST_THREADS must be a whole number, got {env!r}"
                             ) from None
    else:
        cores = min(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                    else (os.cpu_count() or 1), _MAX_WORKERS)
    return max(1, min(cores, n))


def host_map(fn: Callable[[T], R], items: Sequence[T]) -> list[R]:
    """``[fn(x) for x in items]``, in order, the first alone and the rest in threads. An
    exception in ``fn`` propagates (the first in order), as the loop's would."""
    items = list(items)
    if not items:
        return []
    first = fn(items[0])
    workers = host_workers(len(items) - 1)
    if workers <= 1 or len(items) == 1:
        return [first] + [fn(x) for x in items[1:]]
    with ThreadPoolExecutor(workers, thread_name_prefix="difflight-host") as pool:
        return [first] + list(pool.map(fn, items[1:]))
