"""Discourtesy labels of events: psi of the recorded follower over the horizon of each event's first window."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd
import torch

from editfollower.core.discourtesy import METRICS
from editfollower.core.types import Event
from editfollower.data.windows import HISTORY_S, HORIZON_S, HZ, make_windows, resample, window_starts


def label_events(
    events: Sequence[Event],
    metrics: Sequence[str] = METRICS,
    *,
    hz: float = HZ,
    history_s: float = HISTORY_S,
    horizon_s: float = HORIZON_S,
    mode: str = "magnitude",
    smooth: int = 1,
) -> pd.DataFrame:
    """psi per event and metric, at ``hz``, on the horizon of each event's first (evaluation) window.

    The labels are exactly the ``psi`` of :func:`~editfollower.data.windows.make_windows` without a stride, so what
    ``info`` reports is what the models are trained and evaluated on.

    Returns:
        One row per event: ``event_id`` and ``psi_<metric>`` for each metric (raw units; NaN for an event too
        short for a window).
    """
    history, horizon = round(history_s * hz), round(horizon_s * hz)
    usable = [i for i, e in enumerate(events) if window_starts(resample(e, hz).n_samples, history, horizon, None)]
    table: dict[str, list | np.ndarray] = {"event_id": [e.event_id for e in events]}
    for metric in metrics:
        table[f"psi_{metric}"] = np.full(len(events), np.nan)
    if usable:
        windows = make_windows(
            [events[i] for i in usable],
            hz=hz,
            history_s=history_s,
            horizon_s=horizon_s,
            metrics=metrics,
            mode=mode,
            smooth=smooth,
            dtype=torch.float64,
        )
        for metric in metrics:
            table[f"psi_{metric}"][usable] = windows.psi[metric].numpy()
    return pd.DataFrame(table)
