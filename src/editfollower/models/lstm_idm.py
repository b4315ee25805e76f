"""``lstm_idm``: an LSTM reads the history (and psi) and sets the six IDM parameters; the IDM drives the horizon.

Parameters are squashed into DESIGN.md's physical bounds (:data:`~editfollower.physics.IDM_BOUNDS`) and start
at typical passenger-car values. By default (``idm_per_step=True``) an LSTM cell re-estimates them at every
horizon step from what the follower observes; ``idm_per_step=False`` keeps one parameter set for the whole
horizon (an interpretable driver, but a weak knob for the paper's metrics: see ModelConfig). Either way the
IDM itself, with its guards, produces every acceleration, so its interaction term always brakes for a
closing gap.

Training speed: :meth:`LSTMIDMFollower.fused_begin` gives :func:`~editfollower.physics.rollout` a
:class:`~editfollower.physics.FusedStep` (decoder cell, parameter heads and the guarded IDM with hand-written
derivatives; per event, the IDM alone), with the same numbers as :meth:`LSTMIDMFollower.step` to float rounding
(tests/test_physics_speed_equivalence.py). ``step`` is unchanged.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from editfollower.models.base import CarFollowingModel, ModelConfig
from editfollower.models.idm import IDM_LR_MULTIPLIER
from editfollower.models.lstm import (
    InferenceCell,
    _cell_backward,
    _cell_forward,
    cell_weights,
    history_lstm,
    lstm_final_state,
)
from editfollower.physics import (
    ACCEL_LIMIT,
    IDM_BOUNDS,
    IDM_DEFAULTS,
    MAX_SPEED_RATIO,
    MIN_GAP,
    IDMParams,
    idm_acceleration,
)
from editfollower.types import N_STATE_FEATURES, Feature
from editfollower.windows import Normalization

N_IDM = len(IDM_BOUNDS)  # raw parameters, ordered as IDM_BOUNDS: v0, T, a, b, delta, s0


def _bounds(like: Tensor) -> tuple[Tensor, Tensor]:
    """Lower bounds and widths (6, 1) of :data:`IDM_BOUNDS`, in ``like``'s dtype and device."""
    lo = like.new_tensor([lo for lo, _ in IDM_BOUNDS.values()])
    scale = like.new_tensor([hi - lo for lo, hi in IDM_BOUNDS.values()])
    return lo.unsqueeze(1), scale.unsqueeze(1)


def _idm_jacobian(gap: Tensor, v: Tensor, v_leader: Tensor, p: Tensor) -> tuple[Tensor, Tensor]:
    """Derivatives of :func:`~editfollower.physics.idm_acceleration`, as autograd gives them where a guard is
    active: a clamp passes the gradient on its bounds, relu at 0 and ``pow``'s exponent at a zero base do not.

    Args:
        gap, v, v_leader: raw observations, any shape S (here all steps at once, (F, B)).
        p: (6, *S) physical parameters, rows as :data:`IDM_BOUNDS` (broadcastable).

    Returns:
        d acceleration / d p (6, *S); d acceleration / d [gap, v_leader, v] (*S, 3).
    """
    v0, time_gap, a, b, delta, s0 = p.unbind(0)
    # the forward of idm_acceleration, op for op
    v_c = v.clamp_min(0.0)
    approach = v_c - v_leader.clamp_min(0.0)
    root = torch.sqrt(a * b)
    brake = 2.0 * root
    v_approach = v_c * approach
    inner = v_c * time_gap + v_approach / brake
    s_star = s0 + torch.relu(inner)
    ratio = v_c / v0
    ratio_c = ratio.clamp(max=MAX_SPEED_RATIO)
    free = ratio_c**delta
    gap_c = gap.clamp_min(MIN_GAP)
    q = s_star / gap_c
    bracket = 1.0 - free - q**2
    out = a * bracket
    # its adjoint for a unit gradient of the (clamped) acceleration
    d_out = out.abs() <= ACCEL_LIMIT
    d_free = torch.where(d_out, -a, 0.0)  # also d / d (s* / s)^2
    d_s_star = 2.0 * d_free * q / gap_c  # = d / d s0
    d_gap = -d_s_star * q * (gap >= MIN_GAP)
    d_inner = d_s_star * (inner > 0.0)
    d_ratio = d_free * delta * ratio_c ** (delta - 1.0) * (ratio <= MAX_SPEED_RATIO)
    d_delta = d_free * torch.xlogy(free, ratio_c)  # free log(v / v0), 0 at v = 0
    d_v0 = -d_ratio * ratio / v0
    d_v_approach = d_inner / brake
    d_root = -2.0 * d_v_approach * v_approach / brake
    d_ab = d_root / (2.0 * root)
    d_a = d_out * bracket + d_ab * b
    d_approach = d_v_approach * v_c
    d_v = (d_ratio / v0 + d_inner * time_gap + d_v_approach * approach + d_approach) * (v >= 0.0)
    d_v_leader = -d_approach * (v_leader >= 0.0)
    d_p = torch.stack(torch.broadcast_tensors(d_v0, d_inner * v_c, d_a, d_ab * a, d_delta, d_s_star))
    return d_p, torch.stack([d_gap, d_v_leader, d_v], dim=-1)


