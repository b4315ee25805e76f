"""What every car-following model shares: its config, input standardization and the closed-loop forward pass.

A model is a :class:`~editfollower.core.physics.Policy` (``begin`` over the recorded history, ``step`` per horizon
step) plus standardization buffers fitted on the training split. ``forward`` is always
:func:`~editfollower.core.physics.rollout`: no model has a second way to produce a trajectory.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from editfollower.config import ARCHITECTURE_OPTIONS, DEFAULT_REQUEST, REQUESTS, ModelConfig
from editfollower.core.physics import ACCEL_LIMIT, Rollout, rollout
from editfollower.core.types import N_STATE_FEATURES
from editfollower.data.windows import Normalization

__all__ = ["ARCHITECTURE_OPTIONS", "DEFAULT_REQUEST", "REQUESTS", "CarFollowingModel", "ModelConfig"]


def bounded_acceleration(raw: Tensor) -> Tensor:
    """A network output as an acceleration command, smoothly bounded by +-ACCEL_LIMIT [m/s^2]."""
    return ACCEL_LIMIT * torch.tanh(raw / ACCEL_LIMIT)


class CarFollowingModel(nn.Module):
    """Base class: standardization buffers, the psi input, and ``forward`` = closed-loop rollout.

    Subclasses implement ``begin(history, psi)`` and ``step(state, observation)`` of the Policy protocol and may
    override :meth:`parameter_groups` (for example a larger learning rate on IDM parameter heads).
    """

    def __init__(self, config: ModelConfig, normalization: Normalization) -> None:
        super().__init__()
        self.config = config
        self.normalization = normalization
        self.register_buffer("state_mean", torch.tensor(normalization.state_mean, dtype=torch.float32))
        self.register_buffer("state_std", torch.tensor(normalization.state_std, dtype=torch.float32))
        metric = config.metric
        psi_mean, psi_std = 0.0, 1.0
        if metric and config.psi_scale == "log":
            psi_mean, psi_std = normalization.psi_log_mean[metric], normalization.psi_log_std[metric]
            if psi_mean != psi_mean:  # NaN: some training psi <= 0
                raise ValueError(f"psi_scale='log' needs positive {metric} psi; use psi_scale='linear'")
        elif metric:
            psi_mean, psi_std = normalization.psi_mean[metric], normalization.psi_std[metric]
        self.register_buffer("psi_mean", torch.tensor(psi_mean, dtype=torch.float32))
        self.register_buffer("psi_std", torch.tensor(psi_std, dtype=torch.float32))

    @property
    def n_inputs(self) -> int:
        """Features per step: ``[gap, v_leader, v_follower, dv]`` plus psi for an ``Edit_`` model."""
        return N_STATE_FEATURES + int(self.config.conditioned)

    @property
    def n_network_inputs(self) -> int:
        """Features per step the model's own network reads (:meth:`network_inputs`): :attr:`n_inputs`, without psi
        beside a knob branch, which takes psi instead."""
        return N_STATE_FEATURES + int(self.config.conditioned and not self.config.knob_branch)

    def standardize_state(self, state: Tensor) -> Tensor:
        """Standardized ``[gap, v_leader, v_follower, dv]`` (..., 4) from the raw ``state`` (..., 4)."""
        return (state - self.state_mean) / self.state_std

    def network_inputs(self, state: Tensor, psi: Tensor | None) -> Tensor:
        """What the model's own network reads (..., n): :meth:`inputs`, or without psi beside a knob branch
        (``ModelConfig.knob_branch``), which reads :meth:`inputs` itself."""
        return self.standardize_state(state) if self.config.knob_branch else self.inputs(state, psi)

    def knob_begin(self, history: Tensor, psi: Tensor) -> tuple[tuple[Tensor, Tensor], Tensor]:
        """The model's knob branch (``self.knob``, :class:`~editfollower.models.knob_branch.KnobBranch`) begun on
        the history (B, H, 4) raw and the psi the network reads (B,): its cell's state and the event's offsets."""
        return self.knob.begin(self.inputs(history, psi), self.standardize_psi(psi))

    def knob_step(
        self, branch: tuple[Tensor, Tensor], observation: Tensor, psi: Tensor, context: Tensor
    ) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """One step of the model's knob branch: observation (B, 4) raw, the psi the network reads (B,) and the
        network's new hidden state ``context`` -> the step's offsets and the branch's next cell state."""
        return self.knob.step(branch, self.inputs(observation, psi), context, self.standardize_psi(psi))

    def inputs(self, state: Tensor, psi: Tensor | None) -> Tensor:
        """Standardized model input (..., n_inputs) from raw ``state`` (..., 4) and raw ``psi`` (B,)."""
        x = self.standardize_state(state)
        if not self.config.conditioned:
            return x
        if psi is None:
            raise ValueError(f"{self.config.display_name} needs a requested psi")
        z = self.standardize_psi(psi)
        z = z.reshape(z.shape + (1,) * (x.dim() - z.dim()))
        return torch.cat([x, z.expand(*x.shape[:-1], 1)], dim=-1)

    def standardize_psi(self, psi: Tensor) -> Tensor:
        """Raw psi -> training-standardized (log) psi, the model's input and the courtesy loss's unit."""
        if self.config.psi_scale == "log":
            psi = torch.log(psi.clamp_min(1e-6))
        return (psi - self.psi_mean) / self.psi_std

    def unstandardize_psi(self, z: Tensor) -> Tensor:
        """Inverse of :meth:`standardize_psi`: standardized (log) psi -> raw psi."""
        psi = z * self.psi_std + self.psi_mean
        return torch.exp(psi) if self.config.psi_scale == "log" else psi

    def observed_psi(self, history: Tensor) -> Tensor | None:
        """(B,) raw psi that the history (B, H, 4) raw shows, in ``history``'s dtype
        (:meth:`~editfollower.data.windows.Normalization.observed_psi`, the leak-free anchor), for an ``Edit_`` model
        that reads its request relative to it; None otherwise."""
        if not self.config.conditioned or self.config.request != "relative":
            return None
        return self.normalization.observed_psi(history, self.config.metric)

    def request_z(self, psi: Tensor, observed: Tensor | None) -> Tensor:
        """What a request means to the model, standardized: ``z(psi)`` (B,) for raw requests ``psi`` (B,), less
        ``z(observed)`` where the raw observed psi ``observed`` (B,) is given (a relative model)."""
        z = self.standardize_psi(psi)
        return z if observed is None else z - self.standardize_psi(observed.to(psi.dtype))

    def request_input(self, history: Tensor, psi: Tensor | None) -> Tensor | None:
        """The raw psi (B,) a network reads for the raw requests ``psi`` (B,) after the history (B, H, 4) raw:
        ``psi`` itself for an absolute model; for a relative one the psi whose standardized value is
        :meth:`request_z`, so that every later use of it (inputs, heads, fast paths, export) sees the request's
        departure from the observed style. None for a baseline."""
        if psi is None:
            return None
        observed = self.observed_psi(history)
        return psi if observed is None else self.unstandardize_psi(self.request_z(psi, observed))

    def parameter_groups(self, lr: float) -> list[dict[str, Any]]:
        """Optimizer parameter groups; by default one group at ``lr``."""
        return [{"params": [p for p in self.parameters() if p.requires_grad], "lr": lr}]

    def begin(self, history: Tensor, psi: Tensor | None) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError

    def step(self, state: Any, observation: Tensor) -> tuple[Tensor, Any]:  # pragma: no cover - abstract
        raise NotImplementedError

    def forward(self, history: Tensor, leader_speed: Tensor, dt: float, psi: Tensor | None = None) -> Rollout:
        """Closed-loop horizon: history (B, H, 4), leader_speed (B, F), psi (B,) raw -> Rollout of (B, F)."""
        return rollout(self, history, leader_speed, dt, psi if self.config.conditioned else None)
