"""Fast paths of per-step ``lstm_idm``: its training rollout as one autograd node, and its inference step.

Training (:func:`lstm_idm_rollout`). The plain closed loop records some 60 small autograd ops per horizon step
(the decoder cell, trunk, heads, the squash, the guarded IDM and :func:`~editfollower.core.physics.advance`), and on
the CPU their bookkeeping costs more than their arithmetic. Here the horizon runs without autograd and
:class:`ClosedLoop`'s backward walks it once in reverse:

- the physics' adjoint is that of :func:`~editfollower.core.physics.advance` (its two clamps and the trapezoid);
- the IDM's derivatives depend on the forward alone, so they are taken for all steps at once by autograd
  through :func:`~editfollower.core.physics.idm_acceleration` itself on (F, B) tensors (:func:`idm_derivatives`):
  the IDM is written once, and its guards pass gradients exactly as in the plain loop;
- the decoder cell and the correction heads are chained by hand per step (:class:`DecoderStep`); the event's
  parameters (the encoder and its heads) stay under autograd and take the summed gradient of their corrections.

Inference (:class:`LSTMIDMInference`): the decoder cell and the correction heads in
:class:`~editfollower.models.fastpath.lstm.InferenceCell`'s transposed layout, the IDM
:func:`~editfollower.core.physics.idm_acceleration` itself.

Both give the plain modules' numbers to float rounding (tests/test_physics_speed_equivalence.py). Per-event
``lstm_idm`` (``idm_per_step=False``) declines both (its horizon is the IDM alone), and so does a per-step model
that re-estimates its parameters (``idm_step_correction=False``, checkpoints older than the correction).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor

from editfollower.core.physics import N_IDM, IDMParams, Rollout, advance, idm_acceleration
from editfollower.core.types import N_STATE_FEATURES, Feature
from editfollower.models.fastpath.lstm import InferenceCell, cell_weights

if TYPE_CHECKING:  # the model module registers this fast path: it imports this module, not the other way round
    from editfollower.models.lstm_idm import LSTMIDMFollower


def _observed(observation: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(gap, v_follower, v_leader) columns of raw observations (..., 4)."""
    return observation[..., Feature.GAP], observation[..., Feature.V_FOLLOWER], observation[..., Feature.V_LEADER]


def idm_derivatives(observations: Tensor, params: Tensor, coolness: float) -> tuple[Tensor, Tensor]:
    """Elementwise derivatives of :func:`~editfollower.core.physics.idm_acceleration`, by autograd through it.

    Args:
        observations: (F, B, 4) raw ``[gap, v_leader, v_follower, dv]`` of every step.
        params: (6, F, B) physical IDM parameters, rows ordered as :data:`IDM_BOUNDS`.
        coolness: the model's (:attr:`~editfollower.models.base.ModelConfig.coolness`).

    Returns:
        d acceleration / d params (6, F, B); d acceleration / d observation (F, B, 4) (dv, unused, is 0).
    """
    with torch.enable_grad():
        observations = observations.detach().requires_grad_()
        params = params.detach().requires_grad_()
        gap, v_follower, v_leader = _observed(observations)
        acceleration = idm_acceleration(gap, v_follower, v_leader, IDMParams(*params.unbind(0)), coolness)
        # each output depends on its own step's inputs only: the gradient of the sum is the elementwise derivative
        d_params, d_observations = torch.autograd.grad(acceleration.sum(), (params, observations))
    return d_params, d_observations