class _FusedIDMDecoder:
    """Decoder cell, trunk, parameter heads and IDM of :class:`LSTMIDMFollower` (``idm_per_step``) as a
    :class:`~editfollower.physics.FusedStep`.

    The arithmetic of :meth:`LSTMIDMFollower.step` regrouped as in :class:`~editfollower.models.lstm._FusedDecoder`:
    psi's columns, constant over the horizon, are folded into per-rollout biases, and the parameter heads
    (``param_head`` stacked with ``slope_head`` for ``Edit_``) run transposed so that each IDM parameter is a
    contiguous row; the IDM is :func:`~editfollower.physics.idm_acceleration` itself. The IDM's derivatives
    depend on the forward alone: the backward computes them for all steps at once, as a few ops on (F, B)
    tensors, instead of some 40 small ops per step; then per step the heads, trunk and cell by hand.
    """

    def __init__(self, model: LSTMIDMFollower, h0: Tensor, c0: Tensor, z: Tensor | None) -> None:
        cell, trunk = model.decoder, model.trunk[0]
        heads = [model.param_head] + ([model.slope_head] if z is not None else [])
        self.inputs = (h0, c0, cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh, trunk.weight, trunk.bias)
        self.inputs += tuple(t for head in heads for t in (head.weight, head.bias))
        self.mean, self.std = model.state_mean, model.state_std
        d = h0.shape[1]
        self.need_grad = torch.is_grad_enabled() and any(t.requires_grad for t in self.inputs)
        with torch.no_grad():
            self.w_x = cell.weight_ih[:, :N_STATE_FEATURES].detach()  # (4D, 4)
            self.w_hh = cell.weight_hh.detach()  # (4D, D)
            self.w_trunk = trunk.weight[:, :d].detach()  # (D, D)
            self.w_x_t, self.w_hh_t, self.w_trunk_t = self.w_x.t(), self.w_hh.t(), self.w_trunk.t()
            self.w_head = torch.cat([head.weight for head in heads])  # (6 or 12, D)
            self.b_head = torch.cat([head.bias for head in heads]).unsqueeze(1)  # (6 or 12, 1)
            gate_bias = cell.bias_ih + cell.bias_hh
            self.z = z  # (B,) standardized psi or None
            if z is None:
                self.gate_bias, self.trunk_bias = gate_bias, trunk.bias.detach()
            else:  # psi's columns times psi
                self.gate_bias = torch.addr(gate_bias.expand(len(z), -1), z, cell.weight_ih[:, N_STATE_FEATURES])
                self.trunk_bias = torch.addr(trunk.bias.expand(len(z), -1), z, trunk.weight[:, d])
            self.lo, self.scale = _bounds(h0)
            self.h, self.c = h0.detach(), c0.detach()
        self.saved: list[tuple[Tensor, ...]] = []
        self.observations: list[Tensor] = []
        self.sigmoids: list[Tensor] = []
        self.grads: list[Tensor] | None = None

    def forward(self, k: int, observation: Tensor) -> Tensor:
        x = (observation - self.mean) / self.std  # (B, 4)
        gates = torch.addmm(self.gate_bias, x, self.w_x_t).addmm_(self.h, self.w_hh_t)
        h_prev, c_prev = self.h, self.c
        self.c, tanh_c, self.h = _cell_forward(gates, c_prev)
        features = torch.addmm(self.trunk_bias, self.h, self.w_trunk_t).tanh_()  # (B, D)
        raw = torch.addmm(self.b_head, self.w_head, features.t())  # (6 or 12, B)
        if self.z is not None:  # param_head + z slope_head
            raw = torch.addcmul(raw[:N_IDM], self.z, raw[N_IDM:])
        sig = raw.sigmoid_()
        params = IDMParams(*sig.mul(self.scale).add_(self.lo).unbind(0))  # IDMParams.from_raw
        gap, v_leader, v = (observation[:, f] for f in (Feature.GAP, Feature.V_LEADER, Feature.V_FOLLOWER))
        if self.need_grad:
            self.saved.append((x, h_prev, gates, c_prev, tanh_c, self.h, features))
            self.observations.append(observation)  # the rollout's buffer, not written again
            self.sigmoids.append(sig)
        return idm_acceleration(gap, v, v_leader, params)

    def _idm_derivatives(self) -> None:
        """d command / d [head outputs] (6 or 12, F, B) and d command / d [gap, v_leader, v] (F, B, 3)."""
        obs = torch.stack(self.observations)  # (F, B, 4)
        sig = torch.stack(self.sigmoids, dim=1)  # (6, F, B)
        lo, scale = self.lo.unsqueeze(2), self.scale.unsqueeze(2)
        p = sig * scale + lo  # the forward's parameters, op for op
        d_p, self.d_obs_idm = _idm_jacobian(
            obs[..., Feature.GAP], obs[..., Feature.V_FOLLOWER], obs[..., Feature.V_LEADER], p
        )
        d_raw = d_p * ((1.0 - sig) * sig * scale)  # through the squash
        self.d_head = d_raw if self.z is None else torch.cat([d_raw, d_raw * self.z])  # [param | slope] head
        self.observations, self.sigmoids = [], []

    def backward(self, k: int, d_command: Tensor) -> Tensor:
        if self.grads is None:  # the last step comes first: IDM derivatives, adjoints and gradient accumulators
            self._idm_derivatives()
            self.lam_h, self.lam_c = torch.zeros_like(self.h), torch.zeros_like(self.c)
            gate, unit = self.w_x[:, 0], self.w_trunk[:, 0]
            self.grads = [torch.zeros_like(w) for w in (self.w_x, gate, gate, self.w_hh, self.w_trunk, unit, unit)]
            self.grads += [torch.zeros_like(self.w_head), torch.zeros_like(self.d_head[:, 0])]
        x, h_prev, act, c_prev, tanh_c, h, features = self.saved.pop()
        d_w_x, d_w_z, d_gate_bias, d_w_hh, d_w_trunk, d_w_trunk_z, d_trunk_bias, d_w_head, d_b_head = self.grads
        d_head = self.d_head[:, k] * d_command  # (6 or 12, B)
        d_w_head.addmm_(d_head, features)
        d_b_head += d_head  # summed over the batch once, in gradients()
        d_u = torch.mm(d_head.t(), self.w_head).mul_(1.0 - features * features)  # (B, D) trunk pre-activation
        d_w_trunk.addmm_(d_u.t(), h)
        d_trunk_bias += d_u.sum(0)
        if self.z is not None:
            d_w_trunk_z.addmv_(d_u.t(), self.z)
        d_h = torch.addmm(self.lam_h, d_u, self.w_trunk)
        d_gates, self.lam_c = _cell_backward(act, c_prev, tanh_c, d_h, self.lam_c)
        d_w_hh.addmm_(d_gates.t(), h_prev)
        d_w_x.addmm_(d_gates.t(), x)
        if self.z is not None:
            d_w_z.addmv_(d_gates.t(), self.z)
        d_gate_bias += d_gates.sum(0)
        self.lam_h = d_gates @ self.w_hh
        d_obs = (d_gates @ self.w_x) / self.std
        d_obs[:, :3].addcmul_(self.d_obs_idm[k], d_command.unsqueeze(1))  # the IDM's own gap, v_leader, v
        return d_obs

    def gradients(self) -> tuple[Tensor | None, ...]:
        d_w_x, d_w_z, d_gate_bias, d_w_hh, d_w_trunk, d_w_trunk_z, d_trunk_bias, d_w_head, d_b_head = self.grads
        d_b_head = d_b_head.sum(1)
        if self.z is None:
            d_w_ih, d_w_t, heads = d_w_x, d_w_trunk, (d_w_head, d_b_head)
        else:  # psi's columns of the cell and trunk weights; param_head, then slope_head
            d_w_ih = torch.cat([d_w_x, d_w_z.unsqueeze(1)], dim=1)
            d_w_t = torch.cat([d_w_trunk, d_w_trunk_z.unsqueeze(1)], dim=1)
            heads = (d_w_head[:N_IDM], d_b_head[:N_IDM], d_w_head[N_IDM:], d_b_head[N_IDM:])
        # bias_ih and bias_hh get the same gradient, as two tensors (gradient clipping scales each in place)
        return (self.lam_h, self.lam_c, d_w_ih, d_w_hh, d_gate_bias, d_gate_bias.clone(), d_w_t, d_trunk_bias, *heads)


