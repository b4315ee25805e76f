"""Longitudinal physics, written once and shared by training, evaluation and simulation (pure torch, batched).

- :func:`spacing_update`: the paper's trapezoid gap update (eq. 2).
- :func:`idm_acceleration`: the Intelligent Driver Model with guards so that no finite input gives NaN, and
  optionally its constant-acceleration heuristic (the ACC model of Kesting, Treiber and Helbing, 2010).
- :func:`idm_equilibrium_gap`: the gap at which an IDM follower behind a leader at its own speed holds it.
- :func:`mean_square_jerk`: the comfort figure of a horizon, for the training loss and the sweep alike.
- :func:`advance`: one closed-loop step (bounded command, speed >= 0, trapezoid gap); every closed loop uses it
  (:func:`next_speed` is its speed half, for a simulator that needs a simulated leader's next speed first).
- :func:`rollout`: the closed loop that drives every model through the horizon. At each step the policy sees
  the simulated gap and speed of its own follower (never the recorded follower) and the recorded leader, and
  returns an acceleration; gradients flow through the whole loop. A model's registered fast path
  (:mod:`editfollower.core.fastpath`), where one is switched on, takes the place of its ``begin`` / ``step``.
- :func:`reference_rollout`: the plain loop, the definition every fast path is tested against
  (tests/test_physics_speed_equivalence.py).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import Any, Protocol

import torch
from torch import Tensor

from editfollower.core import fastpath
from editfollower.core.definitions import GAP_FLOOR

ACCEL_LIMIT = 8.0  # [m/s^2] |acceleration| bound applied to every policy's command
MAX_SPEED_RATIO = 2.0  # v / v0 cap inside IDM: (v / v0)^delta with delta up to 10 stays finite
#: [-] weight of the constant-acceleration heuristic in the ACC model (Kesting, Treiber and Helbing 2010's value):
#: 0 is the plain IDM; near 1, a gap below the desired one that the leader's speed makes harmless (a cut-in, a
#: longer time gap just set) is opened by easing off at about ``b`` instead of by IDM's hard braking.
COOLNESS = 0.99

#: Physical bounds of the IDM parameters (docs/design.md), used to squash learned parameters.
IDM_BOUNDS: dict[str, tuple[float, float]] = {
    "v0": (1.0, 42.0),  # desired speed [m/s]
    "T": (0.1, 5.0),  # desired time headway [s]
    "a": (0.1, 5.0),  # maximum acceleration [m/s^2]
    "b": (0.1, 5.0),  # comfortable deceleration [m/s^2]
    "delta": (1.0, 10.0),  # acceleration exponent [-]
    "s0": (0.1, 10.0),  # jam spacing [m]
}
#: Number of IDM parameters: the width of every raw parameter vector, ordered as :data:`IDM_BOUNDS`.
N_IDM = len(IDM_BOUNDS)


@dataclass(frozen=True)
class IDMParams:
    """IDM parameters; each a tensor broadcastable to the batch, (B,) per event or (B, 1) etc.

    Attributes:
        v0: desired speed [m/s]. T: desired time headway [s]. a: maximum acceleration [m/s^2].
        b: comfortable deceleration [m/s^2]. delta: acceleration exponent [-]. s0: jam spacing [m].
    """

    v0: Tensor
    T: Tensor
    a: Tensor
    b: Tensor
    delta: Tensor
    s0: Tensor

    @classmethod
    def from_raw(cls, raw: Tensor) -> IDMParams:
        """Squash unconstrained values (..., 6), ordered as :data:`IDM_BOUNDS`, into the physical bounds."""
        return cls.from_unit([torch.sigmoid(raw[..., i]) for i in range(len(IDM_BOUNDS))])

    @classmethod
    def from_unit(cls, unit: Sequence[Tensor]) -> IDMParams:
        """The parameters from their squashed values ``sigmoid(raw)`` in (0, 1), one tensor each, ordered as
        :data:`IDM_BOUNDS`."""
        return cls(*(lo + (hi - lo) * u for u, (lo, hi) in zip(unit, IDM_BOUNDS.values(), strict=True)))

    @staticmethod
    def stacked_bounds(like: Tensor, dims: int = 2) -> tuple[Tensor, Tensor]:
        """Lower bounds and widths of :data:`IDM_BOUNDS` as (6, 1, ...) tensors of ``dims`` dimensions in ``like``'s
        dtype and device: the squash in the fast paths' stacked (6, ...) layout (:meth:`from_stacked_unit`)."""
        shape = (len(IDM_BOUNDS),) + (1,) * (dims - 1)
        lo = like.new_tensor([lo for lo, _ in IDM_BOUNDS.values()]).view(shape)
        width = like.new_tensor([hi - lo for lo, hi in IDM_BOUNDS.values()]).view(shape)
        return lo, width

    @classmethod
    def from_stacked_unit(cls, unit: Tensor, lo: Tensor, width: Tensor) -> IDMParams:
        """:meth:`from_unit` in the fast paths' layout: ``unit`` (6, ...) squashed values, ``lo`` and ``width`` from
        :meth:`stacked_bounds`. The bounds as tensors round unlike :meth:`from_unit`'s Python floats (within float32
        rounding), so the two layouts stay as they were trained (the fast paths are switchable, see core.fastpath)."""
        return cls(*(unit * width + lo).unbind(0))

    @staticmethod
    def raw_from_values(values: dict[str, float]) -> Tensor:
        """Inverse of :meth:`from_raw` for physical values (inside the bounds): a (6,) tensor."""
        raw = []
        for name, (lo, hi) in IDM_BOUNDS.items():
            u = (values[name] - lo) / (hi - lo)
            u = min(max(u, 1e-4), 1 - 1e-4)
            raw.append(torch.logit(torch.tensor(u, dtype=torch.float64, device="cpu")).item())
        return torch.tensor(raw)

    def as_dict(self) -> dict[str, Tensor]:
        """Parameter name -> tensor."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


#: Typical passenger-car IDM parameters (Treiber & Kesting), the starting point of the global IDM fit.
IDM_DEFAULTS: dict[str, float] = {"v0": 33.0, "T": 1.5, "a": 1.0, "b": 1.5, "delta": 4.0, "s0": 2.0}
#: [-] the cap on ``v / v0`` in :func:`idm_equilibrium_gap`: at the desired speed the equilibrium gap is infinite.
EQUILIBRIUM_SPEED_RATIO_MAX = 0.95


def idm_equilibrium_gap(v_follower: Tensor | float, p: IDMParams | None = None) -> Tensor:
    """Gap [m] at which an IDM follower at ``v_follower`` [m/s] behind a leader at the same speed does not
    accelerate: ``(s0 + v T) / sqrt(1 - min(v / v0, EQUILIBRIUM_SPEED_RATIO_MAX)^delta)``.

    Args:
        v_follower: (B,) or () speed [m/s]; a float becomes a float64 () tensor.
        p: the IDM parameters, broadcastable to ``v_follower``; None: :data:`IDM_DEFAULTS` (float64).

    Returns:
        The gap, of the broadcast shape of ``v_follower`` and ``p``.
    """
    v = v_follower if isinstance(v_follower, Tensor) else torch.tensor(float(v_follower), dtype=torch.float64)
    if p is None:
        p = IDMParams(**{k: torch.tensor(value, dtype=torch.float64) for k, value in IDM_DEFAULTS.items()})
    ratio = (v / p.v0).clamp(max=EQUILIBRIUM_SPEED_RATIO_MAX) ** p.delta
    return (p.s0 + v * p.T) / torch.sqrt(1 - ratio)


def idm_acceleration(gap: Tensor, v_follower: Tensor, v_leader: Tensor, p: IDMParams, coolness: float = 0.0) -> Tensor:
    """IDM acceleration [m/s^2] of followers at ``gap`` [m], speed ``v_follower`` and leader speed ``v_leader``
    [m/s]; with ``coolness`` > 0 (:data:`COOLNESS`), the ACC model's blend with the constant-acceleration
    heuristic (CAH).

    IDM: ``a * (1 - (v / v0)^delta - (s* / s)^2)`` with ``s* = s0 + max(0, v T + v (v - v_leader) / (2 sqrt(a
    b)))``. ACC model: where IDM brakes harder than the CAH deceleration ``a_cah`` (:func:`cah_acceleration`),
    ``(1 - c) a_idm + c (a_cah + b tanh((a_idm - a_cah) / b))``; elsewhere IDM. The blend meets IDM with equal
    value and slope where ``a_idm = a_cah``. Guards: speeds below 0 count as 0, the gap is floored at
    :data:`~editfollower.core.definitions.GAP_FLOOR` before every division, ``v / v0`` is capped at
    :data:`MAX_SPEED_RATIO`, and the result is bounded by :data:`ACCEL_LIMIT`, so every finite input gives a
    finite output. All arguments broadcast; the result has their broadcast shape.
    """
    v = v_follower.clamp_min(0.0)
    approach = v - v_leader.clamp_min(0.0)
    s_star = p.s0 + torch.relu(v * p.T + v * approach / (2.0 * torch.sqrt(p.a * p.b)))
    free = (v / p.v0).clamp(max=MAX_SPEED_RATIO) ** p.delta
    interaction = (s_star / gap.clamp_min(GAP_FLOOR)) ** 2
    a_idm = p.a * (1.0 - free - interaction)
    if coolness > 0.0:
        a_cah = cah_acceleration(gap, v_follower, v_leader)
        blend = (1.0 - coolness) * a_idm + coolness * (a_cah + p.b * torch.tanh((a_idm - a_cah) / p.b))
        a_idm = torch.where(a_idm >= a_cah, a_idm, blend)
    return a_idm.clamp(-ACCEL_LIMIT, ACCEL_LIMIT)


def cah_acceleration(gap: Tensor, v_follower: Tensor, v_leader: Tensor) -> Tensor:
    """The constant-acceleration heuristic [m/s^2] (<= 0): the deceleration that just avoids a collision if the
    leader keeps its speed, ``-max(0, v - v_leader)^2 / (2 s)``. Kesting et al. let the leader's own
    acceleration enter; an observation here holds the leader's speed only, so it is taken as 0.

    Args:
        gap: [m], floored at :data:`~editfollower.core.definitions.GAP_FLOOR`. v_follower, v_leader: [m/s], below 0
            counting as 0. All broadcast.
    """
    closing = torch.relu(v_follower.clamp_min(0.0) - v_leader.clamp_min(0.0))
    return -(closing**2) / (2.0 * gap.clamp_min(GAP_FLOOR))


def spacing_update(gap: Tensor, dv: Tensor, dv_next: Tensor, dt: float) -> Tensor:
    """Trapezoid gap update, paper eq. 2: ``s[t+1] = s[t] + dt (dv[t] + dv[t+1]) / 2``.

    Args:
        gap: (B,) gap at t [m]. dv, dv_next: (B,) ``v_leader - v_follower`` at t and t+1 [m/s]. dt: step [s].
    """
    return gap + dt * 0.5 * (dv + dv_next)


class Policy(Protocol):
    """What :func:`rollout` drives: any model, the IDM, or an ACC controller.

    ``begin`` sees the recorded history and the requested psi and returns the initial recurrent state;
    ``step`` sees one observation of the current (simulated) state and returns an acceleration command.
    """

    def begin(self, history: Tensor, psi: Tensor | None) -> Any:
        """history: (B, H, 4) raw ``[gap, v_leader, v_follower, dv]`` (see Feature); psi: (B,) raw or None."""
        ...

    def step(self, state: Any, observation: Tensor) -> tuple[Tensor, Any]:
        """observation: (B, 4) raw ``[gap, v_leader, v_follower, dv]``; returns ((B,) acceleration [m/s^2], state)."""
        ...


@dataclass(frozen=True)
class Rollout:
    """A closed-loop horizon; every tensor is (B, F), sample k is time t0 + (k + 1) dt.

    Attributes:
        speed: follower speed [m/s]. gap: gap [m]. acceleration: realised follower acceleration [m/s^2].
        command: the policy's acceleration command after the bound [m/s^2].
    """

    speed: Tensor
    gap: Tensor
    acceleration: Tensor
    command: Tensor

    def rows(self, index: slice) -> Rollout:
        """The rollouts of rows ``index`` (a slice of B)."""
        return Rollout(self.speed[index], self.gap[index], self.acceleration[index], self.command[index])


def mean_square_jerk(acceleration: Tensor, mask: Tensor, dt: float) -> Tensor:
    """(B,) mean square jerk [m^2/s^6] of each row of ``acceleration`` (B, F) [m/s^2], ``diff / dt`` over the
    steps whose two samples are both valid in ``mask`` (B, F); 0 for a row without such a step."""
    jerk = torch.diff(acceleration, dim=1) / dt
    valid = (mask[:, 1:] & mask[:, :-1]).to(jerk.dtype)
    return (jerk**2 * valid).sum(1) / valid.sum(1).clamp_min(1.0)


def advance(
    gap: Tensor, v_follower: Tensor, v_leader: Tensor, v_leader_next: Tensor, command: Tensor, dt: float
) -> tuple[Tensor, Tensor, Tensor]:
    """One step of the closed-loop physics: the bounded command, the next speed (never below 0) and the trapezoid
    gap (:func:`spacing_update`).

    Args:
        gap: (B,) gap at t [m]. v_follower, v_leader: (B,) speeds at t [m/s]. v_leader_next: (B,) leader speed
            at t + dt [m/s]. command: (B,) acceleration command [m/s^2]. dt: step [s].

    Returns:
        (command after the :data:`ACCEL_LIMIT` bound [m/s^2], v_follower at t + dt [m/s], gap at t + dt [m]),
        each (B,). Every closed loop (rollouts, the simulator, the reference tests) steps with this function.
    """
    command, v_next = next_speed(v_follower, command, dt)
    return command, v_next, spacing_update(gap, v_leader - v_follower, v_leader_next - v_next, dt)


def next_speed(v_follower: Tensor, command: Tensor, dt: float) -> tuple[Tensor, Tensor]:
    """The speed half of :func:`advance`: (command after the :data:`ACCEL_LIMIT` bound [m/s^2], v_follower at
    t + dt, never below 0 [m/s]), each (B,) from (B,) speeds [m/s] and commands [m/s^2]. For a closed loop whose
    leader is itself simulated (a platoon), whose speed at t + dt :func:`advance` needs first."""
    command = command.clamp(-ACCEL_LIMIT, ACCEL_LIMIT)
    return command, (v_follower + dt * command).clamp_min(0.0)


def rollout(policy: Policy, history: Tensor, leader_speed: Tensor, dt: float, psi: Tensor | None = None) -> Rollout:
    """Drive ``policy`` in closed loop over the horizon with :func:`advance` at every step.

    Args:
        policy: see :class:`Policy`.
        history: (B, H, 4) raw ``[gap, v_leader, v_follower, dv]``; the last row is the state at t0.
        leader_speed: (B, F) recorded leader speed at t0 + dt ... t0 + F dt [m/s].
        dt: step [s].
        psi: (B,) requested discourtesy (raw units), or None for a baseline.

    Returns:
        The simulated horizon. The follower speed never goes below 0; the gap is integrated with
        :func:`spacing_update` from the leader's recorded and the follower's simulated speed. Where the policy's
        class has a fast path registered and fast paths are on (:mod:`editfollower.core.fastpath`), it runs instead:
        its training rollout with gradients, its inference step without (the same numbers to float rounding).
    """
    if torch.is_grad_enabled():
        trained = fastpath.rollout(policy, history, leader_speed, dt, psi)
        if trained is not None:
            return trained
    else:
        fast = fastpath.inference_step(policy, history, psi, leader_speed.shape[1])
        if fast is not None:
            return closed_loop(fast.forward, history, leader_speed, dt)
    state = policy.begin(history, psi)

    def step(k: int, observation: Tensor) -> Tensor:
        nonlocal state
        command, state = policy.step(state, observation)
        return command

    return closed_loop(step, history, leader_speed, dt)


def closed_loop(step: Callable[[int, Tensor], Tensor], history: Tensor, leader_speed: Tensor, dt: float) -> Rollout:
    """The closed loop of :func:`rollout` around ``step(k, observation (B, 4)) -> command (B,)``: every step
    moves the follower with :func:`advance` (fast paths drive their own steps through it too)."""
    gap, v_leader, v = history[:, -1, 0], history[:, -1, 1], history[:, -1, 2]
    v_start = v
    leader = leader_speed.unbind(1)
    speeds, gaps, commands = [], [], []
    for k in range(leader_speed.shape[1]):
        observation = torch.stack([gap, v_leader, v, v_leader - v], dim=-1)
        command, v, gap = advance(gap, v, v_leader, leader[k], step(k, observation), dt)
        v_leader = leader[k]
        speeds.append(v)
        gaps.append(gap)
        commands.append(command)
    speed = torch.stack(speeds, dim=1)
    # realised acceleration from the speeds in one op, not two per step (same numbers)
    acceleration = (speed - torch.cat([v_start.unsqueeze(1), speed[:, :-1]], dim=1)) / dt
    return Rollout(
        speed=speed, gap=torch.stack(gaps, dim=1), acceleration=acceleration, command=torch.stack(commands, 1)
    )


def reference_rollout(
    policy: Policy, history: Tensor, leader_speed: Tensor, dt: float, psi: Tensor | None = None
) -> Rollout:
    """The plain step-by-step closed loop, the definition every faster path is tested against
    (tests/test_physics_speed_equivalence.py): :func:`advance` at every step, the realised acceleration per
    step. Arguments and result as :func:`rollout`."""
    state = policy.begin(history, psi)
    gap, v_leader, v = history[:, -1, 0], history[:, -1, 1], history[:, -1, 2]
    speeds, gaps, accelerations, commands = [], [], [], []
    for k in range(leader_speed.shape[1]):
        observation = torch.stack([gap, v_leader, v, v_leader - v], dim=-1)
        command, state = policy.step(state, observation)
        command, v_next, gap = advance(gap, v, v_leader, leader_speed[:, k], command, dt)
        accelerations.append((v_next - v) / dt)
        v, v_leader = v_next, leader_speed[:, k]
        speeds.append(v)
        gaps.append(gap)
        commands.append(command)
    stack = lambda xs: torch.stack(xs, dim=1)  # noqa: E731
    return Rollout(speed=stack(speeds), gap=stack(gaps), acceleration=stack(accelerations), command=stack(commands))
