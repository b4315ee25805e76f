"""The interactive ACC tuning page (``editfollower serve``, the ``[web]`` extra: Dash).

:func:`create_app` builds the Dash app, :func:`serve` serves it on 127.0.0.1; :mod:`editfollower.control.web.engine`
holds the simulation side (checkpoint discovery, scenarios, cached runs), which needs no web framework. The
Dash parts are imported on first use, so ``editfollower.control.web.engine`` works without the extra installed.
"""

from __future__ import annotations

from typing import Any

from editfollower.control.web.engine import Explorer, find_checkpoints

__all__ = ["Explorer", "RunningServer", "create_app", "find_checkpoints", "serve"]


def __getattr__(name: str) -> Any:
    if name in ("create_app", "serve", "RunningServer"):
        from editfollower.control.web import app

        return getattr(app, name)
    raise AttributeError(f"module 'editfollower.control.web' has no attribute {name!r}")