class _InferenceIDMDecoder:
    """Decoder cell, trunk, parameter heads and IDM of :class:`LSTMIDMFollower` (``idm_per_step``) for inference:
    a forward-only :class:`~editfollower.physics.FusedStep` in :class:`~editfollower.models.lstm.InferenceCell`'s
    transposed layout; the IDM is :func:`~editfollower.physics.idm_acceleration` itself."""

    need_grad = False
    inputs: tuple[Tensor, ...] = ()

    def __init__(self, model: LSTMIDMFollower, h0: Tensor, c0: Tensor, z: Tensor | None) -> None:
        self.cell = InferenceCell(cell_weights(model.decoder), h0, c0, z)
        self.mean, self.std = model.state_mean, model.state_std
        trunk, d = model.trunk[0], h0.shape[1]
        heads = [model.param_head] + ([model.slope_head] if z is not None else [])
        with torch.no_grad():  # the trunk sees h and psi, not the state x
            w_x = None
            if z is not None:
                w_x = torch.cat([trunk.weight.new_zeros(d, N_STATE_FEATURES), trunk.weight[:, d:]], dim=1)
            self.w_trunk = self.cell.stack(trunk.weight[:, :d], w_x, trunk.bias)
            self.w_head = torch.cat([head.weight for head in heads])  # (6 or 12, D)
            self.b_head = torch.cat([head.bias for head in heads]).unsqueeze(1)  # (6 or 12, 1)
            self.lo, self.scale = _bounds(h0)
        self.z = z  # (B,) standardized psi or None
        self.features = h0.new_empty(d, h0.shape[0])

    def forward(self, k: int, observation: Tensor) -> Tensor:
        s = self.cell.step(observation, self.mean, self.std)
        features = torch.mm(self.w_trunk, s, out=self.features).tanh_()  # (D, B)
        raw = torch.addmm(self.b_head, self.w_head, features)  # (6 or 12, B)
        if self.z is not None:  # param_head + z slope_head
            raw = torch.addcmul(raw[:N_IDM], self.z, raw[N_IDM:])
        params = IDMParams(*raw.sigmoid_().mul_(self.scale).add_(self.lo).unbind(0))  # IDMParams.from_raw
        gap, v_leader, v = (observation[:, f] for f in (Feature.GAP, Feature.V_LEADER, Feature.V_FOLLOWER))
        return idm_acceleration(gap, v, v_leader, params)

    def backward(self, k: int, d_command: Tensor) -> Tensor:
        raise RuntimeError("lstm_idm.py: an inference step has no backward; begin it with gradients enabled")

    def gradients(self) -> tuple[Tensor | None, ...]:
        raise RuntimeError("lstm_idm.py: an inference step has no backward; begin it with gradients enabled")


