"""Lead-vehicle profiles for closed-loop simulation: what the first vehicle ahead of the followers does.

A :class:`LeadProfile` is the leader's speed at every step (at the follower's ``dt``) plus an optional
multiplicative jump of the gap per step, which is how a cut-in appears to the follower: a new vehicle merges in
ahead at a fraction of the old gap and from then on is the leader. Profiles are built by name with
:func:`make_profile` or parsed from a command-line spec with :func:`parse_lead`:

- ``constant``: cruise at ``speed``.
- ``sine``: ``mean + amplitude sin(2 pi t / period_s)`` (the classic string-stability excitation).
- ``stop_and_go``: cruise at ``high``, brake at ``decel`` to ``low``, wait ``wait_s``, accelerate at ``accel``
  back to ``high``, cruise ``cruise_s``, repeat.
- ``emergency_brake``: cruise at ``speed`` until ``at_s``, then brake at ``decel`` to a stop and stay there.
- ``cut_in``: cruise at ``speed``; at ``at_s`` the gap is multiplied by ``gap_factor`` (0.5: it halves in one
  step) and the new leader drives at ``speed - speed_drop``.
- ``event``: the recorded leader speed of an :class:`~editfollower.core.types.Event`, resampled to ``dt``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from editfollower.core.errors import EditFollowerError
from editfollower.core.types import Event
from editfollower.data.windows import resample


@dataclass(frozen=True)
class LeadProfile:
    """The lead vehicle's motion, T steps at ``dt``.

    Attributes:
        name: a short description (used in titles and file metadata).
        dt: step [s].
        speed: (T,) leader speed at t_k = k dt [m/s], >= 0.
        gap_scale: (T,) factor applied to the first follower's gap at step k (1 except at a cut-in).
    """

    name: str
    dt: float
    speed: np.ndarray
    gap_scale: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        speed = np.ascontiguousarray(self.speed, dtype=np.float64)
        scale = np.ones_like(speed) if self.gap_scale is None else np.asarray(self.gap_scale, dtype=np.float64)
        if speed.ndim != 1 or len(speed) < 2:
            raise EditFollowerError(f"lead profile {self.name}: needs at least 2 speed samples, got {speed.shape}")
        if scale.shape != speed.shape:
            raise EditFollowerError(f"lead profile {self.name}: gap_scale {scale.shape} != speed {speed.shape}")
        if not (np.isfinite(speed).all() and (speed >= 0).all()):
            raise EditFollowerError(f"lead profile {self.name}: speeds must be finite and >= 0")
        if not (np.isfinite(scale).all() and (scale > 0).all()):
            raise EditFollowerError(f"lead profile {self.name}: gap_scale must be finite and positive")
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise EditFollowerError(f"lead profile {self.name}: dt must be positive, got {self.dt}")
        speed.setflags(write=False)
        scale.setflags(write=False)
        object.__setattr__(self, "speed", speed)
        object.__setattr__(self, "gap_scale", scale)

    @property
    def n_steps(self) -> int:
        """T."""
        return len(self.speed)

    @property
    def time(self) -> np.ndarray:
        """(T,) time of each step [s]."""
        return np.arange(self.n_steps) * self.dt

    @property
    def max_deceleration(self) -> float:
        """Largest deceleration between consecutive steps [m/s^2] (0 if it never slows down)."""
        return float(max(0.0, -np.diff(self.speed).min() / self.dt))


def _steps(duration_s: float, dt: float) -> int:
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise EditFollowerError(f"profile duration must be a positive number of seconds, got {duration_s}")
    return max(2, round(duration_s / dt))


def constant(dt: float, *, speed: float = 25.0, duration_s: float = 60.0) -> LeadProfile:
    """A leader cruising at ``speed`` [m/s] for ``duration_s`` [s]."""
    return LeadProfile(f"constant {speed:g} m/s", dt, np.full(_steps(duration_s, dt), float(speed)))


def sine(
    dt: float, *, mean: float = 20.0, amplitude: float = 3.0, period_s: float = 20.0, duration_s: float = 120.0
) -> LeadProfile:
    """Leader speed ``mean + amplitude sin(2 pi t / period_s)`` [m/s] (clipped at 0)."""
    t = np.arange(_steps(duration_s, dt)) * dt
    speed = np.clip(mean + amplitude * np.sin(2 * np.pi * t / period_s), 0.0, None)
    return LeadProfile(f"sine {mean:g}±{amplitude:g} m/s, period {period_s:g} s", dt, speed)


def stop_and_go(
    dt: float,
    *,
    high: float = 15.0,
    low: float = 0.0,
    decel: float = 2.0,
    accel: float = 1.5,
    wait_s: float = 5.0,
    cruise_s: float = 15.0,
    duration_s: float = 120.0,
) -> LeadProfile:
    """Repeated waves: cruise at ``high`` [m/s] for ``cruise_s``, brake at ``decel`` [m/s^2] to ``low``, wait
    ``wait_s`` [s], accelerate at ``accel`` [m/s^2] back to ``high``."""
    if not (high > low >= 0 and decel > 0 and accel > 0):
        raise EditFollowerError("stop_and_go needs high > low >= 0 and positive decel and accel")
    phases = [cruise_s, (high - low) / decel, wait_s, (high - low) / accel]
    period = sum(phases)
    t = (np.arange(_steps(duration_s, dt)) * dt) % period
    edges = np.cumsum([0.0, *phases])
    speed = np.select(
        [t < edges[1], t < edges[2], t < edges[3], t < edges[4]],
        [np.full_like(t, high), high - decel * (t - edges[1]), np.full_like(t, low), low + accel * (t - edges[3])],
        high,
    )
    return LeadProfile(f"stop-and-go {high:g}-{low:g} m/s", dt, np.clip(speed, low, high))


def emergency_brake(
    dt: float, *, speed: float = 30.0, decel: float = 8.0, at_s: float = 10.0, duration_s: float | None = None
) -> LeadProfile:
    """Cruise at ``speed`` [m/s] until ``at_s`` [s], then brake at ``decel`` [m/s^2] to a stop and stay stopped
    (default duration: 10 s after the stop)."""
    if not decel > 0:
        raise EditFollowerError(f"emergency_brake needs a positive decel, got {decel}")
    if duration_s is None:
        duration_s = at_s + speed / decel + 10.0
    t = np.arange(_steps(duration_s, dt)) * dt
    braking = np.clip(t - at_s, 0.0, None)
    return LeadProfile(
        f"emergency brake {speed:g} m/s at {decel:g} m/s²", dt, np.clip(speed - decel * braking, 0.0, None)
    )


def cut_in(
    dt: float,
    *,
    speed: float = 25.0,
    at_s: float = 10.0,
    gap_factor: float = 0.5,
    speed_drop: float = 2.0,
    duration_s: float = 40.0,
) -> LeadProfile:
    """A vehicle cuts in at ``at_s`` [s]: the gap is multiplied by ``gap_factor`` in one step, and the new leader
    drives at ``speed - speed_drop`` [m/s] (the old one at ``speed`` before)."""
    if not 0 < gap_factor <= 1:
        raise EditFollowerError(f"cut_in gap_factor must be in (0, 1], got {gap_factor}")
    n = _steps(duration_s, dt)
    k = min(n - 1, max(1, round(at_s / dt)))
    v_leader = np.full(n, float(speed))
    v_leader[k:] = max(0.0, speed - speed_drop)
    scale = np.ones(n)
    scale[k] = gap_factor
    return LeadProfile(f"cut-in at {at_s:g} s, gap x{gap_factor:g}", dt, v_leader, scale)


def from_event(event: Event, dt: float) -> LeadProfile:
    """The recorded leader speed of ``event``, resampled to ``dt`` [s] (negative noise clipped to 0)."""
    resampled = resample(event, 1.0 / dt)
    return LeadProfile(f"event {event.event_id}", dt, np.clip(resampled.v_leader, 0.0, None))


#: Named profile builders: name -> function(dt, **parameters).
PROFILES: dict[str, Callable[..., LeadProfile]] = {
    "constant": constant,
    "sine": sine,
    "stop_and_go": stop_and_go,
    "emergency_brake": emergency_brake,
    "cut_in": cut_in,
}


def make_profile(name: str, dt: float, **parameters: float) -> LeadProfile:
    """The profile ``name`` (one of :data:`PROFILES`) at step ``dt`` [s] with keyword ``parameters``."""
    if name not in PROFILES:
        raise EditFollowerError(f"unknown lead profile {name!r}; choose one of {', '.join(PROFILES)} or event:PATH")
    try:
        return PROFILES[name](dt, **parameters)
    except TypeError as error:
        raise EditFollowerError(f"lead profile {name}: {error}") from None


#: Command-line names of the profiles besides their own.
LEAD_ALIASES: dict[str, str] = {"brake": "emergency_brake", "emergency-brake": "emergency_brake"}


def parse_lead(spec: str, dt: float, read_events: Callable[[str], Sequence[Event]] | None = None) -> LeadProfile:
    """A profile from a command-line spec.

    ``NAME`` or ``NAME:key=value,key=value`` (e.g. ``sine:mean=20,amplitude=5,period_s=30``), or
    ``event:STORE`` / ``event:STORE#EVENT_ID`` for a recorded leader (STORE an event store ``.parquet``, or what
    ``read_events`` accepts; the first event if no id is given); a bare ``.parquet`` path is ``event:PATH``.
    Names may be written with hyphens (``stop-and-go``, ``cut-in``); ``brake`` is ``emergency_brake``.
    """
    if spec.endswith(".parquet") and ":" not in spec:
        spec = f"event:{spec}"
    name, _, rest = spec.partition(":")
    name = LEAD_ALIASES.get(name, name.replace("-", "_"))
    if name == "event":
        if not rest:
            raise EditFollowerError("lead 'event:' needs an event store: event:STORE or event:STORE#EVENT_ID")
        store, _, event_id = rest.partition("#")
        if read_events is None:
            from editfollower.data.store import read_events as read_store

            events = read_store(Path(store))
        else:
            events = read_events(store)
        if not events:
            raise EditFollowerError(f"{store}: the event store holds no events")
        if not event_id:
            return from_event(events[0], dt)
        for event in events:
            if event.event_id == event_id:
                return from_event(event, dt)
        raise EditFollowerError(f"{store}: no event {event_id!r} (first ids: {[e.event_id for e in events[:3]]})")
    parameters: dict[str, float] = {}
    for item in filter(None, (part.strip() for part in rest.split(","))):
        key, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            parameters[key.strip()] = float(value)
        except ValueError:
            raise EditFollowerError(f"lead spec {spec!r}: expected key=value pairs, got {item!r}") from None
    return make_profile(name, dt, **parameters)
