"""Independent jobs (a policy's evaluation episodes, a validation row) in spawned processes, stopped with their parent.

Processes are spawned, never forked (a Zenoh session or torch threads may already exist). A plain
ProcessPoolExecutor outlives a parent stopped by SIGTERM (its workers keep flying, orphaned) and on
Ctrl-C waits for every running job; here either ends the workers at once.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any


def raise_interrupt(signum: int, frame: Any) -> None:
    """A signal handler that stops a run as Ctrl-C does (SIGTERM, SIGHUP): the cleanup on the way out runs."""
    raise KeyboardInterrupt(f"signal {signum}")


def map_spawned(fn: Callable[..., Any], calls: Sequence[tuple[Any, ...]], jobs: int, ray: str = "") -> list[Any]:
    """``fn(*args)`` for each ``args`` of ``calls``, results in order, in up to ``jobs`` spawned processes (in this
    one when jobs <= 1 or there is one call), or as Ray tasks when ``ray`` names a cluster ('auto': a local one,
    as agents.train_ray). An error, Ctrl-C or SIGTERM terminates the workers before it propagates."""
    if ray:
        return map_on_ray(fn, calls, jobs, ray)
    if jobs <= 1 or len(calls) <= 1:
        return [fn(*args) for args in calls]
    pool = ProcessPoolExecutor(max_workers=min(jobs, len(calls)), mp_context=mp.get_context("spawn"))
    previous = signal.signal(signal.SIGTERM, raise_interrupt)
    try:
        futures = [pool.submit(fn, *args) for args in calls]
        return [f.result() for f in futures]
    except BaseException:
        for proc in list(getattr(pool, "_processes", {}).values()):  # the executor has no public terminate before 3.14
            proc.terminate()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        signal.signal(signal.SIGTERM, previous)


def map_on_ray(fn: Callable[..., Any], calls: Sequence[tuple[Any, ...]], jobs: int, address: str) -> list[Any]:
    """The calls as Ray tasks of one CPU each, with this run's provenance and one torch thread in every task."""
    import ray

    from .provenance import RUN_ENV
    from .train_ray import connect

    connect(address, jobs)
    env = {k: os.environ[k] for k in (RUN_ENV, "OMP_NUM_THREADS") if k in os.environ}
    task = ray.remote(num_cpus=1, max_retries=0, runtime_env={"env_vars": env})(_call)
    refs = [task.remote(fn, *args) for args in calls]
    previous = signal.signal(signal.SIGTERM, raise_interrupt)
    try:
        return ray.get(refs)
    except BaseException:
        for ref in refs:
            ray.cancel(ref, force=True)
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
        ray.shutdown()


def _call(fn: Callable[..., Any], *args: Any) -> Any:
    """A plain function for Ray to run, whatever ``fn`` is (a builtin, a cached function)."""
    return fn(*args)
