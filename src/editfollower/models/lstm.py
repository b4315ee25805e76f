"""``lstm``: an LSTM encoder over the history; an LSTM cell steps through the horizon in closed loop.

The whole model is :meth:`LSTMFollower.begin` (encode) and :meth:`LSTMFollower.step` (one decoder step and the
head); an optional fast path (:mod:`editfollower.fastpath`) must give the numbers of these two.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from editfollower.models.base import CarFollowingModel, ModelConfig, bounded_acceleration
from editfollower.models.knob_branch import KnobBranch
from editfollower.windows import Normalization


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

    def begin(self, history: Tensor, psi: Tensor | None) -> Any:
        """history (B, H, 4) raw, psi (B,) raw -> (h (B, hidden), c (B, hidden), the psi the network reads
        (:meth:`request_input`)), and with a knob branch its cell's state ((B, knob_branch) x 2) and the
        event's offset of the raw command (B, 1)."""
        psi = self.request_input(history, psi)
        h, c = encode(self.encoder, self.network_inputs(history, psi))
        if self.knob is None:
            return h, c, psi
        return h, c, psi, *self.knob_begin(history, psi)

    def step(self, state: Any, observation: Tensor) -> tuple[Tensor, Any]:
        """observation (B, 4) raw -> acceleration (B,) [m/s^2] and the next state."""
        h, c, psi, *knob = state
        x = self.network_inputs(observation, psi)  # (B, n)
        h, c = self.decoder(x, (h, c))
        raw = self.head(torch.cat([h, x], dim=-1))  # (B, 1)
        if self.knob is not None:  # the branch reads the cell's new state and offsets the command
            branch, event_offset = knob
            offset, branch = self.knob_step(branch, observation, psi, h)
            raw, knob = raw + event_offset + offset, [branch, event_offset]
        return bounded_acceleration(raw.squeeze(-1)), (h, c, psi, *knob)
