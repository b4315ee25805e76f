"""``lstm_idm``: an LSTM reads the history (and psi) and sets the six IDM parameters; the IDM drives the horizon.

Parameters are squashed into the physical bounds of docs/design.md (:data:`~editfollower.core.physics.IDM_BOUNDS`) and
start at typical passenger-car values. The encoder's final state sets one parameter set per event. By default
(``idm_per_step=True``) an LSTM cell then runs along the horizon and adds a correction to those parameters at every
step from what the follower observes; the correction starts at zero, so an untrained per-step model drives as the
per-event one, and the cell only has to learn how the driver departs from the event's parameters (fitting the
parameters from scratch at every step overfits the few training events: docs/results.md). ``idm_per_step=False``
keeps the event's parameter set for the whole horizon (an interpretable driver, but a weak knob for the paper's
metrics: see ModelConfig). Either way :func:`~editfollower.core.physics.idm_acceleration` itself, with its guards,
produces every acceleration, so its interaction term always brakes for a closing gap.

An ``Edit_`` model reads psi in one of two ways. By default the request is an input of the network itself (a psi
column in the LSTMs and the trunk) and moves the raw parameters linearly with an event- and step-dependent slope.
With a knob branch (``knob_branch`` > 0, :mod:`editfollower.models.knob_branch`) the network is the baseline's,
reading no psi, and the branch adds the request's offsets to the event's and every step's raw parameters.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

from editfollower.core import fastpath
from editfollower.core.physics import IDM_DEFAULTS, N_IDM, IDMParams, idm_acceleration
from editfollower.core.types import N_STATE_FEATURES, Feature
from editfollower.data.windows import Normalization
from editfollower.models.base import CarFollowingModel, ModelConfig
from editfollower.models.fastpath.lstm_idm import lstm_idm_inference, lstm_idm_rollout
from editfollower.models.idm import IDM_LR_MULTIPLIER
from editfollower.models.knob_branch import KnobBranch
from editfollower.models.lstm import encode, history_lstm


class LSTMIDMState(NamedTuple):
    """The recurrent state of :class:`LSTMIDMFollower` between two steps (the ONNX export's state, by field order).
    A field a configuration does not use is None.

    Attributes:
        h, c: (B, hidden) the decoder cell's state (per step only).
        idm_raw: (B, 6) the event's unsquashed IDM parameters, ordered as IDM_BOUNDS, knob branch offsets included,
            which every step corrects (per step, correcting only).
        idm_params: the IDM parameters in force, (B,) each (per event only: chosen once by ``begin``).
        knob_h, knob_c: (B, knob_branch) the knob branch's cell state.
        psi: (B,) the raw psi the network reads (:meth:`~editfollower.models.base.CarFollowingModel.request_input`;
            per step, ``Edit_`` only: a per-event step reads no psi).
    """

    h: Tensor | None
    c: Tensor | None
    idm_raw: Tensor | None
    idm_params: IDMParams | None
    knob_h: Tensor | None
    knob_c: Tensor | None
    psi: Tensor | None


class LSTMIDMFollower(CarFollowingModel):
    """LSTM encoder -> IDM parameters -> IDM in closed loop."""

    def __init__(self, config: ModelConfig, normalization: Normalization) -> None:
        super().__init__(config, normalization)
        hidden = config.hidden
        n_network = self.n_network_inputs  # without psi beside a knob branch (built last)
        reads_psi = n_network > N_STATE_FEATURES
        self.encoder = history_lstm(config, n_network)  # (B, H, n) -> (B, hidden) x 2
        self.decoder = nn.LSTMCell(n_network, hidden) if config.idm_per_step else None
        # [h, z] -> features (B, hidden): the trunk sees psi directly as well as through the encoder
        self.trunk = nn.Sequential(nn.Linear(hidden + int(reads_psi), hidden), nn.Tanh())
        self.param_head = nn.Linear(hidden, N_IDM)  # features -> raw IDM parameters (B, 6)
        # Edit_: raw parameters move linearly with the standardized request, with an event-dependent slope,
        # so the knob acts on the driver the history shows rather than having to be rediscovered per event
        self.slope_head = nn.Linear(hidden, N_IDM) if reads_psi else None
        # per step: the cell's state -> a correction (B, 6) of the event's raw parameters, and for Edit_ its slope
        # in the request, so that the knob can act on each step's parameters too
        correcting = config.idm_per_step and config.idm_step_correction
        self.step_head = nn.Linear(hidden, N_IDM) if correcting else None
        self.step_slope_head = nn.Linear(hidden, N_IDM) if correcting and reads_psi else None
        # the knob branch: it reads the decoder cell's state, and the network beside it is the baseline's
        self.knob = KnobBranch(self.n_inputs, config.knob_branch, N_IDM, hidden) if config.knob_branch else None
        with torch.no_grad():  # start at the typical IDM: the network learns deviations from it
            self.param_head.weight.mul_(0.1)
            self.param_head.bias.copy_(IDMParams.raw_from_values(IDM_DEFAULTS))
            for head in (self.step_head, self.step_slope_head):  # no correction yet: the per-event model
                if head is not None:
                    head.weight.zero_()
                    head.bias.zero_()

    def parameter_groups(self, lr: float) -> list[dict[str, Any]]:
        """Two groups: the IDM parameter heads at ``IDM_LR_MULTIPLIER`` x ``lr``, the rest at ``lr``."""
        head = list(self.param_head.parameters())
        if self.slope_head is not None:
            head += list(self.slope_head.parameters())
        head_ids = {id(p) for p in head}
        rest = [p for p in self.parameters() if id(p) not in head_ids]
        return [{"params": rest, "lr": lr}, {"params": head, "lr": lr * IDM_LR_MULTIPLIER}]

    def raw_params(self, h: Tensor, psi: Tensor | None) -> Tensor:
        """Unsquashed IDM parameters (B, 6), ordered as IDM_BOUNDS, from the state h (B, hidden) and raw psi (B,)
        (the event's parameters before a knob branch's offsets)."""
        if self.slope_head is None:
            return self.param_head(self.trunk(h))
        z = self.standardize_psi(psi).unsqueeze(-1)  # (B, 1)
        features = self.trunk(torch.cat([h, z], dim=-1))
        return self.param_head(features) + z * self.slope_head(features)

    def step_raw_params(self, h: Tensor, psi: Tensor | None, event_raw: Tensor) -> Tensor:
        """A step's unsquashed IDM parameters (B, 6) from the cell's state h (B, hidden), the raw psi the network
        reads (B,) and the event's raw parameters (B, 6): corrected, or re-estimated from h by the event's heads
        (``idm_step_correction=False``, checkpoints older than the correction)."""
        if self.step_head is None:
            return self.raw_params(h, psi)
        raw = event_raw + self.step_head(h)
        if self.step_slope_head is None:
            return raw
        return raw + self.standardize_psi(psi).unsqueeze(-1) * self.step_slope_head(h)

    def begin(self, history: Tensor, psi: Tensor | None) -> LSTMIDMState:
        """history (B, H, 4) raw, psi (B,) raw -> the state before the first step (:class:`LSTMIDMState`); with a
        knob branch the event's parameters include the branch's offsets."""
        psi = self.request_input(history, psi)
        h, c = encode(self.encoder, self.network_inputs(history, psi))
        event_raw = self.raw_params(h, psi)
        knob_h = knob_c = None
        if self.knob is not None:
            (knob_h, knob_c), offsets = self.knob_begin(history, psi)
            event_raw = event_raw + offsets
        if self.decoder is None:  # per event: the parameters are chosen, the rest is not needed
            return LSTMIDMState(None, None, None, IDMParams.from_raw(event_raw), None, None, None)
        idm_raw = event_raw if self.step_head is not None else None  # re-estimating from h alone: not read
        return LSTMIDMState(h, c, idm_raw, None, knob_h, knob_c, psi)

    def step(self, state: LSTMIDMState, observation: Tensor) -> tuple[Tensor, LSTMIDMState]:
        """observation (B, 4) raw -> IDM acceleration (B,) [m/s^2] and the next state."""
        params = state.idm_params
        if self.decoder is not None:  # per step: the cell corrects the event's parameters
            psi = state.psi
            h, c = self.decoder(self.network_inputs(observation, psi), (state.h, state.c))
            raw = self.step_raw_params(h, psi, state.idm_raw)
            knob_h, knob_c = state.knob_h, state.knob_c
            if self.knob is not None:  # the branch reads the cell's new state and offsets the step's parameters
                offsets, (knob_h, knob_c) = self.knob_step((knob_h, knob_c), observation, psi, h)
                raw = raw + offsets
            params = IDMParams.from_raw(raw)
            state = state._replace(h=h, c=c, knob_h=knob_h, knob_c=knob_c)
        gap, v_leader, v_follower = (observation[:, f] for f in (Feature.GAP, Feature.V_LEADER, Feature.V_FOLLOWER))
        return idm_acceleration(gap, v_follower, v_leader, params, self.config.coolness), state

    def idm_parameters(self, history: Tensor, psi: Tensor | None) -> IDMParams:
        """The per-event IDM parameters the model picks for ``history`` (B, H, 4) and ``psi`` (B,) (for a per-step
        model, those its steps correct)."""
        state = self.begin(history, psi)
        if state.idm_params is not None:
            return state.idm_params
        if state.idm_raw is not None:
            return IDMParams.from_raw(state.idm_raw)
        return IDMParams.from_raw(self.raw_params(state.h, state.psi))  # a re-estimating model's event heads


# the model's fast paths (editfollower.core.fastpath): the dependency points from the model to its accelerator
fastpath.register(LSTMIDMFollower, inference=lstm_idm_inference, rollout=lstm_idm_rollout)
