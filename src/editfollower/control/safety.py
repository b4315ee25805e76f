"""The safety filter: acceleration, jerk and safe-speed bounds on a controller's command, for N vehicles.

:class:`~editfollower.control.follower.Follower` applies it (on by default, :class:`SafetyConfig` for its numbers) to
the
model's command, in this order:

0. a NaN or infinite model command (a model fault) becomes ``-max_braking``, shaped by 2 and 3: a stop;
1. acceleration bounds ``[-max_braking, max_acceleration]``;
2. jerk bound ``|a_t - a_(t-1)| <= max_jerk * dt`` (comfort; it never holds back braking that 3 asks for);
3. safe speed (Gipps-type): the speed the command reaches at the next step must let the follower stop behind a
   leader that brakes at ``leader_max_braking`` from now on, braking itself from the next step (a reaction time
   of one step), with ``standstill_gap`` to spare. See :func:`safe_speed`. If even full braking cannot reach
   that speed (the state handed in was already unsafe, e.g. a cut-in), the command is ``-max_braking``.

Invariant (tested): starting from a state that satisfies 3, with the leader's deceleration at most
``leader_max_braking``, the gap never falls below ``standstill_gap``, whatever the model commands. The filter
counts its interventions per vehicle and constraint (:data:`CONSTRAINTS`, :attr:`SafetyFilter.counts`).

The bound is a last line of defence, not a following policy: with the ego braking as hard as the leader (the
defaults, 8 m/s^2 each) the worst case needs little more than ``v dt + standstill_gap`` (about 4 m at 30 m/s).
A smaller ``max_braking`` than ``leader_max_braking`` (a wet road, a heavy vehicle) asks for
``v^2 / (2 b) - v_leader^2 / (2 B)`` more.

The arithmetic is written once over a few elementwise functions, for (N,) numpy arrays (the batched path) and for
plain floats (the batch-1 path, where numpy's per-call cost on a 1-element array would dominate a step).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from editfollower.core.errors import EditFollowerError
from editfollower.core.physics import ACCEL_LIMIT, spacing_update

#: Constraint names of :attr:`SafetyFilter.counts`, in the order the filter applies them.
CONSTRAINTS: tuple[str, ...] = ("non_finite", "acceleration", "jerk", "safe_speed", "infeasible")
ROUNDING = 1e-6  # [m/s^2] a safe-speed bound this far below -max_braking still counts as feasible
GAP_ROUNDING = 1e-9  # [m] a stop this far into the standstill reserve still counts as standing still safely
#: The scalar types the batch-1 float path takes (anything else goes through numpy).
FLOAT_TYPES: tuple[type, ...] = (float, int, np.float64, np.float32)


@dataclass(frozen=True)
class SafetyConfig:
    """Numbers of the safety filter.

    Attributes:
        max_acceleration: upper bound of the command [m/s^2].
        max_braking: the ego's own maximum braking, the command's lower bound is ``-max_braking`` [m/s^2]
            (at most the physics' :data:`~editfollower.core.physics.ACCEL_LIMIT`, what the vehicle can do).
        max_jerk: bound on the change of the command per second [m/s^3] (``inf``: none).
        leader_max_braking: the leader's deceleration the safe speed guards against [m/s^2].
        standstill_gap: gap the follower keeps in reserve after a worst-case stop [m].
    """

    max_acceleration: float = 3.0
    max_braking: float = 8.0
    max_jerk: float = 10.0
    leader_max_braking: float = 8.0
    standstill_gap: float = 1.0

    def __post_init__(self) -> None:
        for name in ("max_acceleration", "max_braking", "max_jerk", "leader_max_braking"):
            value = getattr(self, name)
            if not value > 0:
                raise EditFollowerError(f"safety filter: {name} must be positive, got {value}")
        if self.max_braking > ACCEL_LIMIT:
            raise EditFollowerError(
                f"safety filter: max_braking {self.max_braking} exceeds the vehicle's limit {ACCEL_LIMIT} m/s^2"
            )
        if not (self.standstill_gap >= 0 and math.isfinite(self.standstill_gap)):
            raise EditFollowerError(f"safety filter: standstill_gap must be >= 0, got {self.standstill_gap}")


@dataclass(frozen=True)
class _Ops:
    """The few elementwise functions the filter needs, for numpy arrays or for plain floats: one formula serves
    the batched path and the batch-1 path (numpy's per-call cost on a 1-element array would dominate a step)."""

    clip: Any
    minimum: Any
    maximum: Any
    sqrt: Any
    where: Any
    non_finite: Any


_ARRAY_OPS = _Ops(np.clip, np.minimum, np.maximum, np.sqrt, np.where, lambda x: ~np.isfinite(x))
_FLOAT_OPS = _Ops(
    lambda x, lo, hi: min(max(x, lo), hi),
    min,
    max,
    math.sqrt,
    lambda condition, a, b: a if condition else b,
    lambda x: not math.isfinite(x),
)


def safe_speed(gap: Any, v_follower: Any, v_leader: Any, dt: float, config: SafetyConfig) -> Any:
    """Highest speed [m/s] the follower may reach at the next step: (N,) from (N,) numpy arrays of gap [m],
    follower and leader speed [m/s], or a float from plain floats (the batch-1 path, the same arithmetic).

    Worst case: from now on the leader brakes at ``B = leader_max_braking`` to a stop; the follower holds this
    step's command for one step (reaction time ``dt``), then brakes at ``b = min(max_braking, B)``. Planning
    with ``b <= B`` puts the smallest gap of the worst case at the next step or at the follower's stop, so two
    conditions on the next speed ``v'`` suffice (``v = v_follower``):

    - stop: ``dt (v + v') / 2 + v'^2 / (2 b) + b dt^2 / 8 <= gap - s_min + v_leader^2 / (2 B)``, the follower's
      distance (this step, then braking; ``b dt^2 / 8`` bounds what the trapezoid adds at the final stop) within
      the leader's braking distance;
    - next step: the gap at the next step, :func:`~editfollower.core.physics.spacing_update` with the leader at
      ``max(v_leader - B dt, 0)``, is at least ``s_min``.

    The distances are those of the simulator's trapezoid gap update, so the bound holds for it exactly, and it
    is recursive: a state that meets it leaves braking at ``b`` as a command that meets it at the next step.
    A negative result means no speed is safe (the state was already unsafe); 0 means only standing still is.
    """
    scalars = type(gap) in FLOAT_TYPES and type(v_follower) in FLOAT_TYPES and type(v_leader) in FLOAT_TYPES
    ops = _FLOAT_OPS if scalars else _ARRAY_OPS
    return _safe_speed(gap, v_follower, v_leader, dt, config, ops)


def _safe_speed(gap: Any, v_follower: Any, v_leader: Any, dt: float, config: SafetyConfig, ops: _Ops) -> Any:
    """:func:`safe_speed` with the elementwise functions ``ops`` (numpy arrays or plain floats)."""
    b_lead = config.leader_max_braking
    b = min(config.max_braking, b_lead)
    margin = gap - config.standstill_gap
    reserve = margin + v_leader * v_leader / (2.0 * b_lead) - 0.5 * dt * v_follower - b * dt * dt / 8.0
    half = 0.5 * b * dt
    # standing still at the next step is safe if this step's distance alone fits (no final-stop rounding then);
    # a follower the filter stopped exactly on the reserve lands there only up to float rounding
    still = ops.where(reserve + b * dt * dt / 8.0 >= -GAP_ROUNDING, 0.0, -1.0)
    stop = ops.where(reserve >= 0, ops.sqrt(half * half + 2.0 * b * ops.maximum(reserve, 0.0)) - half, still)
    # the next gap is affine in v' with slope -dt / 2, so the gap above s_min if v' were 0 (the trapezoid from the
    # margin), over dt / 2, is the fastest v' that keeps s_min
    leader_next = ops.maximum(v_leader - b_lead * dt, 0.0)
    next_step = spacing_update(margin, v_leader - v_follower, leader_next, dt) / (0.5 * dt)
    return ops.minimum(stop, next_step)


def _filter(
    command: Any, previous: Any, gap: Any, v_follower: Any, v_leader: Any, dt: float, c: SafetyConfig, ops: _Ops
) -> tuple[Any, tuple[Any, Any, Any, Any, Any]]:
    """The filter's arithmetic: (filtered command, hits per constraint in :data:`CONSTRAINTS` order).

    ``previous`` is the last filtered command, or None at the first step (no jerk bound then). Finite for finite
    gap and speeds (the follower's accepted observations) whatever the command, NaN and infinity included.
    """
    non_finite = ops.non_finite(command)
    command = ops.where(non_finite, -c.max_braking, command)  # a model fault: brake, shaped by jerk and safe speed
    out = ops.clip(command, -c.max_braking, c.max_acceleration)
    hit_accel = out != command
    hit_jerk: Any = False
    if previous is not None and math.isfinite(c.max_jerk):
        step = c.max_jerk * dt
        limited = ops.clip(out, previous - step, previous + step)
        hit_jerk = limited != out
        out = limited
    bound = (_safe_speed(gap, v_follower, v_leader, dt, c, ops) - v_follower) / dt  # highest safe command
    # even full braking is not enough (beyond float rounding: a follower braking fully on the bound is fine)
    infeasible = bound < -c.max_braking - ROUNDING
    hit_safe = (out > bound) & (bound >= -c.max_braking - ROUNDING)
    out = ops.maximum(ops.minimum(out, bound), -c.max_braking)
    return out, (non_finite, hit_accel, hit_jerk, hit_safe, infeasible)


class SafetyFilter:
    """Acceleration, jerk and safe-speed limits on a batch of commands (see the module docstring).

    Keeps the previous command of each vehicle (for the jerk bound) and counts interventions per vehicle.

    Attributes:
        counts: constraint (:data:`CONSTRAINTS`) -> (N,) number of steps it changed the command.
        last_intervened: (N,) bool, whether the last call changed each command.
    """

    def __init__(self, config: SafetyConfig, dt: float) -> None:
        self.config = config
        self.dt = float(dt)
        self.reset(0)

    def reset(self, n: int) -> None:
        """Forget the previous commands and zero the counts, for ``n`` vehicles."""
        self.previous = np.zeros(n)  # (N,) last filtered command [m/s^2]
        self.started = False  # is there a previous command
        self.counts = {name: np.zeros(n, dtype=np.int64) for name in CONSTRAINTS}
        self.last_intervened = np.zeros(n, dtype=bool)

    def reset_counts(self) -> None:
        """Zero the intervention counts (the jerk state is kept; e.g. after a warm-up)."""
        for count in self.counts.values():
            count[:] = 0

    def __call__(
        self, gap: np.ndarray, v_follower: np.ndarray, v_leader: np.ndarray, command: np.ndarray
    ) -> np.ndarray:
        """Filtered (N,) command [m/s^2] for (N,) gap [m], follower and leader speed [m/s] and model command
        [m/s^2]."""
        previous = self.previous if self.started else None
        out, hits = _filter(command, previous, gap, v_follower, v_leader, self.dt, self.config, _ARRAY_OPS)
        for name, hit in zip(CONSTRAINTS, hits, strict=True):
            self.counts[name] += hit
        self.last_intervened = hits[0] | hits[1] | hits[2] | hits[3] | hits[4]
        self.previous, self.started = out.copy(), True
        return out

    def one(self, gap: float, v_follower: float, v_leader: float, command: float) -> float:
        """:meth:`__call__` for one vehicle with plain floats (the same arithmetic, without numpy's overhead)."""
        previous = float(self.previous[0]) if self.started else None
        out, hits = _filter(command, previous, gap, v_follower, v_leader, self.dt, self.config, _FLOAT_OPS)
        for name, hit in zip(CONSTRAINTS, hits, strict=True):
            if hit:
                self.counts[name][0] += 1
        self.last_intervened[0] = hits[0] or hits[1] or hits[2] or hits[3] or hits[4]
        self.previous[0], self.started = out, True
        return out
