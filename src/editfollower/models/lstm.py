"""``lstm``: an LSTM encoder over the history; an LSTM cell steps through the horizon in closed loop.

The whole model is :meth:`LSTMFollower.begin` (encode) and :meth:`LSTMFollower.step` (one decoder step and the
head); an optional fast path (:mod:`editfollower.core.fastpath`) must give the numbers of these two.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from editfollower.core import fastpath
from editfollower.data.windows import Normalization
from editfollower.models.base import CarFollowingModel, ModelConfig, bounded_acceleration
from editfollower.models.fastpath.lstm import lstm_inference
from editfollower.models.knob_branch import KnobBranch


class LSTMState(NamedTuple):
    """The recurrent state of :class:`LSTMFollower` between two steps (the ONNX export's state, by field order).

    Attributes:
        h, c: (B, hidden) the decoder cell's state.
        knob_h, knob_c: (B, knob_branch) the knob branch's cell state; None without a branch.
        knob_event: (B, 1) the event's offset of the raw command from the knob branch; None without a branch.
        psi: (B,) the raw psi the network reads (:meth:`~editfollower.models.base.CarFollowingModel.request_input`);
            None for a baseline.
    """

    h: Tensor
    c: Tensor
    knob_h: Tensor | None
    knob_c: Tensor | None
    knob_event: Tensor | None
    psi: Tensor | None


def history_lstm(config: ModelConfig, n_inputs: int) -> nn.LSTM:
    """The encoder LSTM over the history (B, H, n_inputs) that ``lstm`` and ``lstm_idm`` share."""
    return nn.LSTM(
        n_inputs,
        config.hidden,
        num_layers=config.layers,
        batch_first=True,
        dropout=config.dropout if config.layers > 1 else 0.0,
    )


def encode(lstm: nn.LSTM, x: Tensor) -> tuple[Tensor, Tensor]:
    """Final hidden and cell state ((B, D), (B, D)) of the last layer of ``lstm`` over ``x`` (B, T, n), from zero."""
    _, (h, c) = lstm(x)  # (layers, B, D) each
    return h[-1], c[-1]


class LSTMFollower(CarFollowingModel):
    """LSTM car-following model; the ``Edit_`` variant takes psi as a fifth input at every step, or through a knob
    branch (:mod:`editfollower.models.knob_branch`) beside the baseline's network.

    The head sees the decoder state and the current standardized input (so gap and relative speed act on the
    command directly, not only through the recurrent state) and returns a bounded acceleration.
    """

    def __init__(self, config: ModelConfig, normalization: Normalization) -> None:
        super().__init__(config, normalization)
        hidden = config.hidden
        n = self.n_network_inputs  # without psi beside a knob branch
        self.encoder = history_lstm(config, n)  # (B, H, n) -> (B, hidden) x 2
        self.decoder = nn.LSTMCell(n, hidden)  # (B, n), state (B, hidden) x 2
        # [h, x] (B, hidden + n) -> raw command (B, 1)
        self.head = nn.Sequential(nn.Linear(hidden + n, hidden), nn.Tanh(), nn.Linear(hidden, 1))
        # the knob branch: it reads the decoder cell's state and offsets the raw command
        self.knob = KnobBranch(self.n_inputs, config.knob_branch, 1, hidden) if config.knob_branch else None

    def begin(self, history: Tensor, psi: Tensor | None) -> LSTMState:
        """history (B, H, 4) raw, psi (B,) raw -> the state before the first step (:class:`LSTMState`)."""
        psi = self.request_input(history, psi)
        h, c = encode(self.encoder, self.network_inputs(history, psi))
        if self.knob is None:
            return LSTMState(h, c, None, None, None, psi)
        (knob_h, knob_c), knob_event = self.knob_begin(history, psi)
        return LSTMState(h, c, knob_h, knob_c, knob_event, psi)

    def step(self, state: LSTMState, observation: Tensor) -> tuple[Tensor, LSTMState]:
        """observation (B, 4) raw -> acceleration (B,) [m/s^2] and the next state."""
        x = self.network_inputs(observation, state.psi)  # (B, n)
        h, c = self.decoder(x, (state.h, state.c))
        raw = self.head(torch.cat([h, x], dim=-1))  # (B, 1)
        if self.knob is None:
            return bounded_acceleration(raw.squeeze(-1)), state._replace(h=h, c=c)
        # the branch reads the cell's new state and offsets the command
        offset, (knob_h, knob_c) = self.knob_step((state.knob_h, state.knob_c), observation, state.psi, h)
        raw = raw + state.knob_event + offset
        return bounded_acceleration(raw.squeeze(-1)), state._replace(h=h, c=c, knob_h=knob_h, knob_c=knob_c)


# the model's fast paths (editfollower.core.fastpath): the dependency points from the model to its accelerator
fastpath.register(LSTMFollower, inference=lstm_inference)
