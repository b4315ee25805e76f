"""Shared definitions with their units, each written once and imported wherever it is needed.

The time gap is the one a person reads off a dashboard, ``gap / v_follower``; it is not defined for a follower
that is (nearly) stopped, so every figure that averages time gaps (evaluation, the simulator, SUMO, the page)
counts only samples faster than :data:`MIN_SPEED_FOR_TIME_GAP`.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch

MIN_SPEED_FOR_TIME_GAP = 1.0  # [m/s] slower samples have no time gap (NaN) and do not count in its figures
GAP_FLOOR = 0.1  # [m] the smallest gap any ratio over the gap divides by (IDM's s*/s, the headway psi)

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)


def time_gap(gap: ArrayT, v_follower: ArrayT) -> ArrayT:
    """Time gap ``gap / v_follower`` [s] from gap [m] and follower speed [m/s] (same shape, numpy or torch);
    NaN where the follower is not faster than :data:`MIN_SPEED_FOR_TIME_GAP`."""
    if isinstance(gap, torch.Tensor):
        moving = v_follower > MIN_SPEED_FOR_TIME_GAP
        value = gap / v_follower.clamp_min(MIN_SPEED_FOR_TIME_GAP)
        return torch.where(moving, value, torch.full_like(value, float("nan")))
    gap, v_follower = np.asarray(gap, dtype=np.float64), np.asarray(v_follower, dtype=np.float64)
    moving = v_follower > MIN_SPEED_FOR_TIME_GAP
    return np.where(moving, gap / np.maximum(v_follower, MIN_SPEED_FOR_TIME_GAP), np.nan)
