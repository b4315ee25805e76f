"""Training losses: speed, spacing, courtesy (the paper's three), the knob terms and the safety term of psi requests.

Every window of a batch runs once at its anchor request (factor 1) and ``extra_requests`` times at factors of it;
psi is in training-standardized units (docs/design.md, "Loss", "Training with various psi"). Two anchors:

- ``history`` (the default, leak-free): the anchor is the calibrated psi of the window's own history
  (:meth:`~editfollower.data.windows.Normalization.anchor_psi`), so no model input is computed from the horizon. The
  factor-1 rollout is "this driver" and carries the trajectory loss (speed + spacing MSE) and the safety term:
  exactly a baseline's loss. The extras carry the knob term and the direction hinge, measured from the factor-1
  rollout (behaved psi must move by what the request moved), and the safety term. There is no courtesy MSE in
  the total: the recorded horizon's psi is not the request, and pulling behaved psi onto the request at factor 1
  would pull the rollout away from the recording the trajectory loss fits; the request only has to move
  behaviour, relative to that rollout. The factor-1 rollout enters the knob terms as a fixed reference
  (detached), so its gradient comes from the recording alone. Both courtesy MSEs are still computed, for the
  log: factor-1 behaved psi against the recorded psi (how well "this driver" is reproduced), extras against
  their requests.
- ``recorded`` (the paper's recipe): the anchor is the recorded psi of the horizon the model is scored on.
  ``MSE(speed) + MSE(spacing) + alpha * MSE(psi_behaved, psi_requested)`` at the recorded request, the courtesy
  MSE of the extras, the knob terms and safety; the extras have no recorded trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

from editfollower.core.discourtesy import discourtesy
from editfollower.core.physics import Rollout, mean_square_jerk
from editfollower.data.windows import WindowBatch, request_anchor
from editfollower.evaluation.knob import COMFORT_JERK_RATIO_MAX

SAFE_GAP = 2.0  # [m] gaps below this are penalised (a collision is gap <= 0)
COMFORT_ACCELERATION = 4.0  # [m/s^2] |acceleration| above this is penalised
#: [m/s^2] a deceleration rate to avoid a crash (closing speed^2 / 2 gap) above this costs in the extra requests'
#: safety (:func:`knob_safety`): braking should start before the gap is short
DRAC_MAX = 2.0
SAFETY_WEIGHT = 1.0


def masked_mse(prediction: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Mean squared error over valid samples; prediction, target, mask: (B, F)."""
    weight = mask.to(prediction.dtype)
    return ((prediction - target) ** 2 * weight).sum() / weight.sum().clamp_min(1.0)


def behaved_psi(
    rollout: Rollout, metric: str, dt: float, mask: Tensor, mode: str = "magnitude", smooth: int = 1
) -> Tensor:
    """(B,) discourtesy of the generated horizon, by the same function that labels the data."""
    return discourtesy(rollout.speed, dt, metric, gap=rollout.gap, mask=mask, mode=mode, smooth=smooth)


def close_and_harsh(rollout: Rollout) -> Tensor:
    """(B, F) per sample: squared shortfall of the gap below :data:`SAFE_GAP` [m] plus squared excess of
    |acceleration| over :data:`COMFORT_ACCELERATION` [m/s^2]."""
    close = torch.relu(SAFE_GAP - rollout.gap) ** 2
    harsh = torch.relu(rollout.acceleration.abs() - COMFORT_ACCELERATION) ** 2
    return close + harsh


def late_braking(rollout: Rollout, leader_speed: Tensor) -> Tensor:
    """(B, F) per sample: squared excess over :data:`DRAC_MAX` of the deceleration rate to avoid a crash,
    ``closing^2 / (2 max(gap, SAFE_GAP))`` [m/s^2] (the braking that stops the closing before contact if the
    leader holds its speed; below SAFE_GAP the gap term takes over). leader_speed: (B, F) [m/s]."""
    closing = torch.relu(rollout.speed - leader_speed)
    return torch.relu(closing**2 / (2 * rollout.gap.clamp_min(SAFE_GAP)) - DRAC_MAX) ** 2


def safety_penalty(rollout: Rollout, mask: Tensor) -> Tensor:
    """Mean of :func:`close_and_harsh` over the valid samples of ``mask`` (B, F)."""
    weight = mask.to(rollout.gap.dtype)
    return (close_and_harsh(rollout) * weight).sum() / weight.sum().clamp_min(1.0)


def knob_safety(rollout: Rollout, leader_speed: Tensor, mask: Tensor) -> Tensor:
    """Safety of the knob's other settings: per rollout the sum over its valid samples of
    :func:`close_and_harsh` and :func:`late_braking`, averaged over the rollouts. Summed over time, not averaged:
    a setting that runs into its leader fails its window, and a mean over every sample of a batch dilutes that
    failure until it moves nothing. rollout, leader_speed [m/s], mask: (B, F) -> scalar."""
    weight = mask.to(rollout.gap.dtype)
    cost = (close_and_harsh(rollout) + late_braking(rollout, leader_speed)) * weight
    return cost.sum() / mask.any(dim=1).sum().clamp_min(1)


