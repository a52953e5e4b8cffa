"""`run_batch`: `iimdepth.pipeline.run` over every input of a folder, on this machine's process pool, a
Dask ``LocalCluster``, or an existing Dask cluster (``tcp://HOST:PORT``, e.g. one started by
dask-jobqueue on an HPC system).

Finished outputs made with the same settings from the same input files (`iimdepth.pipeline.is_finished`)
are skipped, a failing input is reported while the others go on, and ``batch.json`` in the output root
lists what was complete, skipped, failed and ignored (entries that cannot be followed, e.g. a symbolic
link loop: left out with a warning). Exit codes of ``iimdepth run`` on a batch: 0 when every input is
complete or skipped, 1 when some failed (the others still finish), 2 when the batch itself is refused
before any input runs. Each
scheduler is a `concurrent.futures.Executor` (Dask's through ``Client.get_executor``,
`batch_executor`), so the batch submits, collects and reports the same way on all of them. Worker
processes keep their module state between captures, which is what lets a series share one lens-lattice
fit per worker (``iimdepth.pipeline._LATTICES``).
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import os
import re
import sys
import time
import traceback
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Iterator

from iimdepth.errors import InputError
from iimdepth.io.atomic import check_output_dir, kill_point, write_text_atomic
from iimdepth.io.capture import folder_frames
from iimdepth.io.inputs import batch_items
from iimdepth.pipeline import RunSettings, input_fingerprint, is_finished, run

__all__ = ["run_batch", "batch_executor", "check_scheduler", "DEFAULT_SCHEDULER"]

#: The local process pool.
DEFAULT_SCHEDULER = "processes"
#: The batch summary in the output root (an input whose output folder would take this name is refused).
BATCH_SUMMARY = "batch.json"
#: How long a client waits for an existing cluster's scheduler (Dask's time string).
CONNECT_TIMEOUT = "20s"
#: ``tcp://HOST:PORT`` (HOST a name, an IPv4 or a bracketed IPv6 address). TLS needs a security
#: configuration that the command line does not take, and other protocols failed inside Dask with a
#: traceback (``tls://``: "TLS expects a ssl_context"; ``inproc://x``; ``tcp://host:abc``): refused here.
_ADDRESS = re.compile(r"^tcp://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9._-]+):(\d{1,5})$")


def _batch_worker(args: tuple[str, str, dict]) -> dict:
    import socket

    src, out, settings_dict = args
    kill_point(f"batch-job:{Path(src).name}")  # test hook: a worker that dies on this input
    t0 = time.perf_counter()
    worker = f"{socket.gethostname()}:{os.getpid()}"  # where it ran (a cluster's node and process)
    try:
        res = run(src, out, RunSettings(**settings_dict))
        return {"input": src, "out": out, "status": "complete", "seconds": round(time.perf_counter() - t0, 3),
                "method": res.metrics["method"]["name"], "worker": worker,
                "lattice_fit": res.metrics["input"].get("lattice_fit")}
    except Exception as exc:  # one bad capture must not stop the batch: report it
        kind = "input error" if isinstance(exc, InputError) else type(exc).__name__
        return {"input": src, "out": out, "status": "failed", "error": f"{kind}: {exc}",
                "traceback": None if isinstance(exc, InputError) else traceback.format_exc(limit=5),
                "seconds": round(time.perf_counter() - t0, 3), "worker": worker}


def _init_batch_worker(threads: int) -> None:
    """Share the cores between the pool's processes: K processes of the default (all cores) threads each
    oversubscribe the CPU (torch/OpenMP and OpenCV spin and wait on each other's time slices)."""
    os.environ["OMP_NUM_THREADS"] = str(threads)  # read by torch when it is imported in this process
    try:
        import cv2

        cv2.setNumThreads(threads)
    except ImportError:  # pragma: no cover - OpenCV is a dependency
        pass


def check_scheduler(scheduler: str) -> str:
    """`scheduler` if it is ``"processes"``, ``"dask"`` or a Dask scheduler address ``tcp://HOST:PORT``;
    else an `InputError`."""
    if scheduler in (DEFAULT_SCHEDULER, "dask"):
        return scheduler
    match = _ADDRESS.match(scheduler) if isinstance(scheduler, str) else None
    if match and 1 <= int(match.group(2)) <= 65535:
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
def batch_executor(scheduler: str, workers: int, *, threads: int,
                   local_cluster_options: dict | None = None) -> Iterator[Executor]:
    """An executor for `workers` concurrent captures on `scheduler` (`check_scheduler`).

    ``"processes"``: a spawn-context `ProcessPoolExecutor` whose processes run
    ``_init_batch_worker(threads)`` first. ``"dask"``: a `distributed.LocalCluster` of `workers`
    single-threaded worker processes on the loopback interface (no dashboard), each running
    ``_init_batch_worker(threads)``;
    `local_cluster_options` override its arguments (tests use ``processes=False``). An address: a
    `distributed.Client` of that running cluster; its workers' threads are the cluster's own choice.
    The cluster and client made here are closed on exit.
    """
    check_scheduler(scheduler)
    if scheduler == DEFAULT_SCHEDULER:
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                 initializer=_init_batch_worker, initargs=(threads,)) as pool:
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
                client.run(_init_batch_worker, threads)
        else:
            try:
                client = stack.enter_context(distributed.Client(scheduler, timeout=CONNECT_TIMEOUT))
            except (OSError, TimeoutError) as exc:
                raise InputError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
            try:  # a scheduler without workers takes the tasks and never runs them: the batch waited forever
                client.wait_for_workers(1, timeout=CONNECT_TIMEOUT)
            except (OSError, TimeoutError):
                raise InputError(f"the Dask scheduler at {scheduler} has no workers (waited {CONNECT_TIMEOUT}); "
                                 f"start some with 'dask worker {scheduler}'") from None
        yield client.get_executor(pure=False)


