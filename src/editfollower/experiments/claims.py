"""Claims on benchmark runs: which process is training a run directory now.

A process about to train a run creates ``claim.json`` in its directory with ``O_EXCL`` (one of two racing
processes wins) and removes it when done; another process that finds it waits rather than train the run at the
same time. A claim whose process is gone on this host (or an unreadable one older than
:data:`CLAIM_UNREADABLE_S`) is stale and taken over; one of another host cannot be checked and counts as live.
"""

from __future__ import annotations

import json
import os
import socket
import time
import uuid
from pathlib import Path
from typing import Any

#: A run's claim: which process trains it (``{"pid", "host", "token"}``), so that two invocations sharing ``out``
#: (overlapping plans, a shard started twice) never train one run at once.
CLAIM_FILE = "claim.json"
#: An unreadable claim older than this [s] is a leftover of a process killed while writing it.
CLAIM_UNREADABLE_S = 60.0


def _claim_holder(path: Path) -> dict[str, Any] | None:
    """The live claim in ``path``, or None when there is none or its process is gone: a claim of this host whose
    pid no longer runs, or one unreadable for :data:`CLAIM_UNREADABLE_S`. A claim of another host counts as live."""
    try:
        holder = json.loads(path.read_text())
        pid, host = int(holder["pid"]), str(holder["host"])
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError):
        try:
            fresh = time.time() - path.stat().st_mtime < CLAIM_UNREADABLE_S
        except FileNotFoundError:
            return None
        return {"pid": "?", "host": "?"} if fresh else None
    if host != socket.gethostname():
        return holder
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:  # it runs, as another user
        pass
    return holder


def claim_run(run_dir: Path) -> tuple[str | None, dict[str, Any] | None]:
    """Try to claim ``run_dir`` for this caller: ``(token, None)`` when claimed now (give the token to
    :func:`release_run`), ``(None, holder)`` while another live process (or thread) holds it. A stale claim is
    taken over."""
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / CLAIM_FILE
    token = uuid.uuid4().hex
    while True:
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            holder = _claim_holder(path)
            if holder is not None:
                return None, holder
            path.unlink(missing_ok=True)  # stale: its process is gone
            continue
        with os.fdopen(fd, "w") as f:
            json.dump({"pid": os.getpid(), "host": socket.gethostname(), "token": token}, f)
        return token, None


def release_run(run_dir: Path, token: str) -> None:
    """Remove the claim of ``run_dir`` if it is still the one ``token`` made."""
    path = run_dir / CLAIM_FILE
    try:
        if json.loads(path.read_text()).get("token") == token:
            path.unlink()
    except (OSError, ValueError, AttributeError):
        pass
