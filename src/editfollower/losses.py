"""Training losses: speed, spacing, courtesy (the paper's three) and the safety terms of extra psi requests.

``MSE(speed) + MSE(spacing) + alpha * MSE(psi_behaved, psi_requested)`` for the recorded request, psi in
training-standardized units (DESIGN.md, "Loss"). Requests drawn around the recorded psi have no recorded
trajectory, so only the courtesy and safety terms apply to them ("Training with various psi").
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

from editfollower.discourtesy import discourtesy
from editfollower.physics import Rollout
from editfollower.windows import WindowBatch

SAFE_GAP = 2.0  # [m] gaps below this are penalised (a collision is gap <= 0)
COMFORT_ACCELERATION = 4.0  # [m/s^2] |acceleration| above this is penalised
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


def safety_penalty(rollout: Rollout, mask: Tensor) -> Tensor:
    """Squared shortfall below :data:`SAFE_GAP` [m] plus squared excess over :data:`COMFORT_ACCELERATION`."""
    weight = mask.to(rollout.gap.dtype)
    close = torch.relu(SAFE_GAP - rollout.gap) ** 2
    harsh = torch.relu(rollout.acceleration.abs() - COMFORT_ACCELERATION) ** 2
    return ((close + harsh) * weight).sum() / weight.sum().clamp_min(1.0)


def direction_hinge(moved: Tensor, turned: Tensor, margin: float = 0.5) -> Tensor:
    """Squared shortfall of ``moved`` (change of behaved psi) below ``margin`` times ``turned`` (change of the
    request), in the request's direction; zero once behaviour moves the right way far enough. (B,) -> (B,)."""
    return torch.relu(margin * turned.abs() - torch.sign(turned) * moved) ** 2


@dataclass(frozen=True)
class LossTerms:
    """The parts of one batch's loss (scalars); ``total`` is what is minimised."""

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
) -> LossTerms:
    """Loss of one batch, with training at various psi for a conditioned model.

    The recorded request and ``extra_requests`` requests ``psi_recorded * U(request_range)`` per window run as one
    batched rollout (one forward pass, which DistributedDataParallel needs). A baseline runs the recorded
    windows only.

    Args:
        model: a CarFollowingModel (or DistributedDataParallel around one).
        batch: B windows.
        alpha: weight of the courtesy terms.
        request_range: factors drawn uniformly for the extra requests.
        extra_requests: extra requests per window (0: the paper's recipe alone).
        generator: random source of the request factors (seeded by the trainer for reproducibility).
        knob_weight: weight of the knob term: for each extra request, the change of behaved psi from the
            recorded request's rollout must equal the change of requested psi (standardized units). Unlike the
            courtesy MSE it ignores the per-window offset that the leader's motion sets, and asks only that the
            knob moves behaviour by what it is turned (0: off, the paper's recipe).
        rank_weight: weight of the direction hinge: each extra request's behaved psi must move from the recorded
            request's in the direction the request moved, by at least ``rank_margin`` of the requested change
            (standardized units). The knob term alone lets a model trade a few events that go the wrong way for
            a closer fit elsewhere; the hinge costs nothing once the direction is right.
    """
    core = model.module if hasattr(model, "module") else model
    config = core.config
    b = len(batch)
    mask, dt = batch.mask, batch.dt
    if not config.conditioned:
        out = model(batch.history, batch.leader_speed, dt)
        speed, spacing = masked_mse(out.speed, batch.speed, mask), masked_mse(out.gap, batch.gap, mask)
        safety = safety_penalty(out, mask)
        zero = speed.new_zeros(())
        return LossTerms(speed + spacing + SAFETY_WEIGHT * safety, speed, spacing, zero, zero, safety, zero)
    psi = batch.psi[config.metric]
    low, high = request_range
    factors = low + (high - low) * torch.rand(b * extra_requests, generator=generator, dtype=psi.dtype)
    requests = torch.cat([psi, psi.repeat(extra_requests) * factors.to(psi.device)])
    repeat = 1 + extra_requests
    history = batch.history.repeat(repeat, 1, 1)
    leader = batch.leader_speed.repeat(repeat, 1)
    all_mask = mask.repeat(repeat, 1)
    out = model(history, leader, dt, requests)
    behaved = core.standardize_psi(behaved_psi(out, config.metric, dt, all_mask, mode, smooth))
    wanted = core.standardize_psi(requests)
    recorded = Rollout(*(x[:b] for x in (out.speed, out.gap, out.acceleration, out.command)))
    speed = masked_mse(recorded.speed, batch.speed, mask)
    spacing = masked_mse(recorded.gap, batch.gap, mask)
    courtesy = ((behaved[:b] - wanted[:b]) ** 2).mean()
    courtesy_extra = ((behaved[b:] - wanted[b:]) ** 2).mean() if extra_requests else speed.new_zeros(())
    safety = safety_penalty(out, all_mask)
    total = speed + spacing + alpha * (courtesy + extra_requests * courtesy_extra) + SAFETY_WEIGHT * safety
    knob = speed.new_zeros(())
    if extra_requests and knob_weight:
        moved = behaved[b:] - behaved[:b].repeat(extra_requests)
        turned = wanted[b:] - wanted[:b].repeat(extra_requests)
        knob = ((moved - turned) ** 2).mean()
        total = total + knob_weight * extra_requests * knob
    if extra_requests and rank_weight:
        moved = behaved[b:] - behaved[:b].repeat(extra_requests)
        turned = wanted[b:] - wanted[:b].repeat(extra_requests)
        total = total + rank_weight * extra_requests * direction_hinge(moved, turned, rank_margin).mean()
    return LossTerms(total, speed, spacing, courtesy, courtesy_extra, safety, knob)
