"""A watchdog that ends the processes a local Ray started for an extraction once the extraction is gone.

Run as a script, never imported by the package (it imports nothing of it, so it starts in a few milliseconds):

    python reaper.py PARENT_PID

It lives in a session of its own, so a ``kill -9`` of the extraction does not take it along. While the parent
lives it notes, every :data:`POLL_S` seconds, the parent's descendants (the Ray processes ``ray.init`` started and
their workers) with their start times; when the parent is gone it sends SIGKILL to every noted process that is
still the same process (same pid and start time, so a reused pid is never hit) and to their descendants, and
exits once none is left. Linux only (``/proc``).
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import time

#: How often [s] the watchdog looks at the parent and its descendants.
POLL_S = 0.1


def _stat(pid: int) -> tuple[int, int] | None:
    """(parent pid, start time in clock ticks) of ``pid`` from /proc, or None when it is gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return int(fields[1]), int(fields[19])


def descendants(root: int) -> dict[int, int]:
    """pid -> start time of every living descendant of ``root``."""
    children: dict[int, list[int]] = {}
    starts: dict[int, int] = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            stat = _stat(int(name))
            if stat is not None:
                children.setdefault(stat[0], []).append(int(name))
                starts[int(name)] = stat[1]
    found, todo = {}, [root]
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in found and child in starts:
                found[child] = starts[child]
                todo.append(child)
    return found


def watch(parent: int, poll_s: float = POLL_S) -> None:
    """Note ``parent``'s descendants while it lives; when it is gone, SIGKILL the noted ones still running and
    whatever they started since the last look (their own descendants), until none is left."""
    noted: dict[int, int] = {}
    born = _stat(parent)
    while born is not None and _stat(parent) == born:
        noted.update(descendants(parent))
        time.sleep(poll_s)
    noted.pop(os.getpid(), None)
    for _ in range(50):  # a process may start a child between a look and its end: look again, a few times
        alive = {pid: start for pid, start in noted.items() if (stat := _stat(pid)) is not None and stat[1] == start}
        for pid in list(alive):
            alive.update(descendants(pid))
        alive.pop(os.getpid(), None)
        if not alive:
            return
        for pid in alive:
            with contextlib.suppress(OSError):  # ended on its own meanwhile
                os.kill(pid, signal.SIGKILL)
        noted.update(alive)
        time.sleep(poll_s)


if __name__ == "__main__":
    watch(int(sys.argv[1]))
