"""Independent jobs (a policy's evaluation episodes, a validation row) in spawned processes, stopped with their parent.

Processes are spawned, never forked (a Zenoh session or torch threads may already exist). A plain
ProcessPoolExecutor outlives a parent stopped by SIGTERM (its workers keep flying, orphaned) and on
Ctrl-C waits for every running job; here either ends the workers at once.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any


def raise_interrupt(signum: int, frame: Any) -> None:
    """A signal handler that stops a run as Ctrl-C does (SIGTERM, SIGHUP): the cleanup on the way out runs."""
    raise KeyboardInterrupt(f"signal {signum}")


def map_spawned(fn: Callable[..., Any], calls: Sequence[tuple[Any, ...]], jobs: int) -> list[Any]:
    """``fn(*args)`` for each ``args`` of ``calls``, results in order, in up to ``jobs`` spawned processes (in this
    one when jobs <= 1 or there is one call). An error, Ctrl-C or SIGTERM terminates the workers before it propagates."""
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
