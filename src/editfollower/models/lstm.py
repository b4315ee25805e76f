"""``lstm``: an LSTM encoder over the history; an LSTM cell steps through the horizon in closed loop.

Training speed: the 40 encoder and 110 closed-loop decoder steps are each a few small ops on (B, 4 x hidden)
tensors, recorded one by one by autograd. Two fused paths with hand-written derivatives halve the op count and
skip autograd's bookkeeping, with the same numbers as the plain modules (to float rounding;
tests/test_physics_speed_equivalence.py); what remains is bound by memory traffic and the matrix products:

- :func:`lstm_final_state`: the encoder as one autograd node (forward loop without autograd, backward through
  time by hand); nn.LSTM's oneDNN backward was slower.
- :meth:`LSTMFollower.fused_begin`: the decoder cell and head as a :class:`~editfollower.physics.FusedStep`, so
  :func:`~editfollower.physics.rollout` runs the whole horizon as one autograd node.

Without gradients (evaluation, controllers) both the encoder and ``fused_begin``'s decoder run
:class:`InferenceCell`, a forward-only cell in a transposed layout with the biases inside the products (at batch
1024 a third faster per step than the training path's forward).

Per-step tensors are separate heap-sized blocks: one (F, B, .) buffer of a few tens of MB is fresh mmap'ed
memory on every call and page-faults while it is filled (measured: slower than plain autograd).

``step`` (the Policy protocol, used step by step by controllers) is unchanged.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from editfollower.models.base import CarFollowingModel, ModelConfig, bounded_acceleration
from editfollower.physics import ACCEL_LIMIT
from editfollower.types import N_STATE_FEATURES
from editfollower.windows import Normalization

#: Use the fused encoder in :func:`lstm_final_state` (tests switch it off to compare with nn.LSTM).
FUSED_ENCODER = True


def _cell_forward(gates: Tensor, c_prev: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """LSTM pointwise part: ``gates`` (B, 4D) pre-activations ``[i, f, g, o]`` become activations in place;
    returns (c, tanh(c), h), each (B, D)."""
    d = c_prev.shape[1]
    gates[:, : 2 * d].sigmoid_()
    gates[:, 2 * d : 3 * d].tanh_()
    gates[:, 3 * d :].sigmoid_()
    i, f, g, o = gates.chunk(4, dim=1)
    c = torch.addcmul(f * c_prev, i, g)
    tanh_c = torch.tanh(c)
    return c, tanh_c, o * tanh_c


def _cell_backward(
    act: Tensor, c_prev: Tensor, tanh_c: Tensor, d_h: Tensor, d_c: Tensor, out: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Adjoint of :func:`_cell_forward`: from dL/dh and dL/dc (B, D) to (dL/d pre-activations (B, 4D), written
    into ``out`` if given, dL/d c_prev (B, D))."""
    i, f, g, o = act.chunk(4, dim=1)
    d_c = d_c + d_h * o * (1.0 - tanh_c * tanh_c)
    d_gates = torch.empty_like(act) if out is None else out
    torch.mul(act, 1.0 - act, out=d_gates)  # sigmoid' = s (1 - s) for i, f, o
    d_i, d_f, d_g, d_o = d_gates.chunk(4, dim=1)
    torch.mul(g, g, out=d_g).neg_().add_(1.0)  # tanh' = 1 - tanh^2 for g
    d_i.mul_(d_c * g)
    d_f.mul_(d_c * c_prev)
    d_g.mul_(d_c * i)
    d_o.mul_(d_h * tanh_c)
    return d_gates, d_c * f