class _FusedIDMEvent:
    """The horizon of :class:`LSTMIDMFollower` with one IDM parameter set per event (``idm_per_step=False``) as
    a :class:`~editfollower.physics.FusedStep`; its one input is the raw parameters (B, 6) the encoder chose."""

    def __init__(self, raw: Tensor) -> None:
        self.inputs = (raw,)
        self.need_grad = torch.is_grad_enabled() and raw.requires_grad
        with torch.no_grad():
            lo, self.scale = _bounds(raw)
            self.sig = torch.sigmoid(raw.t())  # (6, B)
            self.p = self.sig * self.scale + lo  # IDMParams.from_raw, op for op
            self.params = IDMParams(*self.p.unbind(0))
        self.observations: list[Tensor] = []
        self.d_commands: list[Tensor] = []

    def forward(self, k: int, observation: Tensor) -> Tensor:
        gap, v_leader, v = (observation[:, f] for f in (Feature.GAP, Feature.V_LEADER, Feature.V_FOLLOWER))
        if self.need_grad:
            self.observations.append(observation)  # the rollout's buffer, not written again
        return idm_acceleration(gap, v, v_leader, self.params)

    def backward(self, k: int, d_command: Tensor) -> Tensor:
        if not self.d_commands:  # the last step comes first: the IDM's derivatives at every step
            obs = torch.stack(self.observations)  # (F, B, 4)
            self.d_p, self.d_obs_idm = _idm_jacobian(
                obs[..., Feature.GAP], obs[..., Feature.V_FOLLOWER], obs[..., Feature.V_LEADER], self.p.unsqueeze(1)
            )
        self.d_commands.append(d_command)
        d_obs = d_command.new_zeros(len(d_command), N_STATE_FEATURES)
        torch.mul(self.d_obs_idm[k], d_command.unsqueeze(1), out=d_obs[:, :3])
        return d_obs

    def gradients(self) -> tuple[Tensor | None, ...]:
        d_command = torch.stack(self.d_commands[::-1])  # (F, B)
        d_p = (self.d_p * d_command).sum(1)  # (6, B)
        return ((d_p * ((1.0 - self.sig) * self.sig * self.scale)).t(),)


