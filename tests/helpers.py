"""Small builders shared by tests."""

from __future__ import annotations

import numpy as np

from editfollower.core.types import Event


def make_event(
    event_id: str = "test/rec/1-2/0",
    *,
    n: int = 160,
    dt: float = 0.1,
    recording: str = "rec",
    follower: str = "1",
    source: str = "test",
    seed: int = 0,
) -> Event:
    """A plausible synthetic event: a follower tracking a leader whose speed wanders around 20 m/s."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    v_leader = 20 + 2 * np.sin(0.3 * t + rng.uniform(0, 6)) + rng.normal(0, 0.05, n)
    v_follower = np.concatenate([[v_leader[0]], v_leader[:-1]]) + rng.normal(0, 0.05, n)
    gap = 30 + np.cumsum((v_leader - v_follower) * dt)
    return Event(
        event_id=event_id,
        source=source,
        recording=recording,
        follower_id=follower,
        leader_id="2",
        dt=dt,
        t0=0.0,
        gap=gap,
        v_follower=v_follower,
        v_leader=v_leader,
        a_follower=np.gradient(v_follower, dt),
    )
