"""Discourtesy level psi of a speed series: the paper's three metrics and our headway-based one.

One implementation, in torch, serves the labels (no grad) and the courtesy loss (with grad), so label and
prediction can never drift apart (docs/design.md, "Discourtesy psi"). Every function is batched over leading
dimensions and masked for padding.

Metrics of a follower speed series v [m/s] sampled at dt [s] (population statistics over valid samples):

- ``speed``: ``std(v) / mean(v)``, mean floored at 0.1 m/s.
- ``acceleration``: ``std(|a|) / mean(|a|)`` with ``a = diff(v) / dt``.
- ``jerk``: ``std(|j|) / mean(|j|)`` with ``j = diff(a) / dt``.
- ``headway`` (ours): ``mean(v / gap)`` over samples with v above
  :data:`~editfollower.core.definitions.MIN_SPEED_FOR_TIME_GAP` (1 m/s), the gap floored at
  :data:`~editfollower.core.definitions.GAP_FLOOR` (0.1 m): the inverse of the project's time gap [1/s], counted on
  the same samples. More discourtesy means closer following, by construction.

``mode="magnitude"`` (default) uses |a| and |j| because the signed mean of acceleration and jerk is near zero on
real data and the literal ratio explodes; ``mode="paper"`` keeps the paper's signed ``std(a) / mean(a)`` with the
mean kept at least ``PAPER_EPS`` away from zero and the result clipped to +-``PAPER_CLIP``, for comparison.

For Gaussian noise the magnitude ratio is ``sqrt(pi / 2 - 1) = 0.755`` whatever its variance
(:data:`NOISE_REFERENCE`): an acceleration or jerk label near that value says little about the driver. The
``smooth`` option applies the same centred moving average to the speed before differencing, on labels and
predictions alike.

:func:`history_psi` is the one definition of "the psi of a window's history" (what an ACC can observe before the
horizon): evaluation's history row, the training anchor (:meth:`editfollower.data.windows.Normalization.anchor_psi`)
and the Follower use it alike.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from editfollower.config import METRICS, MODES  # the names, torch-free for the command line
from editfollower.core.definitions import GAP_FLOOR, MIN_SPEED_FOR_TIME_GAP
from editfollower.core.types import Feature

#: Units of each metric, for tables and plot labels.
UNITS: dict[str, str] = {"speed": "-", "acceleration": "-", "jerk": "-", "headway": "1/s"}
#: std/mean of |x| for Gaussian x: the value pure noise gives the acceleration and jerk metrics.
NOISE_REFERENCE = math.sqrt(math.pi / 2 - 1)  # = 0.7555

VAR_EPS = 1e-8  # std = sqrt(var + eps): the gradient of std is NaN at zero variance
MIN_MEAN_SPEED = 0.1  # [m/s] floor of mean(v) in the speed metric
MIN_MEAN_ACCELERATION = 1e-3  # [m/s^2] floor of mean(|a|)
MIN_MEAN_JERK = 1e-2  # [m/s^3] floor of mean(|j|)
PAPER_EPS = 1e-3  # smallest |mean| in paper mode
PAPER_CLIP = 1e3  # paper-mode values are clipped to +-PAPER_CLIP


def masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``x`` (..., T) over the last axis where ``mask`` (..., T) is True; 0 where nothing is valid."""
    weight = mask.to(x.dtype)
    return (x * weight).sum(-1) / weight.sum(-1).clamp_min(1.0)


def masked_std(x: Tensor, mask: Tensor) -> Tensor:
    """Population standard deviation ``sqrt(var + 1e-8)`` of ``x`` (..., T) over valid samples."""
    mean = masked_mean(x, mask)
    return torch.sqrt(masked_mean((x - mean.unsqueeze(-1)) ** 2, mask) + VAR_EPS)