class _LSTMSequence(torch.autograd.Function):
    """Final (h, c) of a one-layer LSTM from zero state over x (B, T, n); backward through time by hand, weight
    gradients accumulated step by step."""

    @staticmethod
    def forward(ctx, x: Tensor, w_ih: Tensor, w_hh: Tensor, b_ih: Tensor, b_hh: Tensor):  # type: ignore[override]
        b, steps, _ = x.shape
        d = w_hh.shape[1]
        x_steps = x.transpose(0, 1).unbind(0)  # T x (B, n)
        bias = b_ih + b_hh
        w_ih_t, w_hh_t = w_ih.t(), w_hh.t()
        h, c = x.new_zeros(b, d), x.new_zeros(b, d)
        hs, cs, acts, tanhs = [], [], [], []
        for t in range(steps):
            gates = torch.addmm(bias, x_steps[t], w_ih_t)
            if t:  # h is zero at the first step
                gates.addmm_(h, w_hh_t)
            hs.append(h)
            cs.append(c)
            c, tanh_c, h = _cell_forward(gates, c)
            acts.append(gates)
            tanhs.append(tanh_c)
        ctx.saved = (x_steps, hs, cs, acts, tanhs)
        ctx.save_for_backward(w_ih, w_hh)
        return h, c

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, d_h: Tensor, d_c: Tensor):  # type: ignore[override]
        w_ih, w_hh = ctx.saved_tensors
        x_steps, hs, cs, acts, tanhs = ctx.saved
        del ctx.saved
        d_w_ih, d_w_hh = torch.zeros_like(w_ih), torch.zeros_like(w_hh)
        d_bias = torch.zeros_like(w_ih[:, 0])
        d_xs = []
        for t in range(len(acts) - 1, -1, -1):
            d_gates, d_c = _cell_backward(acts[t], cs[t], tanhs[t], d_h, d_c)
            d_w_ih.addmm_(d_gates.t(), x_steps[t])
            d_w_hh.addmm_(d_gates.t(), hs[t])
            d_bias += d_gates.sum(0)
            if ctx.needs_input_grad[0]:
                d_xs.append(d_gates @ w_ih)
            d_h = d_gates @ w_hh
        d_x = torch.stack(d_xs[::-1], dim=1) if d_xs else None
        return d_x, d_w_ih, d_w_hh, d_bias, d_bias


def lstm_final_state(lstm: nn.LSTM, x: Tensor) -> tuple[Tensor, Tensor]:
    """Final hidden and cell state ((B, D), (B, D)) of the last layer of ``lstm`` over ``x`` (B, T, n), from zero.

    A one-layer, unidirectional, batch-first LSTM with biases runs the fused path; anything else runs nn.LSTM.
    """
    simple = lstm.num_layers == 1 and not lstm.bidirectional and lstm.proj_size == 0 and lstm.bias
    if FUSED_ENCODER and simple and lstm.batch_first and x.dim() == 3:
        weights = (lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0)
        if not torch.is_grad_enabled():  # inference: nothing kept for a backward
            zeros = x.new_zeros(x.shape[0], lstm.hidden_size)
            cell = InferenceCell(weights, zeros, zeros)
            for x_t in x.unbind(1):
                cell.step_inputs(x_t)
            return cell.state()
        return _LSTMSequence.apply(x, lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0)
    _, (h, c) = lstm(x)  # (layers, B, D)
    return h[-1], c[-1]


