"""Core data types shared by every module.

An :class:`Event` is the unit the whole project works on: one follower behind one leader whose id never
changes, sampled at a fixed ``dt``. All arrays are SI units and have the same length ``T``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from editfollower.core.errors import DataError


@dataclass(frozen=True, eq=False)
class Event:
    """One car-following event.

    Attributes:
        event_id: unique id within its source, for example ``"highd/01/f123-l120-0"``.
        source: dataset name (``"fhwa"``, ``"highd"``, ``"waymo"``, ...).
        recording: recording, run or file the event comes from (the split groups by it).
        follower_id: follower vehicle id within the recording.
        leader_id: leader vehicle id within the recording (constant over the event).
        dt: sample period [s].
        t0: time of the first sample within the recording [s].
        gap: (T,) bumper-to-bumper gap, leader rear minus follower front [m].
        v_follower: (T,) follower speed [m/s].
        v_leader: (T,) leader speed [m/s].
        a_follower: (T,) follower acceleration [m/s^2], NaN-filled when the source has none.
        a_leader: (T,) leader acceleration [m/s^2], NaN-filled when the source has none.
        follower_length, leader_length: vehicle lengths [m], NaN when unknown.
        follower_class, leader_class: vehicle classes (``"Car"``, ``"Truck"``...), empty when unknown.
        leader_type: how the leader is driven where the source says (FHWA: ``"HV"`` or ``"ACC"``).
        meta: more facts the source records per event, str -> str, sorted by key (OpenACC: ``acc``,
            ``distance_setting``, ``follower_make``...); empty when the source has none.
    """

    event_id: str
    source: str
    recording: str
    follower_id: str
    leader_id: str
    dt: float
    t0: float
    gap: np.ndarray
    v_follower: np.ndarray
    v_leader: np.ndarray
    a_follower: np.ndarray = field(default=None)  # type: ignore[assignment]
    a_leader: np.ndarray = field(default=None)  # type: ignore[assignment]
    follower_length: float = math.nan
    leader_length: float = math.nan
    follower_class: str = ""
    leader_class: str = ""
    leader_type: str = ""
    meta: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.gap)
        for name in ("gap", "v_follower", "v_leader", "a_follower", "a_leader"):
            value = getattr(self, name)
            if value is None:
                value = np.full(n, np.nan)
            value = np.ascontiguousarray(value, dtype=np.float64)
            if value.ndim != 1 or len(value) != n:
                raise DataError(f"event {self.event_id}: {name} has shape {value.shape}, expected ({n},)")
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        for name in ("gap", "v_follower", "v_leader"):
            if not np.isfinite(getattr(self, name)).all():
                raise DataError(f"event {self.event_id}: {name} contains NaN or infinite values")
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise DataError(f"event {self.event_id}: dt must be a positive number of seconds, got {self.dt}")
        for name in ("recording", "follower_id", "leader_id"):
            object.__setattr__(self, name, str(getattr(self, name)))
        meta = self.meta or {}
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in meta.items()):
            raise DataError(f"event {self.event_id}: meta must map str to str, got {meta!r}")
        object.__setattr__(self, "meta", dict(sorted(meta.items())))  # one order: equal events, equal stores

    @property
    def n_samples(self) -> int:
        """Number of samples T."""
        return len(self.gap)

    @property
    def duration(self) -> float:
        """Duration covered by the samples, ``T * dt`` [s] (150 samples at 10 Hz are 15 s)."""
        return self.n_samples * self.dt

    @property
    def group(self) -> tuple[str, str, str]:
        """The split group: one recording-follower never lands in two splits."""
        return (self.source, self.recording, self.follower_id)

    @property
    def dv(self) -> np.ndarray:
        """(T,) relative speed ``v_leader - v_follower`` [m/s]."""
        return self.v_leader - self.v_follower

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Event):
            return NotImplemented
        return event_key(self) == event_key(other)

    def __hash__(self) -> int:
        return hash(self.event_id)


def event_key(event: Event) -> tuple:
    """A tuple that is equal for two events exactly when every field is bit-identical."""
    arrays = tuple(
        getattr(event, name).tobytes() for name in ("gap", "v_follower", "v_leader", "a_follower", "a_leader")
    )
    scalars = (
        event.event_id,
        event.source,
        event.recording,
        event.follower_id,
        event.leader_id,
        float(event.dt).hex(),
        float(event.t0).hex(),
        float(event.follower_length).hex(),
        float(event.leader_length).hex(),
        event.follower_class,
        event.leader_class,
        event.leader_type,
        tuple(event.meta.items()),
    )
    return scalars + arrays


class Feature(IntEnum):
    """Columns of the per-step state tensors ``(..., 4)``: ``[gap, v_leader, v_follower, dv]``.

    The model input of paper eq. 1 appends psi as a fifth column (``PSI``).
    """

    GAP = 0  # [m]
    V_LEADER = 1  # [m/s]
    V_FOLLOWER = 2  # [m/s]
    DV = 3  # v_leader - v_follower [m/s]
    PSI = 4  # requested discourtesy, standardized with training statistics


N_STATE_FEATURES = 4