def smooth_speed(v: Tensor, mask: Tensor, window: int) -> Tensor:
    """Centred moving average of ``v`` (..., T) over ``window`` samples (odd), using valid samples only."""
    if window <= 1:
        return v
    if window % 2 == 0:
        raise ValueError(f"smoothing window must be odd, got {window}")
    shape = v.shape
    weight = mask.to(v.dtype).reshape(-1, 1, shape[-1])
    kernel = torch.ones(1, 1, window, dtype=v.dtype, device=v.device)
    total = torch.nn.functional.conv1d(v.reshape(-1, 1, shape[-1]) * weight, kernel, padding=window // 2)
    count = torch.nn.functional.conv1d(weight, kernel, padding=window // 2)
    return (total / count.clamp_min(1.0)).reshape(shape)


def _diff(x: Tensor, mask: Tensor, dt: float) -> tuple[Tensor, Tensor]:
    """Finite difference ``diff(x) / dt`` (..., T-1), valid where both samples are."""
    return (x[..., 1:] - x[..., :-1]) / dt, mask[..., 1:] & mask[..., :-1]


def _ratio(x: Tensor, mask: Tensor, mode: str, floor: float) -> Tensor:
    """``std(|x|) / mean(|x|)`` (magnitude) or the signed, clipped ``std(x) / mean(x)`` (paper)."""
    if mode == "magnitude":
        magnitude = x.abs()
        return masked_std(magnitude, mask) / masked_mean(magnitude, mask).clamp_min(floor)
    mean = masked_mean(x, mask)
    sign = torch.where(mean < 0, -1.0, 1.0).to(x.dtype)
    safe_mean = sign * mean.abs().clamp_min(PAPER_EPS)
    return (masked_std(x, mask) / safe_mean).clamp(-PAPER_CLIP, PAPER_CLIP)


def discourtesy(
    v: Tensor,
    dt: float,
    metric: str,
    *,
    gap: Tensor | None = None,
    mask: Tensor | None = None,
    mode: str = "magnitude",
    smooth: int = 1,
) -> Tensor:
    """Discourtesy level psi of follower speed series.

    Args:
        v: (..., T) follower speed [m/s].
        dt: sample period [s].
        metric: one of :data:`METRICS`.
        gap: (..., T) gap to the leader [m]; required for ``headway``.
        mask: (..., T) bool, True at valid samples (padding False); default all valid.
        mode: ``"magnitude"`` (default) or ``"paper"`` (signed acceleration and jerk, the paper's formula).
        smooth: odd moving-average window [samples] applied to ``v`` first (1: none).

    Returns:
        (...,) psi; dimensionless except ``headway`` [1/s]. Differentiable with respect to ``v`` and ``gap``.
    """
    if metric not in METRICS:
        raise ValueError(f"unknown discourtesy metric {metric!r}; choose one of {', '.join(METRICS)}")
    if mode not in MODES:
        raise ValueError(f"unknown discourtesy mode {mode!r}; choose one of {', '.join(MODES)}")
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    if mask is None:
        mask = torch.ones(v.shape, dtype=torch.bool, device=v.device)
    mask = mask.to(torch.bool)
    v = smooth_speed(v, mask, smooth)
    if metric == "speed":
        return masked_std(v, mask) / masked_mean(v, mask).clamp_min(MIN_MEAN_SPEED)
    if metric == "headway":
        if gap is None:
            raise ValueError("the headway metric needs the gap")
        moving = mask & (v > MIN_SPEED_FOR_TIME_GAP)
        return masked_mean(v / gap.clamp_min(GAP_FLOOR), moving)
    a, a_mask = _diff(v, mask, dt)
    if metric == "acceleration":
        return _ratio(a, a_mask, mode, MIN_MEAN_ACCELERATION)
    j, j_mask = _diff(a, a_mask, dt)
    return _ratio(j, j_mask, mode, MIN_MEAN_JERK)


def history_psi(history: Tensor, dt: float, metric: str, *, mode: str = "magnitude", smooth: int = 1) -> Tensor:
    """psi of each recorded history, NaN where the history gives none (psi not positive or not finite).

    Computed in float64 whatever the input's dtype, so training, evaluation and the Follower get the same numbers
    from the same history; never differentiable (it is an observation, not a prediction).

    Args:
        history: (B, H, 4) raw ``[gap, v_leader, v_follower, dv]`` (Feature order), oldest first; [m], [m/s].
        dt: sample period [s].
        metric, mode, smooth: as for :func:`discourtesy`.

    Returns:
        (B,) float64 psi, raw units. NaN marks e.g. a headway history whose follower never moves faster than
        :data:`~editfollower.core.definitions.MIN_SPEED_FOR_TIME_GAP` (masked mean 0).
    """
    with torch.no_grad():
        state = history.detach().double()
        psi = discourtesy(
            state[..., Feature.V_FOLLOWER], dt, metric, gap=state[..., Feature.GAP], mode=mode, smooth=smooth
        )
    return torch.where(torch.isfinite(psi) & (psi > 0), psi, torch.full_like(psi, math.nan))
