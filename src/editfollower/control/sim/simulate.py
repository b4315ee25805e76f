"""Batched closed-loop simulation: many followers (each its own discourtesy) behind a lead profile, or platoons.

Every vehicle is driven by one :class:`~editfollower.control.follower.Follower` (batched: N vehicles in one model call)
and moved by the project's physics, :func:`~editfollower.core.physics.advance` (the bounded command, the speed and the
trapezoid gap), the step training's closed loop takes; in a platoon, :func:`~editfollower.core.physics.next_speed`
first gives each vehicle's leader its speed at the next step. Only a wreck (below) leaves advance: it stops within
one step, so its gap is the same trapezoid (:func:`~editfollower.core.physics.spacing_update`) to speed 0.

- **Layout**: G groups (one per psi factor) of P vehicles. P = 1: independent followers, each behind its own
  copy of the lead profile. P > 1: platoons, vehicle p of a group follows vehicle p - 1, the first follows the
  profile; all vehicles update synchronously from the state at t.
- **Start at equilibrium**: every vehicle starts at the lead's first speed and an IDM-like gap
  ``s0 + T v`` (typical IDM values), then a warm-up of ``warmup_s`` (default 60 s) behind a leader holding that
  speed lets each settle at its own equilibrium gap under its own model and psi; the recorded run starts from
  the warm-up's end state (recurrent state, rolling history and jerk state included; the filter's counts are
  zeroed). A platoon settles much more slowly from a guess (each vehicle passes its transient on to the next),
  so platoons first find each group's gap with one follower per group (a warm-up of the same length), then
  start every vehicle of the group at that gap for the platoon's own warm-up. :attr:`SimResult.warmup_drift`
  reports how much each gap still moved in the warm-up's last 5 s.
- **Collisions**: a vehicle whose gap reaches 0 has crashed; it stops at once and stays stopped (its followers
  in a platoon see a stopped obstacle). The row of the crash records its gap (<= 0); later rows record NaN gap,
  time gap and acceleration, speed 0, and ``collided``; its controller sees the gap clipped at 0 (its output is
  no longer used). A crash during the warm-up shows as ``collided`` from the first row.
- **Far leaders**: a follower left more than :data:`~editfollower.control.follower.MAX_GAP` behind its leader observes
  that gap (beyond it the follower refuses an observation); a vehicle simulated faster than
  :data:`~editfollower.control.follower.MAX_SPEED` stops the run with the follower's
  :class:`~editfollower.control.follower.ObservationError`, its step and time named.
- **Size**: at most :data:`MAX_PLATOON` vehicles per group and :data:`MAX_VEHICLES` in all, refused with an
  :class:`~editfollower.core.errors.EditFollowerError` before any work; runs of :data:`PROGRESS_MIN_VEHICLE_STEPS`
  vehicle-steps and more show a progress bar (``progress=False``: never).
- **String stability**: :func:`string_stability` gives, per vehicle, the ratio of its speed variation (std over
  time, or max |v - mean v|) to that of the vehicle ahead (the lead profile for the first); below 1 the
  oscillation is damped along the platoon.

The outputs (trajectories as Parquet, figures, a JSON summary) and the ``editfollower simulate`` verb
(:func:`~editfollower.control.sim.simulate_output.simulate_command`) are in
:mod:`editfollower.control.sim.simulate_output`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
import torch
from tqdm.auto import tqdm

from editfollower.control.follower import MAX_GAP, MAX_SPEED, Follower, ObservationError
from editfollower.control.safety import CONSTRAINTS, SafetyConfig
from editfollower.control.sim.profiles import LeadProfile, constant
from editfollower.core.definitions import time_gap
from editfollower.core.errors import EditFollowerError
from editfollower.core.physics import IDM_DEFAULTS, advance, next_speed, spacing_update

#: [s] the warm-up behind a steady leader before a recorded run: the simulator's default, its verb's and the
#: tuning page's (long enough for slow models to settle; the warm-up drift reports what is left).
WARMUP_S = 60.0
DRIFT_WINDOW_S = 5.0  # [s] the end of the warm-up over which the gap drift is measured
#: Most vehicles per group (psi factor) in a platoon: every vehicle waits on the one ahead, so a longer line
#: mostly simulates its own start-up wave.
MAX_PLATOON = 1000
#: Most vehicles in one simulation (groups x platoon). Memory and time grow with it: the run and its outputs (the
#: (N, T) arrays, the Parquet rows) take about 200 bytes per vehicle and step, 2.4 GB for this many vehicles
#: over a 120 s run at 10 Hz.
MAX_VEHICLES = 10_000
#: Runs of at least this many vehicle-steps (warm-ups included) show a progress bar.
PROGRESS_MIN_VEHICLE_STEPS = 1_000_000


@dataclass(frozen=True)
class SimResult:
    """A simulated run: N vehicles (G groups x P positions), T steps at ``dt``; row k is the state at t_k.

    Attributes:
        model: display name of the model. metric: its psi metric (None: baseline). profile: the lead profile.
        dt: step [s]. safety: the filter's numbers (None: off).
        psi: (N,) requested discourtesy, raw units (NaN: baseline). psi_factor: (N,) as a multiple of the
            training median (NaN: baseline). group: (N,) group (psi factor) index. position: (N,) place in the
            platoon, 0 behind the lead profile.
        gap: (N, T) gap [m]. speed: (N, T) speed [m/s]. lead_speed: (N, T) the leader's speed [m/s].
        acceleration: (N, T) realised acceleration over [t_k, t_k+1] [m/s^2] (NaN once crashed).
        command: (N, T) filtered command [m/s^2]. intervened: (N, T) bool, the filter changed the command.
        collided: (N, T) bool, the vehicle has crashed by t_k.
        interventions: constraint -> (N,) steps the filter applied it in the recorded run.
        warmup_drift: (N,) gap change over the last 5 s of the warm-up [m] (NaN without a warm-up).
    """

    model: str
    metric: str | None
    profile: LeadProfile
    dt: float
    safety: SafetyConfig | None
    psi: np.ndarray
    psi_factor: np.ndarray
    group: np.ndarray
    position: np.ndarray
    gap: np.ndarray
    speed: np.ndarray
    lead_speed: np.ndarray
    acceleration: np.ndarray
    command: np.ndarray
    intervened: np.ndarray
    collided: np.ndarray
    interventions: dict[str, np.ndarray]
    warmup_drift: np.ndarray

    @property
    def n_vehicles(self) -> int:
        """N."""
        return self.gap.shape[0]

    @property
    def platoon_size(self) -> int:
        """P (1: independent followers)."""
        return int(self.position.max()) + 1

    @property
    def time_s(self) -> np.ndarray:
        """(T,) time of each row [s], 0 at the end of the warm-up."""
        return np.arange(self.gap.shape[1]) * self.dt

    @property
    def time_gap(self) -> np.ndarray:
        """(N, T) time gap gap / speed [s] (:func:`~editfollower.core.definitions.time_gap`); NaN where the speed is
        not above :data:`~editfollower.core.definitions.MIN_SPEED_FOR_TIME_GAP`, and after a crash (NaN gap)."""
        return time_gap(self.gap, self.speed)

    @property
    def collisions(self) -> np.ndarray:
        """(N,) bool: did the vehicle crash during the recorded run."""
        return self.collided[:, -1].copy()

    def to_frame(self) -> pd.DataFrame:
        """One row per vehicle x time (vehicle-major): the Parquet columns."""
        n, t = self.gap.shape
        repeat = lambda x: np.repeat(x, t)  # noqa: E731
        return pd.DataFrame(
            {
                "time_s": np.tile(self.time_s, n),
                "vehicle": repeat(np.arange(n)),
                "group": repeat(self.group),
                "position": repeat(self.position),
                "psi": repeat(self.psi),
                "psi_factor": repeat(self.psi_factor),
                "gap_m": self.gap.reshape(-1),
                "speed_mps": self.speed.reshape(-1),
                "lead_speed_mps": self.lead_speed.reshape(-1),
                "acceleration_mps2": self.acceleration.reshape(-1),
                "command_mps2": self.command.reshape(-1),
                "time_gap_s": self.time_gap.reshape(-1),
                "filter_intervened": self.intervened.reshape(-1),
                "collided": self.collided.reshape(-1),
            }
        )


def initial_gap(speed: float) -> float:
    """Starting gap of the warm-up [m]: ``s0 + T v`` with typical IDM values (2 m + 1.5 s x speed)."""
    return IDM_DEFAULTS["s0"] + IDM_DEFAULTS["T"] * speed


def check_fleet(groups: int, platoon_size: int) -> int:
    """N = ``groups`` x ``platoon_size`` vehicles, checked before any work: at least one group and one vehicle
    per group, at most :data:`MAX_PLATOON` per group and :data:`MAX_VEHICLES` in all.

    Raises:
        EditFollowerError: a count out of these bounds, or a platoon size that is not a whole number.
    """
    if platoon_size != int(platoon_size) or not 1 <= platoon_size <= MAX_PLATOON:
        raise EditFollowerError(f"platoon_size must be a whole number from 1 to {MAX_PLATOON}, got {platoon_size}")
    if groups < 1:
        raise EditFollowerError("simulate needs at least one psi factor")
    n = int(groups) * int(platoon_size)
    if n > MAX_VEHICLES:
        raise EditFollowerError(
            f"{groups} psi factors x platoons of {platoon_size} = {n} vehicles; simulate drives at most {MAX_VEHICLES}"
        )
    return n


def simulate(
    follower: Follower,
    profile: LeadProfile,
    *,
    factors: Sequence[float] | None = None,
    platoon_size: int = 1,
    warmup_s: float = WARMUP_S,
    progress: bool = True,
) -> SimResult:
    """Drive ``follower`` behind ``profile``: one group of ``platoon_size`` vehicles per psi factor.

    Args:
        follower: the controller (its dt must equal the profile's); it is reset, and its psi set per vehicle.
        profile: the lead vehicle.
        factors: psi factors of the training median, one group each; None: one group at the follower's current
            psi (a baseline model accepts only None).
        platoon_size: P vehicles per group; 1 for independent followers, > 1 for platoons (see
            :func:`check_fleet` for the bounds).
        warmup_s: warm-up behind a steady leader at the profile's first speed [s] (0: start at ``s0 + T v``).
        progress: show a progress bar on runs of :data:`PROGRESS_MIN_VEHICLE_STEPS` vehicle-steps or more.

    Returns:
        The recorded run (the warm-up is not recorded).
    """
    if not math.isclose(follower.dt, profile.dt, rel_tol=1e-9):
        raise EditFollowerError(f"profile dt {profile.dt:g} s differs from the model's {follower.dt:g} s")
    if not (warmup_s >= 0 and math.isfinite(warmup_s)):
        raise EditFollowerError(f"warmup_s must be >= 0 seconds, got {warmup_s}")
    if profile.speed.max() > MAX_SPEED:
        raise EditFollowerError(f"lead profile {profile.name}: a speed above the follower's {MAX_SPEED:g} m/s")
    g = 1 if factors is None else len(factors)
    n, p = check_fleet(g, platoon_size), int(platoon_size)
    per_vehicle = None if factors is None else np.asarray(factors, dtype=np.float64)
    v0 = float(profile.speed[0])
    warmup_steps = round(warmup_s / profile.dt)
    total = warmup_steps * (2 if p > 1 else 1) + profile.n_steps  # steps of the warm-ups and the recorded run
    quiet = not progress or n * total < PROGRESS_MIN_VEHICLE_STEPS
    start_gap = np.full(g, initial_gap(v0))
    bar = tqdm(total=total, desc=f"simulate {n} vehicles", unit="step", disable=quiet, leave=False)
    with bar:
        if p > 1 and warmup_steps:
            start_gap = _settled_gaps(follower, per_vehicle, start_gap, v0, profile.dt, warmup_steps, bar)
        follower.reset()
        if per_vehicle is not None:
            follower.set_discourtesy(factor=np.repeat(per_vehicle, p))
        psi = np.broadcast_to(follower.psi, (n,)).copy()
        psi_factor = np.broadcast_to(follower.psi_factor, (n,)).copy()
        state = _State(gap=np.repeat(start_gap, p), speed=np.full(n, v0), crashed=np.zeros(n, dtype=bool))
        drift = np.full(n, np.nan)
        if warmup_steps:
            drift = _warm_up(follower, state, g, p, v0, profile.dt, warmup_steps, bar)
        record = _Record.empty(profile.n_steps, n)
        _run(follower, profile, state, g, p, steps=profile.n_steps, record=record, bar=bar)
    return SimResult(
        model=follower.name,
        metric=follower.metric,
        profile=profile,
        dt=profile.dt,
        safety=None if follower.filter is None else follower.filter.config,
        psi=psi,
        psi_factor=psi_factor,
        group=np.repeat(np.arange(g), p),
        position=np.tile(np.arange(p), g),
        gap=record.gap.T.copy(),
        speed=record.speed.T.copy(),
        lead_speed=record.lead.T.copy(),
        acceleration=record.acceleration.T.copy(),
        command=record.command.T.copy(),
        intervened=record.intervened.T.copy(),
        collided=record.collided.T.copy(),
        interventions=follower.interventions or {name: np.zeros(n, dtype=np.int64) for name in CONSTRAINTS},
        warmup_drift=drift,
    )


def _settled_gaps(
    follower: Follower,
    factors: np.ndarray | None,
    start_gap: np.ndarray,
    v0: float,
    dt: float,
    steps: int,
    bar: Any,
) -> np.ndarray:
    """(G,) each group's gap [m] after ``steps`` steps of one follower per group behind a leader steady at ``v0``
    [m/s] from ``start_gap`` (a crashed one keeps its start): a platoon settles slowly from a guess, since each
    vehicle passes its transient on to the next, so it starts from these."""
    g = len(start_gap)
    follower.reset()
    if factors is not None:
        follower.set_discourtesy(factor=factors)
    single = _State(gap=start_gap.copy(), speed=np.full(g, v0), crashed=np.zeros(g, dtype=bool))
    steady = constant(dt, speed=v0, duration_s=steps * dt)
    _run(follower, steady, single, g, 1, steps=steps, record=None, bar=bar)
    return np.where(single.crashed, start_gap, single.gap)


def _warm_up(
    follower: Follower, state: _State, groups: int, size: int, v0: float, dt: float, steps: int, bar: Any
) -> np.ndarray:
    """Drive ``state`` ``steps`` steps behind a leader steady at ``v0`` [m/s], then zero the filter's counts;
    returns the (N,) gap drift over the last :data:`DRIFT_WINDOW_S` [m]."""
    steady = constant(dt, speed=v0, duration_s=(steps + 1) * dt)
    back = min(steps, round(DRIFT_WINDOW_S / dt))
    gaps = _run(follower, steady, state, groups, size, steps=steps, record=None, gap_history=back, bar=bar)
    if follower.filter is not None:
        follower.filter.reset_counts()
    return state.gap - gaps


@dataclass
class _State:
    """The simulated vehicles now: (N,) gap [m], speed [m/s], crashed."""

    gap: np.ndarray
    speed: np.ndarray
    crashed: np.ndarray


@dataclass
class _Record:
    """(T, N) buffers of a run, time-major (each step writes one contiguous row)."""

    gap: np.ndarray
    speed: np.ndarray
    lead: np.ndarray
    acceleration: np.ndarray
    command: np.ndarray
    intervened: np.ndarray
    collided: np.ndarray

    @classmethod
    def empty(cls, t: int, n: int) -> _Record:
        floats = [np.empty((t, n)) for _ in range(5)]
        return cls(*floats, np.zeros((t, n), dtype=bool), np.zeros((t, n), dtype=bool))


def _run(
    follower: Follower,
    profile: LeadProfile,
    state: _State,
    groups: int,
    size: int,
    *,
    steps: int,
    record: _Record | None,
    gap_history: int = 0,
    bar: Any = None,
) -> np.ndarray | None:
    """Advance ``state`` by ``steps`` steps behind ``profile`` (its speed held after its end); fill ``record``;
    advance the progress ``bar`` (a tqdm) by one per step.

    Returns the gaps ``gap_history`` steps before the end (for the warm-up drift), if asked for.
    """
    dt = profile.dt
    lead_profile = np.append(profile.speed, profile.speed[-1])  # speed at t_(k+1) for the last step
    scale = profile.gap_scale
    first = torch.arange(groups) * size  # vehicles right behind the profile
    gap = torch.from_numpy(state.gap.copy())
    v_follower = torch.from_numpy(state.speed.copy())
    crashed = state.crashed.copy()
    wreck = crashed.copy()  # crashed before this step's gap (whose gap at the crash itself is still recorded)
    remembered = None
    leaders = np.empty((groups, size))  # each vehicle's leader speed [m/s], laid out as (group, position)
    for k in range(steps):
        if k < len(scale) and scale[k] != 1.0:  # a cut-in: the first follower's gap jumps
            gap[first] *= float(scale[k])
            crashed[first.numpy()] |= gap.numpy()[first.numpy()] <= 0
        gap_np, v_np = gap.numpy(), v_follower.numpy()
        # the leader of each vehicle: the profile for the first of a group, the vehicle ahead for the rest
        leaders[:, 0] = lead_profile[k]
        leaders[:, 1:] = v_np.reshape(groups, size)[:, :-1]
        v_leader_np = leaders.reshape(-1).copy()
        # a wreck sees the gap clipped at 0, a follower left beyond the follower's range sees MAX_GAP
        observed = np.clip(gap_np, 0.0, MAX_GAP) if crashed.any() or gap_np.max() > MAX_GAP else gap_np
        try:
            command = follower.step(observed, v_np, v_leader_np)
        except ObservationError as error:  # a vehicle beyond MAX_SPEED: the state is no longer plausible
            raise ObservationError(f"simulation step {k} ({k * dt:g} s of {profile.name}): {error}") from None
        command = np.asarray(command, dtype=np.float64).reshape(-1)
        v_leader, command_in = torch.from_numpy(v_leader_np), torch.from_numpy(command)
        wrecked = torch.from_numpy(crashed) if crashed.any() else None
        # a platoon vehicle's leader at t_(k+1) is the vehicle ahead at its next speed (0 for a wreck, which stops
        # where it is): those speeds first, then every vehicle's step
        if size > 1:
            _, v_ahead = next_speed(v_follower, command_in, dt)
            if wrecked is not None:
                v_ahead[wrecked] = 0.0
            leaders[:, 1:] = v_ahead.numpy().reshape(groups, size)[:, :-1]
        leaders[:, 0] = lead_profile[k + 1]
        v_leader_next = torch.from_numpy(leaders.reshape(-1).copy())
        command_t, v_next, gap_next = advance(gap, v_follower, v_leader, v_leader_next, command_in, dt)
        if wrecked is not None:  # a wreck stops within the step, harder than any bounded command
            v_next[wrecked] = 0.0
            wreck_gap = spacing_update(gap, v_leader - v_follower, v_leader_next - v_next, dt)  # the same trapezoid
            gap_next = torch.where(wrecked, wreck_gap, gap_next)
        if record is not None:
            record.gap[k] = np.where(wreck, np.nan, gap_np)  # a wreck's gap to a leader driving on means nothing
            record.speed[k], record.lead[k] = v_np, v_leader_np
            accel = (v_next.numpy() - v_np) / dt
            accel[crashed] = np.nan
            record.acceleration[k], record.command[k] = accel, command_t.numpy()
            if follower.filter is not None:
                record.intervened[k] = follower.filter.last_intervened & ~crashed
            record.collided[k] = crashed
        wreck = crashed.copy()
        crashed |= gap_next.numpy() <= 0
        gap, v_follower = gap_next, v_next
        if gap_history and k == steps - 1 - gap_history:
            remembered = gap.numpy().copy()
        if bar is not None:
            bar.update()
    state.gap, state.speed, state.crashed = gap.numpy().copy(), v_follower.numpy().copy(), crashed
    if gap_history:
        return state.gap if remembered is None else remembered
    return None


# -- string stability ---------------------------------------------------------------------------------------


def amplification(speeds: np.ndarray, measure: str = "std") -> np.ndarray:
    """Speed-oscillation amplification along a chain of vehicles.

    Args:
        speeds: (P + 1, T) speeds [m/s], row 0 the lead, row i the i-th follower.
        measure: ``std`` (standard deviation over time) or ``max_dev`` (max |v - mean v|).

    Returns:
        (P,) ratio of row i's measure to row i-1's, i = 1 ... P; NaN where the row ahead does not vary.
    """
    if measure == "std":
        spread = speeds.std(axis=1)
    elif measure == "max_dev":
        spread = np.abs(speeds - speeds.mean(axis=1, keepdims=True)).max(axis=1)
    else:
        raise EditFollowerError(f"unknown string-stability measure {measure!r}; use 'std' or 'max_dev'")
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(spread[:-1] > 1e-9, spread[1:] / spread[:-1], np.nan)


def string_stability(result: SimResult, measure: str = "std", skip_s: float | None = None) -> np.ndarray:
    """(G, P) amplification of each platoon vehicle over the one ahead (see :func:`amplification`).

    ``skip_s``: seconds at the start left out, while the excitation's onset travels down the platoon
    (default: the first quarter of the run).
    """
    g, p = int(result.group.max()) + 1, result.platoon_size
    t = result.gap.shape[1]
    skip = t // 4 if skip_s is None else min(round(skip_s / result.dt), t - 2)
    speeds = result.speed.reshape(g, p, -1)[:, :, skip:]
    out = np.empty((g, p))
    for i in range(g):
        out[i] = amplification(np.vstack([result.profile.speed[None, skip:], speeds[i]]), measure)
    return out