def _run_pooled(todo: list[tuple[str, str, dict]], scheduler: str, workers: int,
                local_cluster_options: dict | None) -> Iterator[dict]:
    """The batch's jobs on `scheduler`, each one's result as it finishes.

    A process pool breaks as a whole when one worker dies (killed, out of memory): every job not yet
    finished then fails with it, though only one was running there. Those jobs run again on a fresh pool; where that one breaks too, each job left
    runs alone in a pool of its own, so that a crash is blamed on the job that caused it. (Dask reschedules
    the tasks of a lost worker itself.)"""
    from concurrent.futures.process import BrokenProcessPool

    pending, rounds = list(todo), 0
    while pending:
        crashed = []
        alone = rounds >= 2  # a fresh pool broke again: one job per pool from now on
        groups = [[job] for job in pending] if alone else [pending]
        for group in groups:
            n_proc = min(workers, len(group))
            threads = max(1, (os.cpu_count() or 1) // n_proc)
            with batch_executor(scheduler, n_proc, threads=threads, local_cluster_options=local_cluster_options) as pool:
                futures = {pool.submit(_batch_worker, job): job for job in group}
                for fut in as_completed(futures):
                    job = futures[fut]
                    try:
                        yield fut.result()
                    except BrokenProcessPool as exc:
                        if alone:  # it ran by itself: this job killed its worker
                            yield _crashed(job, exc)
                        else:
                            crashed.append(job)
                    except Exception as exc:  # noqa: BLE001 - a lost Dask worker, a task that cannot be sent
                        yield _crashed(job, exc)
        pending, rounds = sorted(crashed), rounds + 1


def _crashed(job: tuple[str, str, dict], exc: BaseException) -> dict:
    src, out, _ = job
    return {"input": src, "out": out, "status": "failed", "error": f"worker crashed: {exc}{_guard_hint()}"}


def _guard_hint() -> str:
    """Where the batch runs from a user's script: the reminder that spawned workers import that script
    again, so its top level must be guarded (its missing guard kills every worker at start-up)."""
    main = sys.modules.get("__main__")
    script = getattr(main, "__file__", None)
    if not script or Path(script).name in ("iimdepth", "__main__.py") or "pytest" in Path(script).name:
        return ""
    return (f" (if {Path(script).name} calls run_batch at its top level, put that under "
            f"`if __name__ == \"__main__\":`: each worker process imports the script again)")


def _refuse_a_view_grid(folder: Path, items: list[Path]) -> None:
    """Refuse, before any work, a folder of images named like the views of one light field whose first
    image holds no lens lattice: it is a view folder in a naming the readers do not know, not a series of
    captures (each would fail its lattice fit before the hint)."""
    from iimdepth.io.views import view_grid_pattern

    grid = view_grid_pattern(items) if all(i.is_file() for i in items) else None
    if grid is None:
        return
    from iimdepth.iim.grid import estimate_lattice
    from iimdepth.io.images import read_raw

    try:
        estimate_lattice(read_raw(items[0]), trim_dark=False, name=items[0].name)
        return  # a capture after all (a series named by two numbers)
    except InputError:
        pass
    pattern, n_v, n_u = grid
    raise InputError(f"{folder}: its {len(items)} images are named like the views of a {n_v}x{n_u} light field and "
                     f"{items[0].name} holds no lens lattice (no raw capture); read them as one light field with "
                     f"--pattern '{pattern}'")


def run_batch(folder: str | os.PathLike, out_root: str | os.PathLike, settings: RunSettings | None = None, *,
              workers: int = 2, force: bool = False, scheduler: str = DEFAULT_SCHEDULER,
              local_cluster_options: dict | None = None) -> dict:
    """`run` on every input in `folder` (files and sub-folders), ``out_root/<name>/`` each.

    The process pool spawns its workers, which import the calling script again: call `run_batch` from
    a script under ``if __name__ == "__main__":`` (the CLI does).

    ``settings.white`` / ``settings.dark`` apply to every capture (one calibration for many captures; a
    capture folder's own frames are then overridden); those files are not inputs themselves. Without
    them, a white and/or dark frame of `folder` itself, known by its name (`iimdepth.io.capture.
    folder_frames`), is the calibration of every image file in it (a series shot with one white frame).

    Finished outputs (`is_finished`) are skipped unless `force`; a failing input is reported and the
    others go on. Runs on `scheduler` (`batch_executor`): a process pool of `workers` (``"processes"``,
    the default; 1 = in this process), a Dask ``LocalCluster`` of `workers` processes (``"dask"``;
    `local_cluster_options` override its arguments), or an existing Dask cluster
    (``"tcp://HOST:PORT"``). Writes ``out_root/batch.json`` and returns it as a dict (``complete``,
    ``skipped``, ``failed`` lists; each entry says where it ran, ``worker``, and whether its white
    frame's lattice was ``fitted`` or ``reused``).
    """
    from tqdm.auto import tqdm  # lazy: its import costs more than the rest of this module's

    check_scheduler(scheduler)

    settings = settings or RunSettings()
    folder, out_root = Path(folder), Path(out_root)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder")
    if not isinstance(workers, int) or workers < 1:
        raise InputError(f"workers (--workers) must be a positive integer, got {workers!r}")
    check_output_dir(out_root, what="batch output folder")
    if out_root.resolve() == folder.resolve():
        raise InputError(f"{out_root}: the batch output folder is the input folder; name another (--out)")

    own = folder_frames(folder)  # frames known by name are never inputs; used where none are given
    own_white = None if settings.white else own.frame("white")
    own_dark = None if settings.dark else own.frame("dark")
    ignored: list[dict] = []  # entries that cannot be followed (symlink loops): left out, with a warning
    # an output folder inside the input folder holds results, not an input (a rerun ran it as one)
    items = batch_items(folder, exclude=(settings.white, settings.dark, *own.calibration, str(out_root)),
                        ignored=ignored)
    for item in items:
        if item.is_dir() and item.resolve() in out_root.resolve().parents:
            raise InputError(f"{out_root}: the batch output folder lies inside the input {item}; name one "
                             f"outside it (--out)")
    if not items:
        raise InputError(f"{folder}: no inputs (image files or folders) to process")
    if settings.white is None and own_white is None:
        _refuse_a_view_grid(folder, items)
    names = [i.stem if i.is_file() else i.name for i in items]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise InputError(f"{folder}: several inputs would share the output folder {dupes[0]!r}")
    if BATCH_SUMMARY in names:
        clash = items[names.index(BATCH_SUMMARY)]
        raise InputError(f"{clash}: its output folder would be {BATCH_SUMMARY}, the batch summary's name; rename it")
    summary: dict[str, list] = {"complete": [], "skipped": [], "failed": [], "ignored": ignored}
    todo = []
    for item, name in zip(items, names):
        out = out_root / name
        item_settings = {**settings.to_dict(), "progress": False}
        if item.is_file():  # the folder's own calibration frames, where none are given
            item_settings["white"] = settings.white or (str(own_white) if own_white else None)
            item_settings["dark"] = settings.dark or (str(own_dark) if own_dark else None)
        stamp = input_fingerprint(item, item_settings.get("white"), item_settings.get("dark"), item_settings.get("optics"))
        done = not force and is_finished(out, item_settings, stamp)
        if done:  # done, with these settings and these input files
            summary["skipped"].append({"input": str(item), "out": str(out), "status": "skipped"})
        else:
            todo.append((str(item), str(out), item_settings))
    bar = tqdm(total=len(todo), desc="batch", unit="input", disable=not settings.progress or None)
    if scheduler == DEFAULT_SCHEDULER and (workers == 1 or len(todo) <= 1):
        for job in todo:
            r = _batch_worker(job)
            summary[r["status"]].append(r)
            bar.update(1)
    elif todo:
        for r in _run_pooled(todo, scheduler, workers, local_cluster_options):
            summary[r["status"]].append(r)
            bar.update(1)
    bar.close()
    for k in summary:
        summary[k].sort(key=lambda r: r["input"])
    out_root.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out_root / BATCH_SUMMARY, json.dumps(summary, indent=2))
    return summary
