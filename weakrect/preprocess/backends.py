"""Where tasks run: in this process, in local worker processes (joblib's loky), or on a Dask cluster."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from ..errors import ConfigError, WeakrectError
from .worker import run_task


def worker_death(exc: BaseException) -> str:
    """What killed a worker, from the exit codes loky's TerminatedWorkerError names: SIGKILL is most
    often the system's out-of-memory killer; SIGSEGV or SIGABRT a crash in a native library."""
    text = str(exc)
    if "SIGKILL" in text:
        return (
            f"a worker process was killed ({type(exc).__name__}, SIGKILL): most often by the system for want of "
            f"memory; with fewer --jobs each worker has more"
        )
    for signal_name in ("SIGSEGV", "SIGABRT", "SIGBUS"):
        if signal_name in text:
            return (
                f"a worker process crashed ({type(exc).__name__}, {signal_name}) in a native library; its stack is "
                f"printed above. Check the disk OUTPUT is on for space, or run with --jobs 1 to see the failure"
            )
    return f"a worker process died ({type(exc).__name__}): killed from outside, or for want of memory"


def run_tasks(
    tasks: Iterable[Any], count: int, jobs: int, backend: str, scheduler: str | None
) -> Iterator[dict[str, Any]]:
    """Run ``count`` tasks from the iterable in order of submission, yielding results as they finish.

    The iterable is consumed as workers ask for tasks, so a long input's tasks never exist all at once.
    """
    if not count:
        return
    if backend == "sequential" or (jobs == 1 and backend == "loky"):
        for task in tasks:
            yield run_task(task)
        return
    import joblib

    if backend == "dask":
        try:
            from dask.distributed import Client
        except ImportError as exc:
            raise ConfigError("--backend dask needs the optional extra: pip install 'weakrect[dask]'") from exc
        try:
            client = Client(scheduler)
        except (OSError, ValueError, TypeError) as exc:  # a malformed address, a scheduler that is not there
            raise ConfigError(f"--backend dask: cannot connect to the scheduler {scheduler!r}: {exc}") from exc
        # joblib's dask backend finds the client that is open
        with client, joblib.parallel_config(backend="dask"):
            parallel = joblib.Parallel(n_jobs=-1, return_as="generator_unordered")
            yield from parallel(joblib.delayed(run_task)(t) for t in tasks)
        return
    with joblib.parallel_config(backend="loky", inner_max_num_threads=1):
        parallel = joblib.Parallel(n_jobs=jobs, return_as="generator_unordered", pre_dispatch="2*n_jobs")
        try:
            yield from parallel(joblib.delayed(run_task)(t) for t in tasks)
        except BrokenProcessPool as exc:  # loky's TerminatedWorkerError: a worker killed, or crashed
            raise WeakrectError(
                f"{worker_death(exc)}. Finished units are kept; run the same command again to resume"
            ) from exc
