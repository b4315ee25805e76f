"""Inference fast path of ``lstm``: the decoder step as a forward-only cell in a transposed layout (the encoder
is the model's own ``begin``); :class:`InferenceCell` also serves ``lstm_idm``'s
(:mod:`editfollower.models.fastpath.lstm_idm`). :mod:`editfollower.models.lstm` registers it.

Controllers and evaluation step vehicles one step at a time without gradients, where a step of the plain
modules is many small calls (``nn.LSTMCell``, the head or the IDM-parameter heads, the concatenations, the
standardization) and per-vehicle copies of the biases. :class:`InferenceCell` keeps the state in one (K, B) buffer
whose rows are ``[h (D), x (n inputs), 1]``: every product with it takes its bias from the ones row, the gate
blocks are contiguous rows, and the new h is written straight into the buffer, where the next step's gates and
the model's head read it. The numbers are those of the models' own ``step`` to float rounding
(tests/test_physics_speed_equivalence.py).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from editfollower.core.physics import ACCEL_LIMIT
from editfollower.core.types import N_STATE_FEATURES

if TYPE_CHECKING:  # the model module registers this fast path: it imports this module, not the other way round
    from editfollower.models.lstm import LSTMFollower


class InferenceCell:
    """An LSTM cell for inference only (no autograd), state in one (K, B) buffer ``S`` (see the module).

    Attributes:
        S: (D + n + 1, B) rows ``[h, x, 1]``. d: hidden size D. n: inputs n.
    """

    def __init__(
        self, weights: tuple[Tensor, Tensor, Tensor, Tensor], h0: Tensor, c0: Tensor, z: Tensor | None = None
    ) -> None:
        """``weights``: (w_ih (4D, n), w_hh (4D, D), b_ih, b_hh (4D,)) of an ``nn.LSTMCell``; h0, c0: (B, D) start
        state; z: (B,) standardized psi, fixed for every :meth:`step` (None: baseline)."""
        w_ih, w_hh, b_ih, b_hh = weights
        d, b = h0.shape[1], h0.shape[0]
        self.d, self.n = d, w_ih.shape[1]
        with torch.no_grad():
            self.S = h0.new_empty(d + self.n + 1, b)
            self.S[:d] = h0.t()
            if z is not None:
                self.S[d + N_STATE_FEATURES] = z
            self.S[-1] = 1.0
            self.w_gates = self.stack(w_hh, w_ih, b_ih + b_hh)  # (4D, K)
            self.c = c0.t().contiguous()  # (D, B)
            self.gates = h0.new_empty(4 * d, b)
            self.tanh_c = h0.new_empty(d, b)

    def stack(self, w_h: Tensor, w_x: Tensor | None, bias: Tensor) -> Tensor:
        """(M, K) weights in ``S``'s row order from an (M, D) h-part, an (M, n) input part (None: zero) and an
        (M,) bias: ``stack(...) @ S`` is then the layer's (M, B) pre-activation."""
        w_x = w_h.new_zeros(w_h.shape[0], self.n) if w_x is None else w_x
        return torch.cat([w_h.detach(), w_x.detach(), bias.detach().unsqueeze(1)], dim=1).contiguous()

    def step(self, observation: Tensor, mean: Tensor, std: Tensor) -> Tensor:
        """Advance on a (B, 4) raw observation standardized with the (4,) ``mean`` and ``std`` (psi stays as
        given at construction); returns ``S`` with the new h."""
        x = self.S[self.d : self.d + N_STATE_FEATURES]
        torch.sub(observation.t(), mean.unsqueeze(1), out=x).div_(std.unsqueeze(1))
        return self.advance()

    def advance(self) -> Tensor:
        """One cell step on the inputs already in ``S``; returns ``S`` with the new h."""
        d, s = self.d, self.S
        gates = torch.mm(self.w_gates, s, out=self.gates)  # (4D, B) rows [i, f, g, o]
        gates[: 2 * d].sigmoid_()
        gates[2 * d : 3 * d].tanh_()
        gates[3 * d :].sigmoid_()
        self.c.mul_(gates[d : 2 * d]).addcmul_(gates[:d], gates[2 * d : 3 * d])
        torch.mul(gates[3 * d :], torch.tanh(self.c, out=self.tanh_c), out=s[:d])
        return s

    def state(self) -> tuple[Tensor, Tensor]:
        """(h, c), each (B, D)."""
        return self.S[: self.d].t().contiguous(), self.c.t().contiguous()


def cell_weights(cell: nn.LSTMCell) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(w_ih, w_hh, b_ih, b_hh) of an ``nn.LSTMCell``, as :class:`InferenceCell` takes them."""
    return cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh


def _psi_input(model: LSTMFollower, psi: Tensor | None) -> Tensor | None:
    """Standardized psi (B,) of an Edit_ model, or None."""
    return model.standardize_psi(psi) if model.config.conditioned else None


class LSTMInference:
    """:meth:`LSTMFollower.begin` / ``step`` as an :class:`~editfollower.core.fastpath.InferenceStep`."""

    def __init__(self, model: LSTMFollower, history: Tensor, psi: Tensor | None) -> None:
        """history (B, H, 4) raw, psi (B,) raw (None: baseline)."""
        state = model.begin(history, psi)  # the model's own encoder, and the psi its network reads
        h = state.h
        first, last = model.head[0], model.head[2]
        self.cell = InferenceCell(cell_weights(model.decoder), h, state.c, _psi_input(model, state.psi))
        self.mean, self.std = model.state_mean, model.state_std
        d = h.shape[1]
        self.w_first = self.cell.stack(first.weight[:, :d], first.weight[:, d:], first.bias)  # head columns [h, x]
        self.w2, self.b2 = last.weight.detach(), last.bias.detach().unsqueeze(1)  # (1, D), (1, 1)
        self.features = h.new_empty(d, h.shape[0])

    def forward(self, k: int, observation: Tensor) -> Tensor:
        """observation (B, 4) raw -> (B,) command [m/s^2] (``k`` is not needed)."""
        s = self.cell.step(observation, self.mean, self.std)
        a = torch.mm(self.w_first, s, out=self.features).tanh_()  # (D, B) from the new h and this step's x
        t = torch.addmm(self.b2, self.w2, a).div_(ACCEL_LIMIT).tanh_()  # bounded_acceleration
        return t.mul_(ACCEL_LIMIT).squeeze(0)


def lstm_inference(model: LSTMFollower, history: Tensor, psi: Tensor | None, horizon: int) -> LSTMInference | None:
    """The registered inference fast path of ``lstm`` (any horizon); None (the plain step) with a knob branch."""
    if model.knob is not None:
        return None
    with torch.no_grad():
        return LSTMInference(model, history, psi)
