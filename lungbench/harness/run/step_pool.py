"""A study's independent cached steps on several worker processes, with the same values in the
same order as one after another.

A study whose steps do not time anything (the landmarks study: each method run on each real
lung, its TRE and its deep breath) can run them side by side. `run_steps` calls a module-level
``step(*job)`` (which calls `lungbench.harness.run.steps.cached_step` itself) for every job:
in this process when ``workers`` is 1, else in a pool of freshly *spawned* processes (never
forked: a forked child would inherit this process's CUDA context and Warp's state). Each child
runs inside a copy of this process's run session (the cache folder, the failure policy, the study
in progress), so its steps read and write the same cache; what it noted comes back with its
value and is noted here, in the order of the jobs: the runs it made (the session's log) and the
methods' warnings (`lungbench.contract.method.WARNING_SINK`: collected for the report within a
bench, printed once otherwise). The values, the run log and the warnings therefore do not depend
on ``workers`` or on which job finished first, but for the last digits of floating-point work that
depends on what ran before it in the same process (the cavity reference's iterative solves on a
real lung: 7e-15 relative, seen on DIR-Lab case 1).
"""
from __future__ import annotations

import logging
import os
from typing import Callable, Sequence

from lungbench.core.errors import UserError

log = logging.getLogger(__name__)


def worker_count(workers: int, jobs: int) -> int:
    """``workers`` (0: one per core this process may use), at most one per job, at least 1."""
    if workers < 0:
        raise UserError(f"workers = {workers}: give 0 (one per core) or a positive number of worker processes")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(workers or cores, jobs))


class _QueueProgress:
    """A child's stand-in for the parent's tqdm bar: what it is told goes to the parent through a
    queue (the bar's moves, and the text naming the work in progress)."""

    def __init__(self, queue):
        self.queue = queue

    def update(self, n=1) -> None:
        self.queue.put(("update", n))

    def set_postfix_str(self, text: str, refresh: bool = True) -> None:
        self.queue.put(("text", text))


def _in_child(state: dict, step: Callable, job: tuple, queue=None):
    """``step(*job)`` in a child process, inside a session like the parent's (with
    ``progress=`` a stand-in for the parent's bar when ``queue`` is given); its value, the runs it
    noted and the methods' warnings."""
    from lungbench.contract.method import WARNING_SINK
    from lungbench.harness.run.runner import session

    warnings: list[tuple[str, str, str]] = []
    token = WARNING_SINK.set(lambda method, mesh, words: warnings.append((method, mesh, words)))
    try:
        with session(state["cache_dir"], state["reuse_failed"]) as s:
            s.study = state["study"]
            value = step(*job, progress=_QueueProgress(queue)) if queue is not None else step(*job)
            return value, list(s.runs), warnings
    finally:
        WARNING_SINK.reset(token)


def _drain(queue, progress) -> None:
    """Pass what the children told their stand-in bars on to ``progress``."""
    import queue as queues

    while True:
        try:
            kind, value = queue.get_nowait()
        except queues.Empty:
            return
        if progress is None:
            continue
        if kind == "update":
            progress.update(value)
        elif hasattr(progress, "set_postfix_str"):
            progress.set_postfix_str(value, refresh=True)


def _replay_warnings(warnings) -> None:
    from lungbench.contract.method import WARNING_SINK

    sink = WARNING_SINK.get()
    for method, mesh, words in warnings:
        if sink is not None:
            sink(method, mesh, words)
        else:
            log.warning("%s on %s: %s", method, mesh, words)


def run_steps(step: Callable, jobs: Sequence[tuple], workers: int = 1, progress=None,
              ticks: Sequence[int] | None = None, costs: Sequence[float] | None = None,
              forward_progress: bool = False) -> list:
    """``[step(*job) for job in jobs]``, on ``workers`` processes (1: here, in order; 0: one per
    core). ``step`` must be a module-level function and ``jobs`` picklable. ``ticks[i]``: how far
    ``progress`` moves when job i is done (1 each by default); ``costs[i]``: its expected cost, the
    dearest handed out first so the workers finish together (the values keep ``jobs``' order).
    ``forward_progress``: ``step`` moves the bar itself (called ``step(*job, progress=...)``, in a
    child with a stand-in that forwards to this process's bar), and ``ticks`` are not used."""
    from lungbench.harness.run.runner import current_session

    ticks = [0] * len(jobs) if forward_progress else (list(ticks) if ticks is not None else [1] * len(jobs))
    n = worker_count(workers, len(jobs))
    if n == 1:
        values = []
        for job, tick in zip(jobs, ticks):
            values.append(step(*job, progress=progress) if forward_progress else step(*job))
            if progress is not None and tick:
                progress.update(tick)
        return values
    import concurrent.futures as cf
    import multiprocessing as mp

    current = current_session()
    state = {"cache_dir": current.cache_dir, "reuse_failed": current.reuse_failed, "study": current.study}
    order = sorted(range(len(jobs)), key=lambda i: -(costs[i] if costs is not None else 0.0))
    done: dict[int, tuple] = {}
    context = mp.get_context("spawn")
    manager = context.Manager() if forward_progress else None
    queue = manager.Queue() if manager is not None else None
    try:
        with cf.ProcessPoolExecutor(n, mp_context=context) as pool:
            futures = {pool.submit(_in_child, state, step, tuple(jobs[i]), queue): i for i in order}
            pending = set(futures)
            while pending:
                finished, pending = cf.wait(pending, timeout=0.5, return_when=cf.FIRST_COMPLETED)
                if queue is not None:
                    _drain(queue, progress)
                for future in finished:
                    i = futures[future]
                    try:
                        done[i] = future.result()
                    except BaseException:
                        for other in futures:  # the ones not started yet: the error is the answer
                            other.cancel()
                        raise
                    if progress is not None and ticks[i]:
                        progress.update(ticks[i])
            if queue is not None:
                _drain(queue, progress)
    except cf.process.BrokenProcessPool:
        raise UserError(f"a worker process of this study died (out of memory, or a script that starts the bench "
                        f"outside `if __name__ == \"__main__\":`, which each spawned worker runs again): guard the "
                        f"script, or set workers = 1 in the study's config (now {workers})") from None
    finally:
        if manager is not None:
            manager.shutdown()
    values = []
    for i in range(len(jobs)):  # noted in the jobs' order, whichever finished first
        value, runs, warnings = done[i]
        current.runs.extend(runs)
        _replay_warnings(warnings)
        values.append(value)
    return values
