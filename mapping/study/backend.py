"""Run independent trials on a local process pool or on a Dask cluster, results in task order.

:func:`map_trials` calls ``fn(task)`` for every task and returns the results in the order of
``tasks``, whichever worker ran a task and whenever it finished. A study is bit-identical on
every backend and worker count when each task carries its own seed (as
:class:`mapping.study.experiments.TrialTask` does) and ``fn`` draws nothing from global state.

Backends (:data:`BACKENDS`):

``local``
    A process pool on this machine (``fork`` start, so the parent's loaded kernels are shared);
    ``workers = 1`` runs in this process.
``dask``
    ``dask.distributed`` (the optional extra ``euclid-slam[dask]``): the scheduler at
    ``scheduler`` (``tcp://host:8786``), or a :class:`distributed.LocalCluster` of ``workers``
    single-threaded worker processes started here and shut down at the end. Tasks go in chunks
    through ``Client.map`` and come back through ``as_completed``. Remote workers need the same
    euclid-slam version installed (docs/cluster.md).

``fn`` and the tasks must be picklable (a module-level function; plain data). A task that raises
stops the run with a one-line :class:`~mapping.core.errors.TrialError` naming the task.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import Any

from mapping.core.errors import ConfigError, EuclidSlamError, TrialError

__all__ = ["BACKENDS", "DASK_INSTALL", "map_trials"]

log = logging.getLogger(__name__)

BACKENDS: tuple[str, ...] = ("local", "dask")
DASK_INSTALL = "pip install 'euclid-slam[dask]'"
_MAX_CHUNK = 16  # tasks per chunk at most; about 8 chunks per worker otherwise, to balance the load
_CONNECT_S = 30.0  # s, waiting for a scheduler to answer and for its first worker
# A LocalCluster's processes (scheduler, nannies and workers) wake up for the dashboard's and the
# diagnostics' sake: no dashboard, so no statistical profiler (it samples every task thread each
# 10 ms), no event-loop health check every 20 ms (it only warns after 3 s), and the psutil samples
# of CPU, memory and disk every 5 s instead of 0.5 s (memory limits every 1 s instead of 0.1 s).
# The nannies pass this configuration on to their workers.
_LOCAL_CLUSTER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.admin.system-monitor.disk": False,
    "distributed.worker.memory.monitor-interval": "1s",
    # dask's default also sets MALLOC_TRIM_THRESHOLD_=65536 in the workers: glibc then hands freed
    # memory back to the system at every free above 64 kB, and the trials' arrays are allocated
    # again at once (the workers' sys time was 7 times the process pool's)
    "distributed.nanny.pre-spawn-environ": {"OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1},
}


def _one_line(text: str, limit: int = 300) -> str:
    """``text`` on one line, at most ``limit`` characters."""
    flat = " ".join(str(text).split())
    return flat if len(flat) <= limit else flat[: limit - 3] + "..."


def _call(fn: Callable[[Any], Any], index: int, task: Any) -> Any:
    """``fn(task)``; an unexpected exception becomes a one-line TrialError naming the task."""
    try:
        return fn(task)
    except EuclidSlamError:
        raise
    except Exception as exc:
        raise TrialError(_one_line(f"trial {index} ({task!r}) failed: {type(exc).__name__}: {exc}")) from None


def _run_chunk(fn: Callable[[Any], Any], start: int, chunk: Sequence[Any]) -> list[Any]:
    """The results of ``fn`` over ``chunk``, whose first task is number ``start``."""
    return [_call(fn, start + i, t) for i, t in enumerate(chunk)]


def _chunk_size(n_tasks: int, workers: int) -> int:
    return max(1, min(_MAX_CHUNK, n_tasks // (8 * workers)))


def map_trials(
    fn: Callable[[Any], Any],
    tasks: Sequence[Any],
    backend: str = "local",
    scheduler: str | None = None,
    workers: int | None = None,
    progress: Callable[[int], None] | None = None,
    setup: Callable[[], None] | None = None,
    on_result: Callable[[int, Any], None] | None = None,
) -> list[Any]:
    """``[fn(t) for t in tasks]``, computed on ``backend``.

    Parameters
    ----------
    fn : a picklable function of one task.
    tasks : the tasks, picklable.
    backend : ``"local"`` (process pool) or ``"dask"``.
    scheduler : address of a running Dask scheduler (``tcp://host:8786``); ``None`` with
        ``backend="dask"`` starts a LocalCluster of ``workers`` processes. Only for ``dask``.
    workers : worker processes of the local pool or the LocalCluster (default: all cores);
        ignored when ``scheduler`` is given (the cluster has its own workers).
    progress : called with the number of tasks just finished.
    on_result : called with ``(i, fn(tasks[i]))`` as each result arrives (``local``: in task
        order; ``dask``: as chunks finish).
    setup : called once per worker process before its first task (``local``: once here, before
        the pool forks), to load compiled kernels outside the timed trials.

    Returns
    -------
    list
        ``fn(tasks[i])`` at position ``i``.
    """
    if backend not in BACKENDS:
        raise ConfigError(f"backend={backend!r}: choose one of {', '.join(BACKENDS)}")
    if scheduler is not None and backend != "dask":
        raise ConfigError(f"a scheduler address ({scheduler}) needs backend 'dask' (--backend dask), not {backend!r}")
    workers = (os.cpu_count() or 1) if workers is None else int(workers)
    if workers < 1:
        raise ConfigError(f"workers={workers}: must be at least 1")
    tasks = list(tasks)
    if backend == "dask":
        return _map_dask(fn, tasks, scheduler, workers, progress, setup, on_result)
    return _map_local(fn, tasks, workers, progress, setup, on_result)


def _map_local(fn, tasks, workers, progress, setup, on_result) -> list[Any]:
    if setup is not None:
        setup()
    if workers == 1 or len(tasks) <= 1:
        results = (_call(fn, i, t) for i, t in enumerate(tasks))
        return _collect(results, progress, on_result)
    call = functools.partial(_call, fn)
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("fork")) as pool:
        results = pool.map(call, range(len(tasks)), tasks, chunksize=_chunk_size(len(tasks), workers))
        return _collect(results, progress, on_result)


def _collect(results, progress, on_result) -> list[Any]:
    out = []
    for i, r in enumerate(results):
        out.append(r)
        if on_result:
            on_result(i, r)
        if progress:
            progress(1)
    return out


def _import_dask():
    try:
        from dask import distributed
    except ImportError:
        raise ConfigError(f"the dask backend needs dask.distributed, which is not installed: {DASK_INSTALL}") from None
    return distributed


def _connect(distributed, scheduler: str):
    """A Client of the scheduler at ``scheduler`` with at least one worker."""
    try:
        client = distributed.Client(scheduler, timeout=_CONNECT_S)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ConfigError(
            _one_line(
                f"cannot reach the Dask scheduler at {scheduler} ({type(exc).__name__}: {exc}); start it with "
                f"`dask scheduler` and workers with `dask worker {scheduler}`, or leave out --scheduler"
            )
        ) from None
    try:
        client.wait_for_workers(1, timeout=_CONNECT_S)
    except (OSError, TimeoutError) as exc:
        client.close()
        raise ConfigError(
            f"the Dask scheduler at {scheduler} has no workers after {_CONNECT_S:g} s; "
            f"start some with `dask worker {scheduler}`"
        ) from exc
    return client


@contextlib.contextmanager
def _quiet_dask() -> Iterator[None]:
    """Dask's own INFO and WARNING records (cluster start, event-loop stalls under load) held back
    unless this module logs at DEBUG; when the root logger has a handler they reach it directly."""
    dlog = logging.getLogger("distributed")
    old = dlog.level
    if not log.isEnabledFor(logging.DEBUG):
        dlog.setLevel(logging.ERROR)
    try:
        yield
    finally:
        dlog.setLevel(old)


def _map_dask(fn, tasks, scheduler, workers, progress, setup, on_result) -> list[Any]:
    distributed = _import_dask()
    if not tasks:
        return []
    with _quiet_dask():
        return _map_dask_quiet(distributed, fn, tasks, scheduler, workers, progress, setup, on_result)


def _map_dask_quiet(distributed, fn, tasks, scheduler, workers, progress, setup, on_result) -> list[Any]:
    if scheduler is None:
        import dask

        with dask.config.set(_LOCAL_CLUSTER_CONFIG):
            cluster = distributed.LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                silence_logs=logging.ERROR,
            )
        client = distributed.Client(cluster)
        log.info("dask: LocalCluster of %d worker process(es) at %s", workers, cluster.scheduler_address)
    else:
        cluster = None
        client = _connect(distributed, scheduler)
        log.info("dask: scheduler %s with %d worker(s)", scheduler, len(client.nthreads()))
    try:
        if setup is not None:
            client.run(setup)
        n_workers = max(1, sum(client.nthreads().values()))
        size = _chunk_size(len(tasks), n_workers)
        starts = list(range(0, len(tasks), size))
        futures = client.map(
            functools.partial(_run_chunk, fn), starts, [tasks[s : s + size] for s in starts], pure=False
        )
        start_of = {f.key: s for f, s in zip(futures, starts, strict=True)}
        out: list[Any] = [None] * len(tasks)
        try:
            for fut in distributed.as_completed(futures):
                rows = fut.result()
                s = start_of[fut.key]
                out[s : s + len(rows)] = rows
                if on_result:
                    for i, r in enumerate(rows):
                        on_result(s + i, r)
                if progress:
                    progress(len(rows))
        except EuclidSlamError:
            client.cancel(futures)
            raise
        except Exception as exc:
            client.cancel(futures)
            raise TrialError(_one_line(f"the Dask cluster failed: {type(exc).__name__}: {exc}")) from None
        return out
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
