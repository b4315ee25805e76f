"""Where the units of an extraction run: in this process, a local process pool, or Ray tasks.

Each engine yields :class:`~editfollower.data.units.UnitResult` entries in the order the units finish; the
driver (:mod:`editfollower.data.extract`) puts them back in unit order.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from itertools import islice
from types import ModuleType
from typing import Any

from editfollower.core.errors import EditFollowerError, MissingDependencyError
from editfollower.data.common import Criteria
from editfollower.data.units import INTERNAL_ERROR, Skipped, UnitResult, UnitTask, run_unit

ENGINES = ("pool", "ray")


def unit_results(
    tasks: Sequence[UnitTask], criteria: Criteria, options: dict[str, Any], engine: str, workers: int | None
) -> Iterator[UnitResult]:
    """The units' results in the order they finish.

    Args:
        engine: one of :data:`ENGINES`; ``"pool"`` with one worker (or one unit) runs in this process.
        workers: pool processes (default 1) or local Ray CPUs (default: all).
    """
    if engine == "ray":
        yield from _ray_results(tasks, criteria, options, workers)
    elif (workers or 1) > 1 and len(tasks) > 1:
        yield from _pool_results(tasks, criteria, options, min(workers or 1, len(tasks)))
    else:
        for task in tasks:
            yield run_unit(task, criteria, options)


def _pool_results(
    tasks: Sequence[UnitTask], criteria: Criteria, options: dict[str, Any], workers: int
) -> Iterator[UnitResult]:
    pool = ProcessPoolExecutor(max_workers=workers)
    try:
        # no list of the futures is kept: a unit's events are freed once consumed (parts stream to disk)
        for future in as_completed([pool.submit(run_unit, task, criteria, options) for task in tasks]):
            yield future.result()
    except BrokenProcessPool:
        raise EditFollowerError(
            "a worker process died abruptly (out of memory?): rerun with fewer --workers (with --parts the rerun "
            "keeps the parts already written)"
        ) from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)  # a strict stop or an error: drop the units not started


def import_ray() -> ModuleType:
    """The ``ray`` module, or a :class:`MissingDependencyError` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise MissingDependencyError(
            "--engine ray needs Ray: pip install 'editfollower[dist]' (or pip install ray)"
        ) from None
    return ray


def _ray_results(
    tasks: Sequence[UnitTask], criteria: Criteria, options: dict[str, Any], workers: int | None
) -> Iterator[UnitResult]:
    """Ray tasks on the cluster of ``RAY_ADDRESS`` or on a local Ray of ``workers`` CPUs (default: all).

    A bounded number of tasks is in flight, so the driver's memory holds a few units' events at a time.
    """
    ray = import_ray()
    started = not ray.is_initialized()
    if started:
        local = {} if os.environ.get("RAY_ADDRESS") else {"num_cpus": workers}
        ray.init(include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR, **local)
    remote = ray.remote(num_cpus=1)(run_unit)
    criteria_ref, options_ref = ray.put(criteria), ray.put(options)
    limit = max(4, 2 * int(ray.cluster_resources().get("CPU", 1)))
    waiting = iter(tasks)
    pending: dict[Any, UnitTask] = {}
    try:
        while True:
            for task in islice(waiting, limit - len(pending)):
                pending[remote.remote(task, criteria_ref, options_ref)] = task
            if not pending:
                break
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                task = pending.pop(ref)
                try:
                    yield ray.get(ref)
                except ray.exceptions.RayError as error:  # a crashed worker (out of memory...) skips its unit only
                    reason = f"{task.display}: the Ray task failed ({type(error).__name__}: {error})"
                    yield UnitResult(task.index, skipped=Skipped(task.display, INTERNAL_ERROR, reason, "RayError"))
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()
