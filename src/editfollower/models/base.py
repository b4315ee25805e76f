"""What every car-following model shares: its config, input standardization and the closed-loop forward pass.

A model is a :class:`~editfollower.physics.Policy` (``begin`` over the recorded history, ``step`` per horizon
step) plus standardization buffers fitted on the training split. ``forward`` is always
:func:`~editfollower.physics.rollout`: no model has a second way to produce a trajectory.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from editfollower.discourtesy import METRICS
from editfollower.names import display_name
from editfollower.physics import ACCEL_LIMIT, COOLNESS, Rollout, rollout
from editfollower.types import N_STATE_FEATURES
from editfollower.windows import Normalization

#: ModelConfig fields that only some architectures read -> those architectures (elsewhere the field is ignored,
#: so the CLI refuses it and the benchmark leaves it at its default).
ARCHITECTURE_OPTIONS: dict[str, tuple[str, ...]] = {
    "idm_per_step": ("lstm_idm",),
    "idm_step_correction": ("lstm_idm",),
    "cah": ("idm", "lstm_idm"),
    "knob_branch": ("lstm", "lstm_idm", "transformer"),
}
#: How an Edit_ model reads a request (:attr:`ModelConfig.request`).
REQUESTS: tuple[str, ...] = ("relative", "absolute")
#: The request an architecture's Edit_ model reads unless told otherwise: relative where it was measured to pay
#: (docs/results.md: Edit_IDM, "Edit_IDM relative to the observed style").
DEFAULT_REQUEST: dict[str, str] = {
    "idm": "relative",
    "lstm": "absolute",
    "lstm_idm": "absolute",
    "transformer": "absolute",
}


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of a model; stored in every checkpoint, enough to rebuild it.

    Attributes:
        name: registry key (``lstm``, ``lstm_idm``, ``transformer``, ``idm``).
        conditioned: True for the ``Edit_`` variant (psi as input and a courtesy loss; for ``idm``, Edit_IDM:
            the six parameters affine in the standardized request, see ``request``).
        metric: the psi metric a conditioned model obeys (``speed``, ``acceleration``, ``jerk``, ``headway``).
        hidden: LSTM hidden size / Transformer width.
        layers: encoder layers.
        decoder_layers: Transformer decoder layers.
        heads: Transformer attention heads.
        idm_per_step: ``lstm_idm`` only: an LSTM cell re-estimates the IDM parameters at every horizon step
            (the default) instead of once per event. Per event, the knob of the paper's speed, acceleration
            and jerk metrics is weak, because one IDM parameter set cannot change a horizon's speed variation
            in one consistent direction (figures: docs/results.md).
        idm_step_correction: per-step ``lstm_idm`` only: the cell adds a correction to the event's parameters
            (the default) instead of re-estimating them at every step from its own state alone. A stored per-step
            config without the field (older than it) loads as False, the form it was trained with.
        dropout: dropout probability inside the networks.
        psi_scale: how psi is standardized for the input and the courtesy loss: ``log`` (standardized log psi,
            the default: every metric is positive and right-skewed, and a request of 0.5x should weigh the same
            for a calm and a lively driver) or ``linear`` (standardized psi, the paper's; needed for
            ``mode="paper"`` labels, which can be negative).
        cah: IDM-driven models (``idm``, ``lstm_idm``) only: drive the ACC model, IDM blended with the
            constant-acceleration heuristic (:data:`~editfollower.physics.COOLNESS`), instead of the paper's
            plain IDM (the default), so that a gap below the desired one is opened by easing off rather than by
            braking hard (figures: docs/results.md).
        request: how an ``Edit_`` model reads its request: ``relative`` to the style its history shows (the
            network, or Edit_IDM's parameter map, sees ``z(psi) - z(psi_observed)``, see
            :meth:`CarFollowingModel.request_z`: asked for the driver's own style, it sees 0 whatever that style
            is) or ``absolute`` (it sees ``z(psi)``). None: the architecture's :data:`DEFAULT_REQUEST`, or
            ``relative`` with a knob branch. A stored ``Edit_`` config without the field (older than it) loads as
            ``absolute``.
        knob_branch: ``Edit_`` ``lstm``, ``transformer`` and per-step (correcting) ``lstm_idm`` only: the width
            of a knob branch (:mod:`editfollower.models.knob_branch`), a network of its own that moves the baseline
            network's command (``lstm``, ``transformer``) or IDM parameters (``lstm_idm``) by the relative
            request, while the baseline network reads no psi; 0 (the default): psi is an input of the network
            itself. With a branch the request must be relative, and at factor 1 the model is its baseline network.
    """

    name: str
    conditioned: bool = False
    metric: str | None = None
    hidden: int = 64
    layers: int = 1
    decoder_layers: int = 1
    heads: int = 4
    idm_per_step: bool = True
    idm_step_correction: bool = True
    dropout: float = 0.0
    psi_scale: str = "log"
    cah: bool = False
    request: str | None = None
    knob_branch: int = 0

    def __post_init__(self) -> None:
        if self.psi_scale not in ("log", "linear"):
            raise ValueError(f"psi_scale must be 'log' or 'linear', got {self.psi_scale!r}")
        if not self.conditioned:  # a baseline has no knob: one canonical value
            object.__setattr__(self, "knob_branch", 0)
        if isinstance(self.knob_branch, bool) or not isinstance(self.knob_branch, int) or self.knob_branch < 0:
            raise ValueError(f"knob_branch must be a width >= 0, got {self.knob_branch!r}")
        if self.request is None and self.knob_branch:
            object.__setattr__(self, "request", "relative")
        if self.request is None or not self.conditioned:  # a baseline reads no request: one canonical value
            object.__setattr__(self, "request", DEFAULT_REQUEST.get(self.name, "absolute"))
        if self.request not in REQUESTS:
            raise ValueError(f"request must be one of {', '.join(REQUESTS)}, got {self.request!r}")
        if self.conditioned and self.metric not in METRICS:
            raise ValueError(f"an Edit_ model needs a psi metric, one of {', '.join(METRICS)}; got {self.metric!r}")
        if not self.conditioned and self.metric is not None:
            object.__setattr__(self, "metric", None)
        if not (self.name == "lstm_idm" and self.idm_per_step):  # read by per-step lstm_idm only: one value
            object.__setattr__(self, "idm_step_correction", True)
        if self.knob_branch:
            correcting = self.name == "lstm_idm" and self.idm_per_step and self.idm_step_correction
            if not (correcting or self.name in ("lstm", "transformer")):
                raise ValueError(
                    "a knob branch is built for lstm, transformer and the per-step (correcting) lstm_idm only"
                )
            if self.request != "relative":
                raise ValueError("a knob branch reads the request relative to the observed style: request='relative'")

    @property
    def display_name(self) -> str:
        """The table name: ``IDM``, ``LSTM``, ``LSTM_IDM``, ``Transformer`` (the paper's), ``Edit_`` before it for
        the conditioned variant (``Edit_IDM``, ``Edit_LSTM_IDM``...): :func:`editfollower.names.display_name`."""
        return display_name(self.name, self.conditioned)

    @property
    def coolness(self) -> float:
        """The ``coolness`` an IDM-driven model passes to :func:`~editfollower.physics.idm_acceleration`."""
        return COOLNESS if self.cah else 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`. A stored ``Edit_`` config without ``request`` (older than it) loads as
        ``absolute``, what it was trained with; Edit_IDM's earlier name of the field, ``idm_request``, is read as
        ``request``; a stored per-step ``lstm_idm`` config without ``idm_step_correction`` as False. TypeError or
        ValueError if malformed."""
        data = dict(data)
        if "idm_request" in data:
            data.setdefault("request", data.pop("idm_request"))
        elif data.get("conditioned") and "request" not in data:
            data["request"] = "absolute"
        if data.get("name") == "lstm_idm" and data.get("idm_per_step", True):
            data.setdefault("idm_step_correction", False)
        return cls(**data)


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
        (:meth:`~editfollower.windows.Normalization.observed_psi`, the leak-free anchor), for an ``Edit_`` model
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