class _FusedDecoder:
    """The decoder cell and head of :class:`LSTMFollower` as a :class:`~editfollower.physics.FusedStep`.

    The arithmetic of :meth:`LSTMFollower.step`, regrouped so that a step has no concatenation: the input x
    enters the gates and the head through one product with the stacked input weights (psi's column, constant
    over the horizon, is folded into a per-rollout bias), the state h through W_hh and the head's h-columns.
    What the backward needs is kept per step; weight gradients accumulate step by step.
    """

    def __init__(self, model: LSTMFollower, h0: Tensor, c0: Tensor, z: Tensor | None) -> None:
        cell, first, last = model.decoder, model.head[0], model.head[2]
        self.inputs = (
            h0,
            c0,
            cell.weight_ih,
            cell.weight_hh,
            cell.bias_ih,
            cell.bias_hh,
            first.weight,
            first.bias,
            last.weight,
            last.bias,
        )
        self.mean, self.std = model.state_mean, model.state_std
        d = h0.shape[1]
        self.d = d
        self.need_grad = torch.is_grad_enabled() and any(t.requires_grad for t in self.inputs)
        with torch.no_grad():
            # rows: the 4D gates, then the D head units; columns: the n inputs
            self.w_in = torch.cat([cell.weight_ih, first.weight[:, d:]], dim=0)  # (4D + D, n)
            bias = torch.cat([cell.bias_ih + cell.bias_hh, first.bias])  # (4D + D,)
            w_state = self.w_in[:, :N_STATE_FEATURES]
            self.w_state_t = w_state.t()  # (4, 5D)
            self.z = None if z is None else z.unsqueeze(1)  # (B, 1) standardized psi
            # per-rollout bias: psi's column times psi, or the plain bias
            self.bias = bias if z is None else torch.addr(bias.expand(len(z), -1), z, self.w_in[:, N_STATE_FEATURES])
            self.w_hh, self.w_head_h = cell.weight_hh.detach(), first.weight[:, :d].detach()  # (4D, D), (D, D)
            self.w2, self.b2 = last.weight.detach(), last.bias.detach()
            self.h, self.c = h0.detach(), c0.detach()
        self.saved: list[tuple[Tensor, ...]] = []
        self.grads: list[Tensor] | None = None

    def forward(self, k: int, observation: Tensor) -> Tensor:
        d = self.d
        x = (observation - self.mean) / self.std  # (B, 4)
        projected = torch.addmm(self.bias, x, self.w_state_t)  # (B, 5D): gate and head parts of x
        gates = torch.addmm(projected[:, : 4 * d], self.h, self.w_hh.t())
        h_prev, c_prev = self.h, self.c
        self.c, tanh_c, self.h = _cell_forward(gates, c_prev)
        a = torch.addmm(projected[:, 4 * d :], self.h, self.w_head_h.t()).tanh_()
        t = torch.addmv(self.b2, a, self.w2[0]).div_(ACCEL_LIMIT).tanh_()
        if self.need_grad:
            self.saved.append((x, h_prev, gates, c_prev, tanh_c, self.h, a, t))
        return ACCEL_LIMIT * t

    def backward(self, k: int, d_command: Tensor) -> Tensor:
        d = self.d
        if self.grads is None:  # the last step comes first: adjoints and gradient accumulators
            self.lam_h, self.lam_c = torch.zeros_like(self.h), torch.zeros_like(self.c)
            self.grads = [torch.zeros_like(w) for w in (self.w_in, self.w_hh, self.w_head_h, self.w_in[:, 0])]
            self.grads += [torch.zeros_like(self.w2), torch.zeros_like(self.b2)]
        x, h_prev, act, c_prev, tanh_c, h, a, t = self.saved.pop()
        d_w_in, d_w_hh, d_w_head_h, d_bias, d_w2, d_b2 = self.grads
        d_raw = d_command * (1.0 - t * t)  # ACCEL_LIMIT tanh(raw / ACCEL_LIMIT)
        d_w2[0].addmv_(a.t(), d_raw)
        d_b2 += d_raw.sum()
        d_in = a.new_empty(a.shape[0], 5 * d)  # d pre-activations [gates | head]
        d_u = d_in[:, 4 * d :]
        torch.mul(d_raw.unsqueeze(1) * self.w2, 1.0 - a * a, out=d_u)
        d_h = torch.addmm(self.lam_h, d_u, self.w_head_h)
        d_gates, self.lam_c = _cell_backward(act, c_prev, tanh_c, d_h, self.lam_c, out=d_in[:, : 4 * d])
        d_w_head_h.addmm_(d_u.t(), h)
        d_w_hh.addmm_(d_gates.t(), h_prev)
        d_w_in[:, :N_STATE_FEATURES].addmm_(d_in.t(), x)
        if self.z is not None:
            d_w_in[:, N_STATE_FEATURES].addmv_(d_in.t(), self.z[:, 0])
        d_bias += d_in.sum(0)
        self.lam_h = d_gates @ self.w_hh
        return (d_in @ self.w_in[:, :N_STATE_FEATURES]) / self.std

    def gradients(self) -> tuple[Tensor | None, ...]:
        d_w_in, d_w_hh, d_w_head_h, d_bias, d_w2, d_b2 = self.grads
        g = 4 * self.d
        d_w1 = torch.cat([d_w_head_h, d_w_in[g:]], dim=1)  # head weight columns: [h, x]
        # bias_ih and bias_hh get equal gradients, but in separate memory: clip_grad_norm_ scales each in place
        d_b = d_bias[:g]
        return (self.lam_h, self.lam_c, d_w_in[:g], d_w_hh, d_b, d_b.clone(), d_w1, d_bias[g:], d_w2, d_b2)