class LSTMIDMFollower(CarFollowingModel):
    """LSTM encoder -> IDM parameters -> IDM in closed loop."""

    def __init__(self, config: ModelConfig, normalization: Normalization) -> None:
        super().__init__(config, normalization)
        hidden = config.hidden
        extra = int(config.conditioned)  # the head sees psi directly as well as through the encoder
        self.encoder = history_lstm(config, self.n_inputs)
        self.decoder = nn.LSTMCell(self.n_inputs, hidden) if config.idm_per_step else None
        self.trunk = nn.Sequential(nn.Linear(hidden + extra, hidden), nn.Tanh())
        self.param_head = nn.Linear(hidden, 6)
        # Edit_: raw parameters move linearly with the standardized request, with an event-dependent slope,
        # so the knob acts on the driver the history shows rather than having to be rediscovered per event
        self.slope_head = nn.Linear(hidden, 6) if config.conditioned else None
        with torch.no_grad():  # start at the typical IDM: the network learns deviations from it
            self.param_head.weight.mul_(0.1)
            self.param_head.bias.copy_(IDMParams.raw_from_values(IDM_DEFAULTS))

    def parameter_groups(self, lr: float) -> list[dict[str, Any]]:
        head = list(self.param_head.parameters())
        if self.slope_head is not None:
            head += list(self.slope_head.parameters())
        head_ids = {id(p) for p in head}
        rest = [p for p in self.parameters() if id(p) not in head_ids]
        return [{"params": rest, "lr": lr}, {"params": head, "lr": lr * IDM_LR_MULTIPLIER}]

    def _raw_params(self, h: Tensor, psi: Tensor | None) -> Tensor:
        """Unsquashed IDM parameters (B, 6) from the state h (B, hidden) and psi (B,) raw."""
        if not self.config.conditioned:
            return self.param_head(self.trunk(h))
        z = self.standardize_psi(psi).unsqueeze(-1)  # (B, 1)
        features = self.trunk(torch.cat([h, z], dim=-1))
        return self.param_head(features) + z * self.slope_head(features)

    def _params(self, h: Tensor, psi: Tensor | None) -> IDMParams:
        return IDMParams.from_raw(self._raw_params(h, psi))

    def begin(self, history: Tensor, psi: Tensor | None) -> Any:
        """history (B, H, 4) raw -> state holding IDM parameters of shape (B,) (per event)."""
        h, c = lstm_final_state(self.encoder, self.inputs(history, psi))
        return h, c, psi, self._params(h, psi)

    def step(self, state: Any, observation: Tensor) -> tuple[Tensor, Any]:
        h, c, psi, params = state
        if self.decoder is not None:
            h, c = self.decoder(self.inputs(observation, psi), (h, c))
            params = self._params(h, psi)
        gap, v_leader, v = (observation[:, f] for f in (Feature.GAP, Feature.V_LEADER, Feature.V_FOLLOWER))
        return idm_acceleration(gap, v, v_leader, params), (h, c, psi, params)

    def fused_begin(
        self, history: Tensor, psi: Tensor | None, horizon: int
    ) -> _FusedIDMDecoder | _InferenceIDMDecoder | _FusedIDMEvent:
        """The fused path of :func:`~editfollower.physics.rollout`: encode the history (B, H, 4), then a
        :class:`~editfollower.physics.FusedStep` for ``horizon`` steps with the same numbers as :meth:`step`."""
        h, c = lstm_final_state(self.encoder, self.inputs(history, psi))
        if self.decoder is None:
            return _FusedIDMEvent(self._raw_params(h, psi))
        z = None
        if self.config.conditioned:
            with torch.no_grad():
                z = self.standardize_psi(psi)
        if not torch.is_grad_enabled():
            return _InferenceIDMDecoder(self, h, c, z)
        return _FusedIDMDecoder(self, h, c, z)

    def idm_parameters(self, history: Tensor, psi: Tensor | None) -> IDMParams:
        """The per-event IDM parameters the model picks for ``history`` (B, H, 4) and ``psi`` (B,)."""
        return self.begin(history, psi)[3]