def _cell_forward(gates: Tensor, c_prev: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``nn.LSTMCell``'s pointwise part: pre-activations ``gates`` (B, 4D) ``[i, f, g, o]`` become activations in
    place; returns (c, tanh(c), h), each (B, D)."""
    d = c_prev.shape[1]
    gates[:, : 2 * d].sigmoid_()
    gates[:, 2 * d : 3 * d].tanh_()
    gates[:, 3 * d :].sigmoid_()
    i, f, g, o = gates.chunk(4, dim=1)
    c = torch.addcmul(f * c_prev, i, g)
    tanh_c = torch.tanh(c)
    return c, tanh_c, o * tanh_c


def _cell_backward(act: Tensor, c_prev: Tensor, tanh_c: Tensor, d_h: Tensor, d_c: Tensor) -> tuple[Tensor, Tensor]:
    """Adjoint of :func:`_cell_forward`: from dL/dh and dL/dc (B, D) to (dL/d pre-activations (B, 4D),
    dL/d c_prev (B, D))."""
    i, f, g, o = act.chunk(4, dim=1)
    d_c = d_c + d_h * o * (1.0 - tanh_c * tanh_c)
    d_gates = act * (1.0 - act)  # sigmoid' = s (1 - s) for i, f, o
    d_i, d_f, d_g, d_o = d_gates.chunk(4, dim=1)
    torch.mul(g, g, out=d_g).neg_().add_(1.0)  # tanh' = 1 - tanh^2 for g
    d_i.mul_(d_c * g)
    d_f.mul_(d_c * c_prev)
    d_g.mul_(d_c * i)
    d_o.mul_(d_h * tanh_c)
    return d_gates, d_c * f


class DecoderStep:
    """:meth:`LSTMIDMFollower.step` (per step, correcting) with a hand-chained backward, driven by
    :class:`ClosedLoop`.

    Its arithmetic regrouped: psi's column of the cell weights, constant over the horizon, is folded into
    per-rollout biases, and the correction heads (``step_head`` stacked with ``step_slope_head`` for ``Edit_``)
    run transposed so that each IDM parameter is a contiguous row.

    Attributes:
        inputs: the tensors the horizon depends on, in :meth:`gradients`' order: h0, c0 (B, D), the event's raw
            parameters (B, 6), the cell's weight_ih, weight_hh, bias_ih, bias_hh, then each head's weight and
            bias.
    """

    def __init__(self, model: LSTMIDMFollower, h0: Tensor, c0: Tensor, event_raw: Tensor, z: Tensor | None) -> None:
        """h0, c0: (B, D) encoder state; event_raw: (B, 6) the event's raw IDM parameters; z: (B,) standardized
        psi (None: baseline)."""
        cell = model.decoder
        heads = [model.step_head] + ([model.step_slope_head] if z is not None else [])
        self.inputs = (h0, c0, event_raw, cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh)
        self.inputs += tuple(t for head in heads for t in (head.weight, head.bias))
        self.mean, self.std = model.state_mean, model.state_std
        self.coolness = model.config.coolness
        self.z = z
        with torch.no_grad():
            self.w_x = cell.weight_ih[:, :N_STATE_FEATURES].detach()  # (4D, 4)
            self.w_hh = cell.weight_hh.detach()  # (4D, D)
            self.w_x_t, self.w_hh_t = self.w_x.t(), self.w_hh.t()
            self.w_head = torch.cat([head.weight for head in heads])  # (6 or 12, D)
            self.b_head = torch.cat([head.bias for head in heads]).unsqueeze(1)  # (6 or 12, 1)
            self.event = event_raw.detach().t()  # (6, B)
            gate_bias = cell.bias_ih + cell.bias_hh
            if z is None:
                self.gate_bias = gate_bias
            else:  # psi's column times psi
                self.gate_bias = torch.addr(gate_bias.expand(len(z), -1), z, cell.weight_ih[:, N_STATE_FEATURES])
            self.lo, self.scale = IDMParams.stacked_bounds(h0)
            self.h, self.c = h0.detach(), c0.detach()
        self.saved: list[tuple[Tensor, ...]] = []  # per step: x, h_prev, gate activations, c_prev, tanh c, h
        self.observations: list[Tensor] = []
        self.sigmoids: list[Tensor] = []
        self.d_obs_idm: Tensor | None = None  # set when the backward starts
        self.grads: list[Tensor] = []

    def forward(self, k: int, observation: Tensor) -> Tensor:
        """observation (B, 4) raw -> (B,) IDM command [m/s^2], keeping what the backward needs."""
        x = (observation - self.mean) / self.std  # (B, 4)
        gates = torch.addmm(self.gate_bias, x, self.w_x_t).addmm_(self.h, self.w_hh_t)
        h_prev, c_prev = self.h, self.c
        self.c, tanh_c, self.h = _cell_forward(gates, c_prev)
        correction = torch.addmm(self.b_head, self.w_head, self.h.t())  # (6 or 12, B)
        raw = self.event + correction[:N_IDM]  # the event's parameters + step_head
        if self.z is not None:  # + z step_slope_head
            raw.addcmul_(self.z, correction[N_IDM:])
        sig = raw.sigmoid_()  # kept for the backward: IDMParams.from_raw in the (6, B) layout
        params = IDMParams.from_stacked_unit(sig, self.lo, self.scale)
        self.saved.append((x, h_prev, gates, c_prev, tanh_c, self.h))
        self.observations.append(observation)
        self.sigmoids.append(sig)
        gap, v_follower, v_leader = _observed(observation)
        return idm_acceleration(gap, v_follower, v_leader, params, self.coolness)

    def _start_backward(self) -> None:
        """The IDM's derivatives at every step, the recurrent adjoints and the gradient accumulators."""
        sig = torch.stack(self.sigmoids, dim=1)  # (6, F, B)
        lo, width = self.lo.unsqueeze(2), self.scale.unsqueeze(2)
        params = torch.stack(
            list(IDMParams.from_stacked_unit(sig, lo, width).as_dict().values())
        )  # the forward's, op for op
        d_params, self.d_obs_idm = idm_derivatives(torch.stack(self.observations), params, self.coolness)
        d_raw = d_params * ((1.0 - sig) * sig * self.scale.unsqueeze(2))  # through the squash
        self.d_head = d_raw if self.z is None else torch.cat([d_raw, d_raw * self.z])  # [step | step slope] head
        self.d_event_raw = torch.zeros_like(d_raw[:, 0])  # (6, B), summed over the steps that all add to it
        self.observations, self.sigmoids = [], []
        self.lam_h, self.lam_c = torch.zeros_like(self.h), torch.zeros_like(self.c)
        gate = self.w_x[:, 0]
        self.grads = [torch.zeros_like(w) for w in (self.w_x, gate, gate, self.w_hh)]
        self.grads += [torch.zeros_like(self.w_head), torch.zeros_like(self.d_head[:, 0])]

    def backward(self, k: int, d_command: Tensor) -> Tensor:
        """(B,) dL / d command of step k (called for k = F-1 ... 0) -> (B, 4) dL / d its observation."""
        if self.d_obs_idm is None:  # the last step comes first
            self._start_backward()
        x, h_prev, act, c_prev, tanh_c, h = self.saved.pop()
        d_w_x, d_w_z, d_gate_bias, d_w_hh, d_w_head, d_b_head = self.grads
        d_head = self.d_head[:, k] * d_command  # (6 or 12, B)
        self.d_event_raw += d_head[:N_IDM]
        d_w_head.addmm_(d_head, h)
        d_b_head += d_head  # summed over the batch once, in gradients()
        d_h = torch.addmm(self.lam_h, d_head.t(), self.w_head)
        d_gates, self.lam_c = _cell_backward(act, c_prev, tanh_c, d_h, self.lam_c)
        d_w_hh.addmm_(d_gates.t(), h_prev)
        d_w_x.addmm_(d_gates.t(), x)
        if self.z is not None:
            d_w_z.addmv_(d_gates.t(), self.z)
        d_gate_bias += d_gates.sum(0)
        self.lam_h = d_gates @ self.w_hh
        d_obs = (d_gates @ self.w_x) / self.std
        return d_obs.addcmul_(self.d_obs_idm[k], d_command.unsqueeze(1))  # plus the IDM's own gap, v_leader, v

    def gradients(self) -> tuple[Tensor, ...]:
        """Gradients of :attr:`inputs`, after ``backward(0, ...)``."""
        d_w_x, d_w_z, d_gate_bias, d_w_hh, d_w_head, d_b_head = self.grads
        d_b_head = d_b_head.sum(1)
        if self.z is None:
            d_w_ih, heads = d_w_x, (d_w_head, d_b_head)
        else:  # psi's column of the cell weights; step_head, then step_slope_head
            d_w_ih = torch.cat([d_w_x, d_w_z.unsqueeze(1)], dim=1)
            heads = (d_w_head[:N_IDM], d_b_head[:N_IDM], d_w_head[N_IDM:], d_b_head[N_IDM:])
        # bias_ih and bias_hh get the same gradient, as two tensors (gradient clipping scales each in place)
        d_event = self.d_event_raw.t()
        return (self.lam_h, self.lam_c, d_event, d_w_ih, d_w_hh, d_gate_bias, d_gate_bias.clone(), *heads)


class ClosedLoop(torch.autograd.Function):
    """:func:`~editfollower.core.physics.closed_loop` around a :class:`DecoderStep` as one autograd node: the forward
    steps :func:`~editfollower.core.physics.advance` without autograd; the backward is advance's adjoint chained with
    the step's ``backward``. The start state and the leader are data and get no gradient."""

    @staticmethod
    def forward(ctx, step: DecoderStep, start: Tensor, leader: Tensor, dt: float, *inputs: Tensor):  # type: ignore[override]
        """start (B, 3) ``[gap, v_leader, v_follower]`` at t0; leader (B, F) [m/s] -> speed, gap, acceleration,
        command, each (B, F), as :class:`~editfollower.core.physics.Rollout`."""
        b, horizon = leader.shape
        gap, v_leader, v = start.unbind(1)
        speed, gaps, command = (leader.new_empty(b, horizon) for _ in range(3))
        # where the bounds pass the gradient: -A <= raw command <= A (clamp) and v + dt * command >= 0 (clamp_min)
        inside = torch.empty(horizon, b, dtype=torch.bool, device=leader.device)
        rising = torch.empty(horizon, b, dtype=torch.bool, device=leader.device)
        for k in range(horizon):
            raw = step.forward(k, torch.stack([gap, v_leader, v, v_leader - v], dim=-1))
            v_leader_next = leader[:, k]
            cmd, v_next, gap = advance(gap, v, v_leader, v_leader_next, raw, dt)
            torch.eq(cmd, raw, out=inside[k])
            torch.ge(v + dt * cmd, 0.0, out=rising[k])
            speed[:, k], gaps[:, k], command[:, k] = v_next, gap, cmd
            v, v_leader = v_next, v_leader_next
        acceleration = (speed - torch.cat([start[:, 2:3], speed[:, :-1]], dim=1)) / dt
        ctx.step, ctx.dt = step, dt
        ctx.save_for_backward(inside, rising)
        return speed, gaps, acceleration, command

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, d_speed: Tensor, d_gap: Tensor, d_acceleration: Tensor, d_command: Tensor):  # type: ignore[override]
        """The adjoint of the forward, backwards in time."""
        inside, rising = (m.to(d_speed.dtype) for m in ctx.saved_tensors)  # (F, B) each
        step, dt = ctx.step, ctx.dt
        # adjoint of the speed v_k (k = 1 ... F) from the speed and acceleration outputs, (v_k - v_{k-1}) / dt
        d_v_out = d_speed + d_acceleration / dt
        d_v_out[:, :-1] -= d_acceleration[:, 1:] / dt
        d_v_out, d_gap, d_command = (x.t().contiguous() for x in (d_v_out, d_gap, d_command))  # (F, B) rows
        lam_gap = torch.zeros_like(d_v_out[0])  # dL / d gap_{k+1}, carried backwards
        lam_v = torch.zeros_like(lam_gap)  # dL / d v_{k+1} through later steps
        half_dt = 0.5 * dt
        for k in range(d_v_out.shape[0] - 1, -1, -1):
            lam_gap += d_gap[k]
            # gap_{k+1} = gap_k + dt/2 (vl_k - v_k + vl_{k+1} - v_{k+1}); v_{k+1} = max(v_k + dt cmd_k, 0)
            d_v_next = torch.add(lam_v, d_v_out[k]).sub_(lam_gap, alpha=half_dt)
            d_pre = d_v_next.mul_(rising[k])
            d_obs = step.backward(k, torch.add(d_command[k], d_pre, alpha=dt).mul_(inside[k]))
            lam_v = d_pre.sub_(lam_gap, alpha=half_dt).add_(d_obs[:, Feature.V_FOLLOWER]).sub_(d_obs[:, Feature.DV])
            lam_gap += d_obs[:, Feature.GAP]
        needed = ctx.needs_input_grad[4:]
        grads = (g if need else None for g, need in zip(step.gradients(), needed, strict=True))
        return None, None, None, None, *grads