def direction_hinge(moved: Tensor, turned: Tensor, margin: float = 0.5) -> Tensor:
    """Squared shortfall of ``moved`` (change of behaved psi) below ``margin`` times ``turned`` (change of the
    request), in the request's direction; zero once behaviour moves the right way far enough. (B,) -> (B,)."""
    return torch.relu(margin * turned.abs() - torch.sign(turned) * moved) ** 2


def jerk_excess(rollout: Rollout, mask: Tensor, b: int, extra_requests: int, dt: float) -> Tensor:
    """How far the extra requests' rollouts are jerkier than their own factor-1 rollout allows: per extra
    rollout, the excess of its mean squared jerk over ``COMFORT_JERK_RATIO_MAX**2`` times that of the factor-1
    rollout of the same window (held fixed), averaged [m^2/s^6]. Zero while a knob setting drives no more than
    that much jerkier than the driver's own style.

    Args:
        rollout: ((1 + extra_requests) B, F) rollouts, the factor-1 copies first. mask: the same rows' valid
            samples. b: B windows. dt: step [s].
    """
    mean_square = mean_square_jerk(rollout.acceleration, mask, dt)  # ((1 + extra) B,)
    allowed = COMFORT_JERK_RATIO_MAX**2 * mean_square[:b].detach().repeat(extra_requests)
    return torch.relu(mean_square[b:] - allowed).mean()


@dataclass(frozen=True)
class LossTerms:
    """The parts of one batch's loss (scalars); ``total`` is what is minimised (under ``anchor="history"`` the two
    courtesy terms are measured for the log, not part of it)."""

    total: Tensor
    speed: Tensor
    spacing: Tensor
    courtesy: Tensor
    courtesy_extra: Tensor
    safety: Tensor
    knob: Tensor

    def detached(self) -> dict[str, float]:
        """Floats for logs."""
        return {f.name: float(getattr(self, f.name).detach()) for f in fields(self)}


def psi_requests(
    anchor_psi: Tensor,
    extra_requests: int,
    request_range: tuple[float, float],
    generator: torch.Generator | None,
) -> Tensor:
    """((1 + extra_requests) * B,) raw requests: ``anchor_psi`` (B,) itself (factor 1), then ``extra_requests``
    copies of it times factors drawn uniformly from ``request_range``."""
    low, high = request_range
    b = anchor_psi.shape[0]
    factors = low + (high - low) * torch.rand(b * extra_requests, generator=generator, dtype=anchor_psi.dtype)
    return torch.cat([anchor_psi, anchor_psi.repeat(extra_requests) * factors.to(anchor_psi.device)])


