"""Evaluation metrics, one function each, on closed-loop rollouts of evaluation windows (docs/design.md, "Metrics").

Accuracy (the paper's four): spacing MSE [m^2], speed MSE [(m/s)^2], courtesy MSE (raw psi units) and courtesy
metric correlation (Pearson across events of behaved vs requested psi; computed for baselines too). Safety
(FollowNet's): collision rate, minimum time-to-collision, time-gap mean and 5th percentile, RMS jerk (every RMS
jerk pooled over events alike, :func:`rms_jerk`). The figures' labels are :data:`editfollower.core.names.FIGURES`.
Controllability of an ``Edit_`` model: scale each event's psi by factors, generate, and measure how the behaved
psi follows (per-event Spearman, fraction moving the wrong way, ratio 1.5x / 0.5x, time-gap change), and the
comfort and safety of its worst factor (largest pooled RMS jerk, largest collision rate).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from editfollower.core.definitions import MIN_SPEED_FOR_TIME_GAP, time_gap
from editfollower.core.discourtesy import discourtesy
from editfollower.core.physics import Rollout, mean_square_jerk
from editfollower.core.stats import pearson, spearman_rows
from editfollower.data.windows import WindowBatch
from editfollower.models import CarFollowingModel

FACTORS: tuple[float, ...] = (0.5, 0.75, 1.0, 1.25, 1.5)
TTC_CAP = 100.0  # [s] a TTC beyond this (or with an opening gap) counts as "no conflict"
CLOSING_SPEED_MIN = 1e-6  # [m/s] a follower closing in slower than this is not closing in (no TTC)


def masked_values(x: Tensor, mask: Tensor) -> np.ndarray:
    """Valid entries of ``x`` (N, F) as a flat float64 array."""
    return x[mask].detach().double().cpu().numpy()


def spacing_mse(rollout: Rollout, windows: WindowBatch) -> float:
    """Mean squared gap error over valid horizon samples [m^2]."""
    return float(np.mean((masked_values(rollout.gap - windows.gap, windows.mask)) ** 2))


def speed_mse(rollout: Rollout, windows: WindowBatch) -> float:
    """Mean squared follower speed error over valid horizon samples [(m/s)^2]."""
    return float(np.mean((masked_values(rollout.speed - windows.speed, windows.mask)) ** 2))


def behaved(rollout: Rollout, windows: WindowBatch, metric: str, mode: str = "magnitude", smooth: int = 1) -> Tensor:
    """(N,) psi of the generated horizons, raw units."""
    return discourtesy(
        rollout.speed.double(),
        windows.dt,
        metric,
        gap=rollout.gap.double(),
        mask=windows.mask,
        mode=mode,
        smooth=smooth,
    )


def courtesy_mse(behaved_psi: Tensor, requested_psi: Tensor) -> float:
    """Mean squared difference of behaved and requested psi across events (raw psi units squared)."""
    return float(((behaved_psi.double() - requested_psi.double()) ** 2).mean())


def time_gaps(rollout: Rollout, windows: WindowBatch) -> np.ndarray:
    """Every valid time gap [s] (:func:`~editfollower.core.definitions.time_gap`) of followers moving faster than
    :data:`~editfollower.core.definitions.MIN_SPEED_FOR_TIME_GAP`, as a flat float64 array."""
    moving = windows.mask & (rollout.speed > MIN_SPEED_FOR_TIME_GAP)
    return masked_values(time_gap(rollout.gap, rollout.speed), moving)


def collision_rate(rollout: Rollout, windows: WindowBatch) -> float:
    """Fraction of events whose gap ever reaches 0 in the horizon."""
    hit = ((rollout.gap <= 0) & windows.mask).any(dim=1)
    return float(hit.double().mean())


def time_to_collision(gap: Tensor, v_follower: Tensor, v_leader: Tensor) -> Tensor:
    """Time-to-collision ``gap / (v_follower - v_leader)`` [s] of each sample, for gap [m] and speeds [m/s] of one
    shape: the gap counts from 0 (a negative one as 0), closing speeds of at most :data:`CLOSING_SPEED_MIN` and
    TTCs beyond :data:`TTC_CAP` give :data:`TTC_CAP` ("no conflict"); a NaN gap gives NaN."""
    closing = v_follower - v_leader
    ttc = torch.where(
        closing > CLOSING_SPEED_MIN,
        gap.clamp_min(0) / closing.clamp_min(CLOSING_SPEED_MIN),
        torch.full_like(closing, TTC_CAP),
    )
    return ttc.clamp_max(TTC_CAP)


def min_ttc(rollout: Rollout, windows: WindowBatch) -> float:
    """Smallest :func:`time_to_collision` [s] over all events and valid steps (capped at :data:`TTC_CAP`)."""
    ttc = time_to_collision(rollout.gap, rollout.speed, windows.leader_speed)
    return float(torch.where(windows.mask, ttc, torch.full_like(ttc, TTC_CAP)).min())


def run(model: CarFollowingModel, windows: WindowBatch, psi: Tensor | None, batch_size: int = 1024) -> Rollout:
    """Closed-loop rollouts of every window without gradients, in batches; psi (N,) raw or None."""
    model.eval()
    parts = []
    with torch.no_grad():
        for start in range(0, len(windows), batch_size):
            part = windows.select(slice(start, start + batch_size))
            request = None if psi is None else psi[start : start + batch_size]
            parts.append(model(part.history, part.leader_speed, part.dt, request))
    return Rollout(*(torch.cat([getattr(p, f) for p in parts]) for f in ("speed", "gap", "acceleration", "command")))


def accuracy_and_safety(
    rollout: Rollout, windows: WindowBatch, requested: Tensor, metric: str, mode: str = "magnitude", smooth: int = 1
) -> dict[str, float]:
    """The paper's four figures and the safety figures of one set of rollouts."""
    behaved_psi = behaved(rollout, windows, metric, mode, smooth)
    gaps = time_gaps(rollout, windows)
    return {
        "spacing_mse": spacing_mse(rollout, windows),
        "speed_mse": speed_mse(rollout, windows),
        "courtesy_mse": courtesy_mse(behaved_psi, requested),
        "courtesy_correlation": pearson(behaved_psi.numpy(), requested.double().numpy()),
        "collision_rate": collision_rate(rollout, windows),
        "min_ttc_s": min_ttc(rollout, windows),
        "time_gap_mean_s": float(gaps.mean()) if gaps.size else float("nan"),
        "time_gap_p5_s": float(np.percentile(gaps, 5)) if gaps.size else float("nan"),
        "rms_jerk": rms_jerk(rollout, windows),
    }


