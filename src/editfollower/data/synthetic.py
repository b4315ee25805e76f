"""Synthetic car-following populations with a known aggressiveness, made with the project's own physics.

Each driver has an aggressiveness level k in [0, 1] that sets its IDM parameters (calm: long time headway, soft
acceleration, large jam gap; aggressive: short headway, brisk acceleration); it follows a leader whose speed
wanders smoothly (sum of random sines) with occasional braking. Tests and demos use it where the right answer is
known: a model whose psi knob works must order these drivers by their aggressiveness.
"""

from __future__ import annotations

import numpy as np
import torch

from editfollower.core.physics import IDMParams, advance, idm_acceleration, idm_equilibrium_gap
from editfollower.core.types import Event

#: IDM parameters at aggressiveness 0 (calm) and 1 (aggressive); linear in between.
CALM = {"v0": 30.0, "T": 2.2, "a": 0.7, "b": 2.0, "delta": 4.0, "s0": 3.5}
AGGRESSIVE = {"v0": 34.0, "T": 0.8, "a": 2.5, "b": 1.2, "delta": 4.0, "s0": 1.5}


def driver_params(aggressiveness: np.ndarray) -> IDMParams:
    """IDM parameters of drivers with aggressiveness (N,) in [0, 1], each a (N,) float64 tensor."""
    k = torch.as_tensor(np.asarray(aggressiveness, dtype=np.float64))
    return IDMParams(**{name: CALM[name] + k * (AGGRESSIVE[name] - CALM[name]) for name in CALM})


def leader_profiles(n: int, steps: int, dt: float, rng: np.random.Generator) -> np.ndarray:
    """(n, steps) leader speeds [m/s]: a random mean 12-28 m/s, three random sines, one braking episode."""
    t = np.arange(steps) * dt
    mean = rng.uniform(12, 28, size=(n, 1))
    speed = np.repeat(mean, steps, axis=1)
    for _ in range(3):
        amplitude = rng.uniform(0.5, 3.0, size=(n, 1))
        period = rng.uniform(6, 30, size=(n, 1))  # [s]
        phase = rng.uniform(0, 2 * np.pi, size=(n, 1))
        speed = speed + amplitude * np.sin(2 * np.pi * t / period + phase)
    brake_start = rng.uniform(0.2, 0.7, size=(n, 1)) * t[-1]
    brake = rng.uniform(2, 6, size=(n, 1)) * np.exp(-(((t - brake_start) / 2.5) ** 2))
    return np.clip(speed - brake, 0.0, None)


def idm_population(
    n_drivers: int = 64,
    *,
    duration_s: float = 30.0,
    dt: float = 0.1,
    seed: int = 0,
    noise: float = 0.0,
) -> tuple[list[Event], np.ndarray]:
    """Events of IDM drivers with random aggressiveness behind random leaders.

    Args:
        n_drivers: events (one per driver; each driver is its own recording, so the split groups them).
        duration_s: event length [s]. dt: step [s]. seed: everything random.
        noise: std of Gaussian noise added to the recorded follower speed [m/s] (0: clean).

    Returns:
        (events, aggressiveness (n_drivers,) in [0, 1]).
    """
    rng = np.random.default_rng(seed)
    steps = round(duration_s / dt)
    k = rng.uniform(0, 1, size=n_drivers)
    p = driver_params(k)
    leader = leader_profiles(n_drivers, steps, dt, rng)
    # start every follower at its own equilibrium gap behind the leader's first speed
    v_follower = torch.as_tensor(leader[:, 0])
    gap = idm_equilibrium_gap(v_follower, p)
    gaps, speeds = [gap], [v_follower]
    v_leader = torch.as_tensor(leader)
    for i in range(1, steps):
        acc = idm_acceleration(gap, v_follower, v_leader[:, i - 1], p)
        _, v_follower, gap = advance(gap, v_follower, v_leader[:, i - 1], v_leader[:, i], acc, dt)
        gaps.append(gap)
        speeds.append(v_follower)
    gap_arr = torch.stack(gaps, 1).numpy()
    speed_arr = torch.stack(speeds, 1).numpy()
    if noise:
        speed_arr = np.clip(speed_arr + rng.normal(0, noise, speed_arr.shape), 0, None)
    events = [
        Event(
            event_id=f"synthetic/driver-{i}/{i}-L{i}/0",
            source="synthetic",
            recording=f"driver-{i}",
            follower_id=str(i),
            leader_id=f"L{i}",
            dt=dt,
            t0=0.0,
            gap=gap_arr[i],
            v_follower=speed_arr[i],
            v_leader=leader[i],
            follower_length=4.5,
            leader_length=4.5,
            follower_class="Car",
            leader_class="Car",
        )
        for i in range(n_drivers)
    ]
    return events, k
