"""Where a batch runs: this machine's process pool (the default), a Dask ``LocalCluster``, or an
existing Dask cluster (``tcp://HOST:PORT``, e.g. one started by dask-jobqueue on an HPC system).

Each is a `concurrent.futures.Executor` (Dask's through ``Client.get_executor``), so the batch runner
submits, collects and reports the same way on all of them. Worker processes keep their module state
between captures, which is what lets a series share one lens-lattice fit per worker
(``iimdepth.pipeline._LATTICES``).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import re
from concurrent.futures import Executor
from typing import Callable, Iterator

from iimdepth.errors import InputError

__all__ = ["DEFAULT_SCHEDULER", "check_scheduler", "batch_executor"]

#: The local process pool.
DEFAULT_SCHEDULER = "processes"
_ADDRESS = re.compile(r"^(tcp|tls|ucx|inproc)://\S+$")


def check_scheduler(scheduler: str) -> str:
    """`scheduler` if it is ``"processes"``, ``"dask"`` or a Dask scheduler address (``tcp://HOST:PORT``,
    ``tls://...``); else an `InputError`."""
    if scheduler in (DEFAULT_SCHEDULER, "dask") or (isinstance(scheduler, str) and _ADDRESS.match(scheduler)):
        return scheduler
    raise InputError(f"scheduler must be 'processes', 'dask' or a Dask scheduler address such as "
                     f"tcp://HOST:8786, got {scheduler!r}")


def _distributed():
    try:
        import distributed
    except ImportError:
        raise InputError("a Dask scheduler needs dask.distributed: pip install 'iimdepth[dask]'") from None
    return distributed


@contextlib.contextmanager
def batch_executor(scheduler: str, workers: int, *, initializer: Callable[[int], None], threads: int,
                   local_cluster_options: dict | None = None) -> Iterator[Executor]:
    """An executor for `workers` concurrent captures on `scheduler` (`check_scheduler`).

    ``"processes"``: a spawn-context `ProcessPoolExecutor` whose processes run ``initializer(threads)``
    first. ``"dask"``: a `distributed.LocalCluster` of `workers` single-threaded worker processes on
    the loopback interface (no dashboard), each running ``initializer(threads)``;
    `local_cluster_options` override its arguments (tests use ``processes=False``). An address: a
    `distributed.Client` of that running cluster; its workers' threads are the cluster's own choice.
    The cluster and client made here are closed on exit.
    """
    check_scheduler(scheduler)
    if scheduler == DEFAULT_SCHEDULER:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                 initializer=initializer, initargs=(threads,)) as pool:
            yield pool
        return
    distributed = _distributed()
    with contextlib.ExitStack() as stack:
        if scheduler == "dask":
            options = {"n_workers": workers, "threads_per_worker": 1, "processes": True, "dashboard_address": None,
                       **(local_cluster_options or {})}
            if options["processes"]:
                options.setdefault("host", "127.0.0.1")  # loopback only
            cluster = stack.enter_context(distributed.LocalCluster(**options))
            client = stack.enter_context(distributed.Client(cluster))
            if options["processes"]:  # in-process workers share this process' thread settings
                client.run(initializer, threads)
        else:
            try:
                client = stack.enter_context(distributed.Client(scheduler, timeout="20s"))
            except (OSError, TimeoutError) as exc:
                raise InputError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        yield client.get_executor(pure=False)