def pooled_rms(rms: np.ndarray) -> np.ndarray:
    """Pool per-event RMS figures over events: (N, ...) -> (...), the root of the mean over events (NaN left out)
    of the squares; NaN where no event is finite."""
    square = np.asarray(rms, np.float64) ** 2
    finite = np.isfinite(square)
    count = finite.sum(axis=0)
    total = np.where(finite, square, 0.0).sum(axis=0)
    return np.sqrt(np.divide(total, count, out=np.full(total.shape, np.nan), where=count > 0))


def window_rms_jerk(rollout: Rollout, windows: WindowBatch) -> np.ndarray:
    """(N,) RMS jerk of each window's rollout [m/s^3] (:func:`~editfollower.core.physics.mean_square_jerk`)."""
    return torch.sqrt(mean_square_jerk(rollout.acceleration.double(), windows.mask, windows.dt)).numpy()


def rms_jerk(rollout: Rollout, windows: WindowBatch) -> float:
    """The RMS jerk of a set of rollouts [m/s^3]: each window's (:func:`window_rms_jerk`) pooled over the windows
    by :func:`pooled_rms`, every event weighing the same. Every RMS jerk figure is pooled so (the evaluation's,
    each factor of a sweep, :meth:`Sweep.rms_jerk_per_factor`, and a baseline's, :func:`baseline_rms_jerk`), so
    that the comfort aims (:func:`~editfollower.evaluation.knob.comfort_excess`) compare like with like."""
    return float(pooled_rms(window_rms_jerk(rollout, windows)))


def baseline_rms_jerk(model: CarFollowingModel, windows: WindowBatch) -> float:
    """A baseline's :func:`rms_jerk` on ``windows`` [m/s^3], against which an ``Edit_`` model's sweep is judged."""
    return rms_jerk(run(model, windows, None), windows)


