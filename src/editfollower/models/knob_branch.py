"""The knob branch: a small recurrent network beside a baseline's network that moves its outputs by the request.

An ``Edit_`` model with a knob branch (``ModelConfig.knob_branch`` > 0) is its baseline's network, which reads no
psi, plus this branch. The branch reads the standardized state, the request's departure ``z`` from the style the
history shows (the model reads its request relative) and, per step, the baseline network's hidden state; it
returns offsets of the baseline's outputs times ``z``. Asked for the driver's own style (``z = 0``, to the float32
rounding of the request's log/exp round trip) the offsets vanish, so the model drives as the network beside the
branch whatever the branch learned. Warm-started and trained knob-only, that network's weights stay as the
baseline's were trained and the branch alone learns: the knob costs nothing at factor 1 by construction. Unlike
the psi input columns of the plain ``Edit_`` form, the branch has a state of its own to shape a horizon's
acceleration variation with (docs/results.md, "The knob branch"); where the network learns beside it (a warm start
without knob-only), factor 1 is the fine-tuned network's.

The output heads start at zero (no offset yet) and the cells at PyTorch's random initialization: a zero cell would
keep a zero state, through which no gradient reaches the heads.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

#: The attribute name of a model's knob branch; a warm start keeps the initialization of the tensors under it.
KNOB_BRANCH = "knob"


class KnobBranch(nn.Module):
    """An LSTM over the history and an LSTM cell along the horizon -> offsets times the standardized request."""

    def __init__(self, n_inputs: int, hidden: int, n_outputs: int, n_context: int) -> None:
        """n_inputs: standardized state features plus the request z; hidden: the branch's width; n_outputs: the
        offsets per event and per step; n_context: the baseline network's hidden state the cell reads per step."""
        super().__init__()
        self.encoder = nn.LSTM(n_inputs, hidden, batch_first=True)  # (B, H, n) -> (B, hidden) x 2
        self.cell = nn.LSTMCell(n_inputs + n_context, hidden)  # [x, context] (B, n + context) -> (B, hidden) x 2
        self.event_head = nn.Linear(hidden, n_outputs)  # the encoder's state -> the event's offsets
        self.step_head = nn.Linear(hidden, n_outputs)  # the cell's state -> the step's offsets
        with torch.no_grad():
            for head in (self.event_head, self.step_head):
                head.weight.zero_()
                head.bias.zero_()

    def begin(self, history: Tensor, z: Tensor) -> tuple[tuple[Tensor, Tensor], Tensor]:
        """history (B, H, n_inputs) standardized, z (B,) -> the cell's state ((B, hidden) x 2) and the event's
        offsets (B, n_outputs), ``z * event_head``."""
        _, (h, c) = self.encoder(history)  # (1, B, hidden) each
        return (h[-1], c[-1]), z.unsqueeze(-1) * self.event_head(h[-1])

    def step(
        self, state: tuple[Tensor, Tensor], x: Tensor, context: Tensor, z: Tensor
    ) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """x (B, n_inputs) standardized, context (B, n_context), z (B,) -> the step's offsets (B, n_outputs),
        ``z * step_head``, and the cell's next state."""
        h, c = self.cell(torch.cat([x, context], dim=-1), state)
        return z.unsqueeze(-1) * self.step_head(h), (h, c)
