"""Where the units of an extraction run: in this process, a local process pool, or Ray tasks.

Each engine yields :class:`~editfollower.data.units.UnitResult` entries in the order the units finish; the
driver (:mod:`editfollower.data.extract`) puts them back in unit order.
"""

from __future__ import annotations

import atexit
import logging
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from itertools import islice
from pathlib import Path
from types import ModuleType
from typing import Any

from editfollower.core.errors import EditFollowerError, MissingDependencyError
from editfollower.data.common import Criteria
from editfollower.data.units import INTERNAL_ERROR, Skipped, UnitResult, UnitTask, run_unit

ENGINES = ("pool", "ray")
#: How often [s] a pool worker looks whether its parent is still alive.
PARENT_POLL_S = 0.2
#: Environment of a local Ray (no ``RAY_ADDRESS``): how long [s] its processes try to reach a vanished GCS before
#: they give up (Ray's default is a minute). A local GCS goes only with its driver, so after a ``kill -9`` of the
#: extraction its raylet and agents end within seconds rather than a minute later. Ray reads it when it is first
#: imported (its agents inherit it; ``ray.init``'s ``_system_config`` does not reach them); a value already in the
#: environment wins.
LOCAL_RAY_ENV = {"RAY_gcs_rpc_server_reconnect_timeout_s": "5"}


def watch_parent(interval: float = PARENT_POLL_S) -> None:
    """End this process as soon as its parent is gone (a pool worker's initializer).

    A ``kill -9`` of the extraction runs no clean-up, so its workers would otherwise run their units to the end
    and then wait on a queue nobody reads. A daemon thread polls ``os.getppid()`` every ``interval`` seconds: a
    change means the parent died (the orphan was adopted by init or a subreaper) and the worker exits at once.
    """
    parent = os.getppid()

    def poll() -> None:
        while os.getppid() == parent:
            time.sleep(interval)
        os._exit(1)  # no clean-up to run: the parent that would read the results is gone

    threading.Thread(target=poll, name="editfollower-parent-watch", daemon=True).start()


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
    pool = ProcessPoolExecutor(max_workers=workers, initializer=watch_parent)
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


def start_reaper() -> subprocess.Popen:
    """Start the watchdog of :mod:`editfollower.data.reaper` for this process: when this process is gone, even by
    ``kill -9``, the processes it started (a local Ray's GCS, raylet, agents and workers) are ended within about a
    second instead of the minute some of Ray's agents wait for their GCS."""
    script = Path(__file__).with_name("reaper.py")
    return subprocess.Popen(
        [sys.executable, str(script), str(os.getpid())],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # not in this process's group: a kill of the group leaves the watchdog to act
    )


def import_ray() -> ModuleType:
    """The ``ray`` module, or a :class:`MissingDependencyError` saying how to install it.

    For a local Ray (no ``RAY_ADDRESS``) it first sets :data:`LOCAL_RAY_ENV` in this process's environment where
    unset, so that the Ray started here does not outlive a killed extraction by a minute.
    """
    if not os.environ.get("RAY_ADDRESS"):
        for key, value in LOCAL_RAY_ENV.items():
            os.environ.setdefault(key, value)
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
        if local:  # first: a kill -9 (even during ray.init) runs no atexit, and the watchdog ends the local Ray then
            start_reaper()
        ray.init(include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR, **local)
        atexit.register(ray.shutdown)  # an exit through an error or a signal handler still stops the local Ray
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
