"""``lstm``: an LSTM encoder over the history; an LSTM cell steps through the horizon in closed loop.

The whole model is :meth:`LSTMFollower.begin` (encode) and :meth:`LSTMFollower.step` (one decoder step and the
head); an optional fast path (:mod:`editfollower.fastpath`) must give the numbers of these two.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from editfollower.models.base import CarFollowingModel, ModelConfig, bounded_acceleration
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
    """LSTM car-following model; the ``Edit_`` variant takes psi as a fifth input at every step.

    The head sees the decoder state and the current standardized input (so gap and relative speed act on the
    command directly, not only through the recurrent state) and returns a bounded acceleration.
    """

    def __init__(self, config: ModelConfig, normalization: Normalization) -> None:
        super().__init__(config, normalization)
        hidden = config.hidden
        self.encoder = history_lstm(config, self.n_inputs)  # (B, H, n) -> (B, hidden) x 2
        self.decoder = nn.LSTMCell(self.n_inputs, hidden)  # (B, n), state (B, hidden) x 2
        # [h, x] (B, hidden + n) -> raw command (B, 1)
        self.head = nn.Sequential(nn.Linear(hidden + self.n_inputs, hidden), nn.Tanh(), nn.Linear(hidden, 1))

    def begin(self, history: Tensor, psi: Tensor | None) -> Any:
        """history (B, H, 4) raw, psi (B,) raw -> (h (B, hidden), c (B, hidden), the psi the network reads
        (:meth:`request_input`))."""
        psi = self.request_input(history, psi)
        h, c = encode(self.encoder, self.inputs(history, psi))
        return h, c, psi

    def step(self, state: Any, observation: Tensor) -> tuple[Tensor, Any]:
        """observation (B, 4) raw -> acceleration (B,) [m/s^2] and the next state."""
        h, c, psi = state
        x = self.inputs(observation, psi)  # (B, n_inputs)
        h, c = self.decoder(x, (h, c))
        command = bounded_acceleration(self.head(torch.cat([h, x], dim=-1)).squeeze(-1))
        return command, (h, c, psi)
