"""``idm``: the classical Intelligent Driver Model with six global parameters, fitted through the same rollout
and loss as every learned model: the physics anchor they must beat.

``Edit_IDM`` (``config.conditioned``) is the baseline at equal requests. Each of the six raw (unsquashed)
parameters is an affine function of how far the request departs from the style the window's own history shows,
``raw = raw0 + w (z(psi) - z(psi_observed))`` with ``z = standardize_psi`` and ``psi_observed`` the calibrated
history psi (:meth:`~editfollower.data.windows.Normalization.observed_psi`, the anchor of leak-free training), squashed
into :data:`~editfollower.core.physics.IDM_BOUNDS` as for IDM. Asked for the driver's own style it is the fitted IDM;
asked for twice that, every driver's parameters move by the same amount. An absolute request (a time gap) keeps
its meaning through the observed style: asking a driver who keeps 2 s for 1 s moves the parameters as far as
asking one who keeps 1 s for 0.5 s.

Why relative: one map from the absolute request to six parameters is shared by the fit at factor 1 (across
events, through each history's psi, a noisy estimate of the horizon's style) and by the knob (within an event),
and the two pull its slope apart: a wide knob then costs accuracy at factor 1 (figures: docs/results.md).
``request="absolute"`` keeps that earlier map, ``raw0 + w z(psi)`` (a stored Edit_IDM config older than the
option loads with it).

``w`` starts at zero, so an untrained Edit_IDM is IDM at every request, and the fit alone finds how the parameters
follow the request; no prior such as ``T = 1 / psi`` is built in (the jam spacing s0 and the horizon's transient
stand between T and the behaved ``v / gap``, and it would give Edit_IDM a hand-made start that no other ``Edit_``
model gets). Every ``Edit_`` model is judged against Edit_IDM at the same request
(:func:`editfollower.experiments.tables.equal_request_table`).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

from editfollower.core.physics import IDM_BOUNDS, IDM_DEFAULTS, IDMParams, idm_acceleration
from editfollower.core.types import Feature
from editfollower.data.windows import Normalization
from editfollower.models.base import CarFollowingModel, ModelConfig

#: IDM's squashed parameters learn at this multiple of the network learning rate (1e-2 vs 1e-3, docs/design.md).
IDM_LR_MULTIPLIER = 10.0
#: Request factors around the training median psi at which :meth:`IDMFollower.describe` reports Edit_IDM.
DESCRIBE_FACTORS: tuple[float, ...] = (0.5, 1.0, 1.5)


class IDMState(NamedTuple):
    """The state of :class:`IDMFollower`: constant over the horizon (the ONNX export's state).

    Attributes:
        idm_params: the parameters in force: scalars for IDM, (B,) each for Edit_IDM.
    """

    idm_params: IDMParams


class IDMFollower(CarFollowingModel):
    """IDM with global parameters (starting from typical passenger-car values); with ``config.conditioned``,
    Edit_IDM, whose raw parameters move linearly with the standardized request, by default relative to the style
    the history shows (module docstring)."""

    def __init__(self, config: ModelConfig, normalization: Normalization) -> None:
        super().__init__(config, normalization)
        self.raw = nn.Parameter(IDMParams.raw_from_values(IDM_DEFAULTS).float())  # (6,) ordered as IDM_BOUNDS
        # Edit_IDM only, so that a plain IDM checkpoint holds exactly the parameters it always held
        self.slope = nn.Parameter(torch.zeros(len(IDM_BOUNDS))) if config.conditioned else None

    def raw_params(self, psi: Tensor | None = None, observed: Tensor | None = None) -> Tensor:
        """Unsquashed parameters, ordered as IDM_BOUNDS: (6,) for IDM (``psi`` unused); (B, 6) for Edit_IDM at raw
        requests ``psi`` (B,), relative to the raw observed psi ``observed`` (B,) (``request="relative"``, which
        needs it) or absolute (:meth:`~editfollower.models.base.CarFollowingModel.request_z`)."""
        if self.slope is None:
            return self.raw
        if psi is None:
            raise ValueError(f"{self.config.display_name} needs a requested psi")
        if self.config.request == "relative" and observed is None:
            raise ValueError(f"{self.config.display_name} needs the psi its history shows")
        z = self.request_z(psi, observed if self.config.request == "relative" else None)
        return self.raw + z.to(self.raw.dtype).unsqueeze(-1) * self.slope  # (B, 6)

    def params(self, psi: Tensor | None = None, observed: Tensor | None = None) -> IDMParams:
        """The fitted parameters in physical units: scalars for IDM, (B,) each for Edit_IDM at requests ``psi``
        (B,) raw, relative to the observed psi ``observed`` (B,) raw (:meth:`raw_params`)."""
        return IDMParams.from_raw(self.raw_params(psi, observed))

    def parameter_groups(self, lr: float) -> list[dict[str, Any]]:
        """One group: the raw parameters (and Edit_IDM's slopes) at ``IDM_LR_MULTIPLIER`` x ``lr``."""
        return [{"params": [p for p in (self.raw, self.slope) if p is not None], "lr": lr * IDM_LR_MULTIPLIER}]

    def begin(self, history: Tensor, psi: Tensor | None) -> IDMState:
        """The state is the parameters (:class:`IDMState`; (B,) each for Edit_IDM at psi (B,) raw); only a relative
        Edit_IDM reads the history (B, H, 4) raw, for the style it shows."""
        if not self.config.conditioned:
            return IDMState(self.params())
        return IDMState(self.params(psi, self.observed_psi(history)))

    def step(self, state: IDMState, observation: Tensor) -> tuple[Tensor, IDMState]:
        """observation (B, 4) raw -> IDM acceleration (B,) [m/s^2]; the state does not change."""
        gap, v_leader, v_follower = (observation[:, f] for f in (Feature.GAP, Feature.V_LEADER, Feature.V_FOLLOWER))
        return idm_acceleration(gap, v_follower, v_leader, state.idm_params, self.config.coolness), state

    def describe(self) -> dict[str, float]:
        """Parameter name -> value [SI units], for reports.

        IDM: the six parameters. Edit_IDM: the fitted function, per parameter ``<name>_raw0`` and ``<name>_w``
        (raw units per standardized request), ``<name>`` at the training median psi (``psi_median``, raw units of
        the metric) and ``<name>_at_<f>x`` at f x that median for each factor of :data:`DESCRIBE_FACTORS` but 1;
        for a relative Edit_IDM, a driver whose history shows the median.
        """
        with torch.no_grad():
            if self.slope is None:
                return {k: float(v) for k, v in self.params().as_dict().items()}
            median = self.normalization.psi_median[self.config.metric]
            requests = torch.tensor([f * median for f in DESCRIBE_FACTORS], dtype=self.raw.dtype)
            observed = torch.full_like(requests, median) if self.config.request == "relative" else None
            at_requests = self.params(requests, observed).as_dict()
            out = {"psi_median": median}
            for i, name in enumerate(IDM_BOUNDS):
                out[f"{name}_raw0"], out[f"{name}_w"] = float(self.raw[i]), float(self.slope[i])
                for factor, value in zip(DESCRIBE_FACTORS, at_requests[name].tolist(), strict=True):
                    out[name if factor == 1.0 else f"{name}_at_{factor:g}x"] = value
            return out
