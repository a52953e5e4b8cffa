"""The project's one thread budget and how its numpy/OpenCV stages use it: row chunks, an ordered
thread map, and per-thread copies of an object that must not be shared (an OpenCV filter's buffers).

OpenCV, numpy's ufuncs and the numba kernels release the GIL, so plain threads use every core without
a second threading runtime; the budget is OpenCV's setting (the batch pool lowers it per process).
"""

from __future__ import annotations

import os
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from typing import Any


def thread_budget() -> int:
    """Threads a numpy/OpenCV stage may use: OpenCV's setting (the batch pool lowers it per process)."""
    try:
        import cv2

        return max(1, int(cv2.getNumThreads()))
    except ImportError:  # pragma: no cover - OpenCV is a dependency
        return max(1, os.cpu_count() or 1)


def for_row_chunks(n_rows: int, fn, *, workers: int | None = None) -> list:
    """``fn(r0, r1)`` over one consecutive row range per worker, in `workers` threads (default
    `thread_budget`); the results in row order."""
    workers = thread_budget() if workers is None else max(1, int(workers))
    step = -(-n_rows // workers)
    spans = [(r, min(n_rows, r + step)) for r in range(0, n_rows, step)]
    if len(spans) < 2:
        return [fn(a, b) for a, b in spans]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(len(spans)) as ex:
        return list(ex.map(lambda ab: fn(*ab), spans))


def ordered_map(fn: Callable[[Any], Any], items: Iterable, *, workers: int | None = None,
                ahead: int = 2) -> Iterator:
    """``fn(item)`` for each item, computed in `workers` threads (default `thread_budget`), yielded in
    the items' order; at most ``ahead`` x `workers` results wait for the consumer (bounded memory for a
    stream of large slices). With one worker it is a plain loop in the caller's thread."""
    workers = thread_budget() if workers is None else max(1, int(workers))
    it = iter(items)
    if workers < 2:
        for x in it:
            yield fn(x)
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(workers) as ex:
        pending: deque = deque(ex.submit(fn, x) for _, x in zip(range(max(1, ahead) * workers), it))
        try:
            while pending:
                result = pending.popleft().result()
                for x in it:  # refill one
                    pending.append(ex.submit(fn, x))
                    break
                yield result
        finally:  # the consumer stopped early, or fn raised: drop what has not started
            for f in pending:
                f.cancel()


def per_thread(make: Callable[[], Any]) -> Callable[[], Any]:
    """A function that returns this thread's own ``make()`` result, made on the thread's first call
    (e.g. an OpenCV guided filter, whose buffers two threads must not share)."""
    local = threading.local()

    def get():
        obj = getattr(local, "obj", None)
        if obj is None:
            obj = local.obj = make()
        return obj

    return get