def batch_loss(
    model: torch.nn.Module,
    batch: WindowBatch,
    *,
    alpha: float,
    request_range: tuple[float, float] = (0.5, 1.5),
    extra_requests: int = 1,
    generator: torch.Generator | None = None,
    mode: str = "magnitude",
    smooth: int = 1,
    knob_weight: float = 0.0,
    rank_weight: float = 0.0,
    rank_margin: float = 0.5,
    anchor: str = "history",
    comfort_weight: float = 0.0,
    jerk_weight: float = 0.0,
    knob_safety_weight: float = 0.0,
) -> LossTerms:
    """Loss of one batch, with training at various psi for a conditioned model (see the module docstring).

    The anchor request and ``extra_requests`` requests ``anchor * U(request_range)`` per window run as one batched
    rollout (one forward pass, which DistributedDataParallel needs). A baseline runs the windows once, without
    psi: speed + spacing MSE and safety (and the jerk term where ``jerk_weight`` is set).

    Args:
        model: a CarFollowingModel (or DistributedDataParallel around one).
        batch: B windows.
        alpha: weight of the courtesy terms (``anchor="recorded"`` only).
        request_range: factors drawn uniformly for the extra requests.
        extra_requests: extra requests per window (0: the anchor request alone).
        generator: random source of the request factors (seeded by the trainer for reproducibility).
        mode, smooth: psi options of the labels (behaved psi and the history anchor use the same).
        knob_weight: weight of the knob term: for each extra request, the change of behaved psi from the
            anchor request's rollout must equal the change of requested psi (standardized units). Unlike the
            courtesy MSE it ignores the per-window offset that the leader's motion sets, and asks only that the
            knob moves behaviour by what it is turned (0: off).
        rank_weight: weight of the direction hinge: each extra request's behaved psi must move from the anchor
            request's in the direction the request moved, by at least ``rank_margin`` of the requested change
            (standardized units). The knob term alone lets a model trade a few events that go the wrong way for
            a closer fit elsewhere; the hinge costs nothing once the direction is right.
        anchor: ``history`` (leak-free, the default) or ``recorded`` (the paper's recipe); see :data:`ANCHORS`.
        comfort_weight: weight of :func:`jerk_excess`, the comfort of the knob's other settings (0: off; it is
            part of ``total``, not a logged term of its own).
        jerk_weight: weight of the mean square jerk [m^2/s^6] of every rollout of the batch, a baseline's too (0:
            off; part of ``total``): smooth in absolute terms, where :func:`jerk_excess` compares with factor 1.
        knob_safety_weight: weight of :func:`knob_safety` of the extra requests' rollouts (0: off; part of
            ``total``): their safety per window, with late braking, on top of the mean safety penalty.
    """
    core = model.module if hasattr(model, "module") else model
    config = core.config
    b = len(batch)
    mask, dt = batch.mask, batch.dt
    if not config.conditioned:
        return _baseline_loss(model, batch, jerk_weight)
    requests = psi_requests(request_anchor(core, batch, anchor, mode, smooth), extra_requests, request_range, generator)
    repeat = 1 + extra_requests
    history = batch.history.repeat(repeat, 1, 1)
    leader = batch.leader_speed.repeat(repeat, 1)
    all_mask = mask.repeat(repeat, 1)
    out = model(history, leader, dt, requests)
    behaved = core.standardize_psi(behaved_psi(out, config.metric, dt, all_mask, mode, smooth))
    wanted = core.standardize_psi(requests)
    first = out.rows(slice(None, b))
    speed = masked_mse(first.speed, batch.speed, mask)
    spacing = masked_mse(first.gap, batch.gap, mask)
    leak_free = anchor == "history"
    # leak-free: the factor-1 copy is compared with the recorded psi (a target, like the trajectory), for the log
    target = core.standardize_psi(batch.psi[config.metric]) if leak_free else wanted[:b]
    courtesy = ((behaved[:b] - target) ** 2).mean()
    courtesy_extra = ((behaved[b:] - wanted[b:]) ** 2).mean() if extra_requests else speed.new_zeros(())
    safety = safety_penalty(out, all_mask)
    total = speed + spacing + SAFETY_WEIGHT * safety
    if not leak_free:
        total = speed + spacing + alpha * (courtesy + extra_requests * courtesy_extra) + SAFETY_WEIGHT * safety
    reference = behaved[:b].detach() if leak_free else behaved[:b]  # leak-free: the recording alone moves it
    moved = behaved[b:] - reference.repeat(extra_requests)
    turned = wanted[b:] - wanted[:b].repeat(extra_requests)
    weights = (knob_weight, rank_weight, rank_margin, comfort_weight, jerk_weight, knob_safety_weight)
    total, knob = _knob_terms(total, out, (moved, turned), (leader, all_mask, b, extra_requests, dt), weights)
    return LossTerms(total, speed, spacing, courtesy, courtesy_extra, safety, knob)


def _baseline_loss(model: torch.nn.Module, batch: WindowBatch, jerk_weight: float) -> LossTerms:
    """A baseline's loss of one batch: its one rollout's speed + spacing MSE and safety, and the jerk term."""
    mask, dt = batch.mask, batch.dt
    out = model(batch.history, batch.leader_speed, dt)
    speed, spacing = masked_mse(out.speed, batch.speed, mask), masked_mse(out.gap, batch.gap, mask)
    safety = safety_penalty(out, mask)
    total = speed + spacing + SAFETY_WEIGHT * safety
    if jerk_weight:
        total = total + jerk_weight * mean_square_jerk(out.acceleration, mask, dt).mean()
    zero = speed.new_zeros(())
    return LossTerms(total, speed, spacing, zero, zero, safety, zero)


def _knob_terms(
    total: Tensor,
    out: Rollout,
    change: tuple[Tensor, Tensor],
    rows: tuple[Tensor, Tensor, int, int, float],
    weights: tuple[float, float, float, float, float, float],
) -> tuple[Tensor, Tensor]:
    """``total`` with the knob, direction, comfort, jerk and knob-safety terms added (in that order, as
    :func:`batch_loss` documents them), and the knob term. ``change``: (behaved move, requested move) of the
    extra requests (E*B,) standardized; ``rows``: (leader speed (R*B, F), mask (R*B, F), B, E, dt);
    ``weights``: (knob, rank, rank margin, comfort, jerk, knob safety)."""
    moved, turned = change
    leader, all_mask, b, extra_requests, dt = rows
    knob_weight, rank_weight, rank_margin, comfort_weight, jerk_weight, knob_safety_weight = weights
    knob = total.new_zeros(())
    if extra_requests and knob_weight:
        knob = ((moved - turned) ** 2).mean()
        total = total + knob_weight * extra_requests * knob
    if extra_requests and rank_weight:
        total = total + rank_weight * extra_requests * direction_hinge(moved, turned, rank_margin).mean()
    if extra_requests and comfort_weight:
        total = total + comfort_weight * extra_requests * jerk_excess(out, all_mask, b, extra_requests, dt)
    if jerk_weight:
        total = total + jerk_weight * mean_square_jerk(out.acceleration, all_mask, dt).mean()
    if extra_requests and knob_safety_weight:
        extras = out.rows(slice(b, None))
        total = total + knob_safety_weight * extra_requests * knob_safety(extras, leader[b:], all_mask[b:])
    return total, knob
