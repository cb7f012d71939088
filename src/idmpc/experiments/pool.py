"""Independent runs on a local process pool or a Dask cluster, shared by ``idmpc sweep`` and ``idmpc report``.

:func:`run_tasks` calls ``fn(*args)`` for every ``args`` of a list, in this process
(one worker), on a pool of worker processes, or on an existing Dask cluster, and
hands each result to ``finish`` in this process as soon as it is there (in the
order the tasks finish), so that the caller can record it at once. The workers
are started with ``forkserver`` (``spawn`` where there is none): a fresh
interpreter, so that neither an OpenGL context nor numba's or Pinocchio's state
of this process is shared by a fork. ``fn`` and its arguments must therefore be
picklable: a module-level function, plain data.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
from collections.abc import Callable, Sequence

log = logging.getLogger(__name__)


def default_workers() -> int:
    """One worker process per core."""
    return os.cpu_count() or 1


def run_tasks(fn: Callable, tasks: Sequence[tuple], finish: Callable[[int, object], None], workers: int | None = None,
              scheduler=None, keys: Sequence[str] | None = None,
              on_error: Callable[[int, BaseException], None] | None = None) -> None:
    """``finish(i, fn(*tasks[i]))`` for every task, as each finishes.

    ``workers``: local worker processes (default: one per core); with 1, or a single
    task, the tasks run one after the other in this process. ``scheduler``: a Dask
    scheduler address or a ``dask.distributed.Client``; then the tasks go to that
    cluster instead (``keys``: the task names shown by Dask). A task that raises
    (or a worker that died): ``on_error(i, exception)`` and the others go on; without
    ``on_error`` the exception propagates and the tasks not started are cancelled.
    """
    if workers is not None and (isinstance(workers, bool) or int(workers) != workers or workers < 1):
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    tasks = [tuple(t) for t in tasks]
    if keys is not None and len(keys) != len(tasks):
        raise ValueError(f"{len(keys)} keys for {len(tasks)} tasks")
    if not tasks:
        return
    if scheduler is not None:
        _run_dask(fn, tasks, finish, scheduler, keys, on_error)
    elif (workers or default_workers()) == 1 or len(tasks) == 1:
        for i, args in enumerate(tasks):
            _deliver(i, lambda args=args: fn(*args), finish, on_error)
    else:
        _run_pool(fn, tasks, finish, min(workers or default_workers(), len(tasks)), on_error)


def _run_pool(fn, tasks, finish, workers: int, on_error) -> None:
    from concurrent.futures import ProcessPoolExecutor, as_completed
    methods = multiprocessing.get_all_start_methods()
    context = multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")
    log.info("%d tasks on %d worker processes", len(tasks), workers)
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        futures = {pool.submit(fn, *args): i for i, args in enumerate(tasks)}
        try:
            for f in as_completed(futures):
                _deliver(futures[f], f.result, finish, on_error)
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def _run_dask(fn, tasks, finish, scheduler, keys, on_error) -> None:
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise ValueError("a Dask scheduler needs dask.distributed: pip install 'idmpc[sweep]'") from None
    client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
    try:
        futures = {}
        for i, args in enumerate(tasks):
            kw = {"key": keys[i]} if keys is not None else {}
            futures[client.submit(fn, *args, pure=False, **kw)] = i
        for f in as_completed(list(futures)):
            _deliver(futures[f], f.result, finish, on_error)
    finally:
        if client is not scheduler:
            client.close()


def _deliver(i: int, result_of, finish, on_error) -> None:
    """finish(i, result_of()), or on_error(i, exception) if it raises (re-raised without on_error)."""
    try:
        result = result_of()
    except Exception as e:
        if on_error is None:
            raise
        on_error(i, e)
        return
    finish(i, result)