class InferenceCell:
    """An LSTM cell for inference only (no autograd, no backward), in a transposed layout.

    Controllers and evaluation step many vehicles at once; at batch 1024 the cell's elementwise passes and a
    per-vehicle bias copy cost as much as its matrix products. Here the state lives in one (K, B) buffer ``S``
    whose rows are ``[h (D), x (n inputs: the standardized state, then psi for Edit_), 1]``: each product with
    ``S`` takes its bias from the ones row, the gate blocks are contiguous rows, and the new h is written straight
    into ``S`` (where the next step's gates and a model's head read it). The numbers are those of
    ``nn.LSTMCell`` to float rounding.

    Attributes:
        S: (K, B) stacked state. d: hidden size D. n: inputs n.
    """

    def __init__(
        self, weights: tuple[Tensor, Tensor, Tensor, Tensor], h0: Tensor, c0: Tensor, z: Tensor | None = None
    ) -> None:
        """``weights``: (w_ih (4D, n), w_hh (4D, D), b_ih, b_hh (4D,)) of an ``nn.LSTMCell`` or an ``nn.LSTM``
        layer; h0, c0: (B, D) start state; z: (B,) standardized psi, fixed for :meth:`step` (None: baseline, or
        inputs given whole to :meth:`step_inputs`)."""
        w_ih, w_hh, b_ih, b_hh = weights
        d, b = h0.shape[1], h0.shape[0]
        self.d, self.n = d, w_ih.shape[1]
        with torch.no_grad():
            self.S = h0.new_empty(d + self.n + 1, b)
            self.S[:d] = h0.t()
            if z is not None:
                self.S[d + N_STATE_FEATURES] = z
            self.S[-1] = 1.0
            self.w_gates = self.stack(w_hh, w_ih, b_ih + b_hh)
            self.c = c0.t().contiguous()  # (D, B)
            self.gates = h0.new_empty(4 * d, b)
            self.tanh_c = h0.new_empty(d, b)

    def stack(self, w_h: Tensor, w_x: Tensor | None, bias: Tensor) -> Tensor:
        """(M, K) weights in ``S``'s row order, from an (M, D) h-part, an (M, n) input part (None: zero) and an
        (M,) bias: ``stack(...) @ S`` is then the layer's (M, B) pre-activation."""
        w_x = w_h.new_zeros(w_h.shape[0], self.n) if w_x is None else w_x
        return torch.cat([w_h.detach(), w_x.detach(), bias.detach().unsqueeze(1)], dim=1).contiguous()

    def step(self, observation: Tensor, mean: Tensor, std: Tensor) -> Tensor:
        """Advance on a (B, 4) raw observation, standardized with the (4,) ``mean`` and ``std`` (psi stays as
        given at construction); returns ``S`` with the new h."""
        d = self.d
        x = self.S[d : d + N_STATE_FEATURES]
        torch.sub(observation.t(), mean.unsqueeze(1), out=x).div_(std.unsqueeze(1))
        return self._advance()

    def step_inputs(self, x: Tensor) -> Tensor:
        """Advance on (B, n) model inputs, as ``nn.LSTMCell`` takes them; returns ``S`` with the new h."""
        self.S[self.d : self.d + self.n] = x.t()
        return self._advance()

    def _advance(self) -> Tensor:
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