@dataclass(frozen=True)
class Sweep:
    """Controllability sweep of one model over N events and K factors.

    Attributes:
        factors: (K,) psi multipliers. requested: (N, K) requested psi [raw]. behaved: (N, K) behaved psi [raw].
        time_gap_mean: (N, K) mean time gap per event and factor [s]. gap_mean: (N, K) mean gap [m].
        speed_mean: (N, K) mean speed [m/s]. rms_jerk: (N, K) [m/s^3]. collision_rate: (K,) fraction of events
        whose gap reaches 0 at each factor (:func:`collision_rate`). spearman: (N,) per-event Spearman of factor
        vs behaved psi. rollouts: the K rollouts (for figures).
    """

    factors: np.ndarray
    requested: np.ndarray
    behaved: np.ndarray
    time_gap_mean: np.ndarray
    gap_mean: np.ndarray
    speed_mean: np.ndarray
    rms_jerk: np.ndarray
    collision_rate: np.ndarray
    spearman: np.ndarray
    rollouts: tuple[Rollout, ...]

    def rms_jerk_per_factor(self) -> np.ndarray:
        """(K,) :func:`rms_jerk` of each factor [m/s^3]: the root of the mean over events (NaN left out) of the
        per-event mean square jerk; NaN for a factor without a finite event."""
        return pooled_rms(self.rms_jerk)

    def summary(self) -> dict[str, float]:
        """The controllability figures of docs/design.md ("Controllability"), and comfort and safety at the worst
        factor of the sweep: ``sweep_rms_jerk_max`` (the largest pooled RMS jerk of a factor, [m/s^3]) and
        ``sweep_collision_rate_max`` (the largest collision rate of a factor); NaN where no factor has one."""
        factors = list(self.factors)
        lo, hi = factors.index(min(factors)), factors.index(max(factors))
        mean_gap_per_factor = np.nanmean(self.time_gap_mean, axis=0)
        steps = np.diff(mean_gap_per_factor)
        finite = np.isfinite(self.spearman)
        return {
            "sweep_spearman": float(np.nanmean(self.spearman)),
            "wrong_way_fraction": float((self.spearman[finite] < 0).mean()) if finite.any() else float("nan"),
            "flat_fraction": float((~finite).mean()),
            "behaved_ratio": float(np.nanmean(self.behaved[:, hi]) / np.nanmean(self.behaved[:, lo])),
            "time_gap_change_s": float(mean_gap_per_factor[hi] - mean_gap_per_factor[lo]),
            "time_gap_monotone": float(bool((steps <= 0).all() or (steps >= 0).all())),
            "requested_behaved_correlation": pearson(self.requested.ravel(), self.behaved.ravel()),
            "sweep_rms_jerk_max": _finite_max(self.rms_jerk_per_factor()),
            "sweep_collision_rate_max": _finite_max(self.collision_rate),
        }


def _finite_max(values: np.ndarray) -> float:
    """The largest finite entry of ``values``, NaN where there is none."""
    finite = np.asarray(values, np.float64)
    finite = finite[np.isfinite(finite)]
    return float(finite.max()) if finite.size else float("nan")


def sweep(
    model: CarFollowingModel,
    windows: WindowBatch,
    base_psi: Tensor,
    metric: str,
    factors: Sequence[float] = FACTORS,
    mode: str = "magnitude",
    smooth: int = 1,
) -> Sweep:
    """Generate every window at psi = base_psi * factor for each factor and measure the behaviour."""
    requested, behaved_psi, tg, gm, sm, jerk, collisions, rollouts = [], [], [], [], [], [], [], []
    mask = windows.mask
    moving_weight = lambda r: (mask & (r.speed > MIN_SPEED_FOR_TIME_GAP)).double()  # noqa: E731
    for factor in factors:
        psi = base_psi * factor
        r = run(model, windows, psi)
        rollouts.append(r)
        collisions.append(collision_rate(r, windows))
        requested.append(psi.double().numpy())
        behaved_psi.append(behaved(r, windows, metric, mode, smooth).numpy())
        w = moving_weight(r)
        # mean over moving samples; the time gap is NaN elsewhere, where the weight is 0
        tgap = (time_gap(r.gap.double(), r.speed.double()).nan_to_num(0.0) * w).sum(1) / w.sum(1)
        tg.append(tgap.numpy())
        m = mask.double()
        gm.append(((r.gap.double() * m).sum(1) / m.sum(1)).numpy())
        sm.append(((r.speed.double() * m).sum(1) / m.sum(1)).numpy())
        jerk.append(window_rms_jerk(r, windows))
    stack = lambda xs: np.stack(xs, axis=1)  # noqa: E731
    b = stack(behaved_psi)
    return Sweep(
        factors=np.asarray(factors, np.float64),
        requested=stack(requested),
        behaved=b,
        time_gap_mean=stack(tg),
        gap_mean=stack(gm),
        speed_mean=stack(sm),
        rms_jerk=stack(jerk),
        collision_rate=np.asarray(collisions, np.float64),
        spearman=spearman_rows(np.asarray(factors), b),
        rollouts=tuple(rollouts),
    )