def lstm_idm_rollout(
    model: LSTMIDMFollower, history: Tensor, leader_speed: Tensor, dt: float, psi: Tensor | None
) -> Rollout | None:
    """The registered training fast path of per-step, correcting ``lstm_idm`` (arguments as
    :func:`~editfollower.core.physics.rollout`); None (the plain loop) per event, for a model that re-estimates its
    parameters per step, with a knob branch, or where a gradient with respect to the data is asked for."""
    data_grad = history.requires_grad or leader_speed.requires_grad or (psi is not None and psi.requires_grad)
    if model.step_head is None or model.knob is not None or data_grad:
        return None
    state = model.begin(history, psi)  # the model's own encoder and event heads, under autograd
    z = None
    if model.config.conditioned:
        with torch.no_grad():
            z = model.standardize_psi(state.psi)
    step = DecoderStep(model, state.h, state.c, state.idm_raw, z)
    start = history[:, -1, : Feature.DV].contiguous()  # [gap, v_leader, v_follower]
    outputs = ClosedLoop.apply(step, start, leader_speed.contiguous(), float(dt), *step.inputs)
    return Rollout(*outputs)  # speed, gap, acceleration, command


class LSTMIDMInference:
    """:meth:`LSTMIDMFollower.begin` / ``step`` (per step, correcting) as an
    :class:`~editfollower.core.fastpath.InferenceStep`: the decoder cell and correction heads transposed, the IDM
    :func:`~editfollower.core.physics.idm_acceleration` itself."""

    def __init__(self, model: LSTMIDMFollower, history: Tensor, psi: Tensor | None) -> None:
        """history (B, H, 4) raw, psi (B,) raw (None: baseline)."""
        state = model.begin(history, psi)  # the model's own encoder and event heads
        self.z = model.standardize_psi(state.psi) if model.config.conditioned else None  # (B,) or None
        self.cell = InferenceCell(cell_weights(model.decoder), state.h, state.c, self.z)
        self.mean, self.std = model.state_mean, model.state_std
        self.coolness = model.config.coolness
        heads = [model.step_head] + ([model.step_slope_head] if self.z is not None else [])
        weight, bias = torch.cat([head.weight for head in heads]), torch.cat([head.bias for head in heads])
        self.w_head = self.cell.stack(weight, None, bias)  # (6 or 12, K): the heads read h alone
        self.event = state.idm_raw.t().contiguous()  # (6, B)
        self.lo, self.scale = IDMParams.stacked_bounds(self.event)

    def forward(self, k: int, observation: Tensor) -> Tensor:
        """observation (B, 4) raw -> (B,) IDM command [m/s^2] (``k`` is not needed)."""
        s = self.cell.step(observation, self.mean, self.std)
        correction = torch.mm(self.w_head, s)  # (6 or 12, B)
        raw = correction[:N_IDM].add_(self.event)  # the event's parameters + step_head
        if self.z is not None:  # + z step_slope_head
            raw.addcmul_(self.z, correction[N_IDM:])
        params = IDMParams.from_stacked_unit(raw.sigmoid_(), self.lo, self.scale)  # from_raw in the (6, B) layout
        gap, v_follower, v_leader = _observed(observation)
        return idm_acceleration(gap, v_follower, v_leader, params, self.coolness)


def lstm_idm_inference(
    model: LSTMIDMFollower, history: Tensor, psi: Tensor | None, horizon: int
) -> LSTMIDMInference | None:
    """The registered inference fast path of per-step, correcting ``lstm_idm``; None (the plain step) per event
    or for a model that re-estimates its parameters per step or has a knob branch."""
    if model.step_head is None or model.knob is not None:
        return None
    with torch.no_grad():
        return LSTMIDMInference(model, history, psi)