class _InferenceDecoder:
    """The decoder cell and head of :class:`LSTMFollower` for inference (a forward-only
    :class:`~editfollower.physics.FusedStep`, see :class:`InferenceCell`)."""

    need_grad = False
    inputs: tuple[Tensor, ...] = ()

    def __init__(self, model: LSTMFollower, h0: Tensor, c0: Tensor, z: Tensor | None) -> None:
        first, last = model.head[0], model.head[2]
        self.cell = InferenceCell(cell_weights(model.decoder), h0, c0, z)
        self.mean, self.std = model.state_mean, model.state_std
        d = h0.shape[1]
        with torch.no_grad():  # the head's columns [h, x]
            self.w_first = self.cell.stack(first.weight[:, :d], first.weight[:, d:], first.bias)
            self.w2, self.b2 = last.weight.detach(), last.bias.detach().unsqueeze(1)  # (1, D), (1, 1)
        self.features = h0.new_empty(d, h0.shape[0])

    def forward(self, k: int, observation: Tensor) -> Tensor:
        s = self.cell.step(observation, self.mean, self.std)
        a = torch.mm(self.w_first, s, out=self.features).tanh_()  # the new h and this step's x
        t = torch.addmm(self.b2, self.w2, a).div_(ACCEL_LIMIT).tanh_()
        return t.mul_(ACCEL_LIMIT).squeeze(0)

    def backward(self, k: int, d_command: Tensor) -> Tensor:
        raise RuntimeError("lstm.py: an inference step has no backward; begin it with gradients enabled")

    def gradients(self) -> tuple[Tensor | None, ...]:
        raise RuntimeError("lstm.py: an inference step has no backward; begin it with gradients enabled")


def history_lstm(config: ModelConfig, n_inputs: int) -> nn.LSTM:
    """The encoder LSTM over the history (B, H, n_inputs) that ``lstm`` and ``lstm_idm`` share."""
    return nn.LSTM(
        n_inputs,
        config.hidden,
        num_layers=config.layers,
        batch_first=True,
        dropout=config.dropout if config.layers > 1 else 0.0,
    )


class LSTMFollower(CarFollowingModel):
    """LSTM car-following model; the ``Edit_`` variant takes psi as a fifth input at every step.

    The head sees the decoder state and the current standardized input (so gap and relative speed act on the
    command directly, not only through the recurrent state) and returns a bounded acceleration.
    """

    def __init__(self, config: ModelConfig, normalization: Normalization) -> None:
        super().__init__(config, normalization)
        hidden = config.hidden
        self.encoder = history_lstm(config, self.n_inputs)
        self.decoder = nn.LSTMCell(self.n_inputs, hidden)
        self.head = nn.Sequential(nn.Linear(hidden + self.n_inputs, hidden), nn.Tanh(), nn.Linear(hidden, 1))

    def begin(self, history: Tensor, psi: Tensor | None) -> Any:
        """history (B, H, 4) raw, psi (B,) raw -> (h (B, hidden), c (B, hidden), psi)."""
        h, c = lstm_final_state(self.encoder, self.inputs(history, psi))
        return h, c, psi

    def step(self, state: Any, observation: Tensor) -> tuple[Tensor, Any]:
        """observation (B, 4) raw -> acceleration (B,) [m/s^2]."""
        h, c, psi = state
        x = self.inputs(observation, psi)  # (B, n_inputs)
        h, c = self.decoder(x, (h, c))
        command = bounded_acceleration(self.head(torch.cat([h, x], dim=-1)).squeeze(-1))
        return command, (h, c, psi)

    def fused_begin(self, history: Tensor, psi: Tensor | None, horizon: int) -> _FusedDecoder | _InferenceDecoder:
        """The fused path of :func:`~editfollower.physics.rollout`: encode the history (B, H, 4), then a
        :class:`~editfollower.physics.FusedStep` for ``horizon`` steps with the same numbers as :meth:`step`
        (with gradients disabled, the forward-only :class:`_InferenceDecoder`)."""
        h, c, psi = self.begin(history, psi)
        z = None
        if self.config.conditioned:
            with torch.no_grad():
                z = self.standardize_psi(psi)
        if not torch.is_grad_enabled():
            return _InferenceDecoder(self, h, c, z)
        return _FusedDecoder(self, h, c, z)
