"""Leader finding for datasets of tracked boxes without lane ids (Waymo perception and motion).

Each vehicle's leader at each frame is the nearest vehicle ahead of it inside its heading corridor: a candidate
``j`` is ahead of follower ``i`` when, with ``u_i`` the unit vector of ``i``'s heading and ``n_i`` its left
normal,

- longitudinal offset ``(p_j - p_i) . u_i > 0`` (box centres),
- ``|(p_j - p_i) . n_i| <= max_lateral_offset`` (same lane, roughly: half a 3.6 m lane by default),
- ``|heading_j - heading_i| <= max_heading_diff`` (oncoming and crossing traffic is never a leader),

and the leader is the candidate with the smallest longitudinal offset. The gap is that offset minus half of each
vehicle's length (bumper to bumper). The corridor is straight, so on a curve of radius ``R`` a vehicle ``d``
ahead drifts ``d^2 / 2R`` sideways (1.8 m at 60 m ahead on R = 1000 m): on tight curves a same-lane leader far
ahead may drop out of the corridor. Lanes are not known, so this corridor is also what ``Criteria.same_lane``
amounts to for these sources.

An event is then a run of consecutive valid frames of one follower with one leader id (:func:`find_runs`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from editfollower.core.errors import DataError
from editfollower.core.types import Event
from editfollower.data.common import Criteria, find_runs

#: Default |lateral offset| of a leader's centre from the follower's heading line [m] (half a 3.6 m lane).
MAX_LATERAL_OFFSET = 1.8  # [m]
#: Default |heading difference| between follower and leader [deg].
MAX_HEADING_DIFF = 20.0  # [deg]
#: Default longest run of invalid samples bridged by interpolation when ``require_valid`` is False [s].
MAX_FILL_GAP = 1.0  # [s]
#: Pairs (follower, candidate) evaluated at once; bounds the memory of the vectorised search.
_CHUNK_PAIRS = 250_000  # about 1 MB per float32 array: cache-sized
#: Longest frame grid of one recording [frames]: 10 min at 10 Hz. Waymo segments last about 20 s and Motion
#: scenarios 9.1 or 20 s; a longer clock is a corrupt one, and every (A, T) array of :class:`Tracks` is this long.
MAX_FRAMES = 6000
#: Most cells (vehicles times frames) of one recording's grid: each is a few (A, T) float arrays of
#: :class:`Tracks` and of the leader search. A recording holds hundreds of vehicles over hundreds of frames.
MAX_CELLS = 4_000_000
#: Most vehicles observed in one frame: the leader search compares every pair of them, so its work and memory
#: grow with the square. A sensor sees a few hundred vehicles at most.
MAX_VEHICLES_PER_FRAME = 2000


@dataclass(frozen=True)
class Tracks:
    """Vehicles of one recording on a common frame grid, in a world (global) frame.

    Column ``k`` is frame ``k`` (time ``k * dt`` after the first frame); a frame missing from the recording is
    a column where no vehicle is valid. Values at invalid samples are ignored (conventionally NaN).

    Attributes:
        ids: (A,) vehicle ids (strings).
        x, y: (A, T) box centre [m].
        heading: (A, T) yaw of the box's forward direction, counter-clockwise from world x [rad].
        speed: (A, T) speed along the heading [m/s], >= 0.
        accel: (A, T) acceleration along the heading [m/s^2], NaN where unknown.
        length: (A,) box length [m], one per vehicle.
        valid: (A, T) True where the vehicle is observed.
    """

    ids: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    length: np.ndarray
    valid: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        """(A, T): vehicles and frames."""
        return self.valid.shape


def check_grid(n_agents: int, n_frames: int, path: str | Path, where: str = "") -> None:
    """Refuse a recording whose grid of ``n_agents`` vehicles by ``n_frames`` frames exceeds the stated limits
    (:data:`MAX_FRAMES`, :data:`MAX_CELLS`), before any (A, T) array is allocated.

    Raises:
        DataError: naming the file (and ``where``: the record) and the limit.
    """
    prefix = f"{where}: " if where else ""
    if n_frames > MAX_FRAMES:
        raise DataError(
            f"{prefix}the frames span {n_frames} time steps, more than the {MAX_FRAMES} of the longest recording "
            "this loader reads (a corrupt clock?)",
            path,
        )
    if n_agents * n_frames > MAX_CELLS:
        raise DataError(
            f"{prefix}{n_agents} vehicles over {n_frames} frames make {n_agents * n_frames} samples, more than the "
            f"{MAX_CELLS} one recording may hold (a crafted file?)",
            path,
        )


def check_crowd(valid: np.ndarray, path: str | Path, where: str = "") -> None:
    """Refuse a recording with more than :data:`MAX_VEHICLES_PER_FRAME` vehicles observed in one frame.

    Args:
        valid: (A, T) True where a vehicle is observed.

    Raises:
        DataError: naming the file (and ``where``), the frame and the limit.
    """
    counts = valid.sum(axis=0) if valid.size else np.zeros(1, dtype=np.int64)
    if counts.max() > MAX_VEHICLES_PER_FRAME:
        frame = int(np.argmax(counts))
        raise DataError(
            f"{where + ': ' if where else ''}frame {frame} holds {int(counts[frame])} vehicles, more than the "
            f"{MAX_VEHICLES_PER_FRAME} a recording may hold in one frame (a crafted file?)",
            path,
        )


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles [rad] wrapped into [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def find_leaders(
    tracks: Tracks,
    max_lateral_offset: float = MAX_LATERAL_OFFSET,
    max_heading_diff: float = MAX_HEADING_DIFF,
) -> tuple[np.ndarray, np.ndarray]:
    """Every vehicle's leader at every frame (the rule in the module docstring), vectorised over vehicles.

    The candidates are compared in float32 on coordinates centred on the recording (plenty for choosing the
    nearest one); the gaps of the chosen pairs are then computed in float64.

    Args:
        tracks: the vehicles.
        max_lateral_offset: corridor half width [m].
        max_heading_diff: largest heading difference [deg].

    Returns:
        ``(leader, gap)``: (A, T) int row index of the leader in ``tracks`` (-1 where there is none) and (A, T)
        bumper-to-bumper gap [m] (NaN where there is no leader).
    """
    n_agents, n_frames = tracks.shape
    leader = np.full((n_agents, n_frames), -1, dtype=np.int64)
    gap = np.full((n_agents, n_frames), np.nan)
    if n_agents < 2 or not tracks.valid.any():
        return leader, gap
    # |heading difference| <= max  <=>  cos(difference) = u_i . u_j >= cos(max): no angle wrapping needed.
    cos_max = np.float32(math.cos(math.radians(min(max(max_heading_diff, 0.0), 180.0))))
    width = np.float32(max_lateral_offset)
    valid = tracks.valid
    x0, y0 = tracks.x[valid].mean(), tracks.y[valid].mean()
    x32, y32 = (np.where(valid, a - a0, 0.0).astype(np.float32) for a, a0 in ((tracks.x, x0), (tracks.y, y0)))
    h = np.where(valid, tracks.heading, 0.0)
    cos32, sin32 = np.cos(h).astype(np.float32), np.sin(h).astype(np.float32)
    active_agents = max(2, int(valid.sum(axis=0).max()))
    chunk = max(1, _CHUNK_PAIRS // (active_agents * active_agents))
    t0 = 0
    while t0 < n_frames:
        cols = slice(t0, min(t0 + chunk, n_frames))
        active = np.flatnonzero(valid[:, cols].any(axis=1))  # vehicles seen in these frames
        # Vehicles that come and go make the chunk's vehicles many more than one frame's: shrink it to the budget.
        while cols.stop - t0 > 1 and (cols.stop - t0) * len(active) ** 2 > _CHUNK_PAIRS:
            cols = slice(t0, t0 + max(1, min((cols.stop - t0) // 2, _CHUNK_PAIRS // len(active) ** 2)))
            active = np.flatnonzero(valid[:, cols].any(axis=1))
        t0 = cols.stop
        if len(active) < 2:
            continue
        x, y, c, s, ok = (a[active, cols].T for a in (x32, y32, cos32, sin32, valid))  # (C, A_active)
        dx = x[:, None, :] - x[:, :, None]  # (C, A_follower, A_candidate): candidate minus follower
        dy = y[:, None, :] - y[:, :, None]
        cf, sf = c[:, :, None], s[:, :, None]
        lon = dx * cf
        lon += dy * sf
        lat = dy * cf
        lat -= dx * sf
        ahead = lon > 0  # also excludes the follower itself (lon = 0)
        ahead &= np.abs(lat, out=lat) <= width
        same_way = c[:, None, :] * cf
        same_way += s[:, None, :] * sf
        ahead &= same_way >= cos_max
        ahead &= ok[:, :, None] & ok[:, None, :]
        np.putmask(lon, ~ahead, np.inf)
        nearest = np.argmin(lon, axis=2)  # (C, A)
        found = np.isfinite(np.take_along_axis(lon, nearest[:, :, None], axis=2)[:, :, 0])
        leader[active, cols] = np.where(found, active[nearest], -1).T
    # Gaps of the chosen pairs, in float64.
    rows, cols = np.nonzero(leader >= 0)
    lead = leader[rows, cols]
    heading = tracks.heading[rows, cols]
    lon = (tracks.x[lead, cols] - tracks.x[rows, cols]) * np.cos(heading)
    lon += (tracks.y[lead, cols] - tracks.y[rows, cols]) * np.sin(heading)
    gap[rows, cols] = lon - 0.5 * (tracks.length[rows] + tracks.length[lead])
    return leader, gap


def fill_gaps(tracks: Tracks, max_samples: int) -> Tracks:
    """Bridge runs of at most ``max_samples`` invalid frames between two valid ones by linear interpolation.

    Position, speed and acceleration are interpolated linearly, heading along the shorter arc. Invalid frames
    before a vehicle's first or after its last valid frame, and longer runs, stay invalid.
    """
    if max_samples <= 0:
        return tracks
    n_agents, n_frames = tracks.shape
    frames = np.broadcast_to(np.arange(n_frames), (n_agents, n_frames))
    valid = tracks.valid
    prev = np.maximum.accumulate(np.where(valid, frames, -1), axis=1)
    after = np.where(valid, frames, n_frames)[:, ::-1]
    nxt = np.minimum.accumulate(after, axis=1)[:, ::-1]
    fill = ~valid & (prev >= 0) & (nxt < n_frames) & (nxt - prev - 1 <= max_samples)
    if not fill.any():
        return tracks
    lo, hi = np.clip(prev, 0, n_frames - 1), np.clip(nxt, 0, n_frames - 1)
    w = np.where(fill, (frames - lo) / np.maximum(hi - lo, 1), 0.0)

    def interpolate(values: np.ndarray, angular: bool = False) -> np.ndarray:
        a, b = np.take_along_axis(values, lo, axis=1), np.take_along_axis(values, hi, axis=1)
        step = wrap_angle(b - a) if angular else b - a
        out = a + w * step
        return np.where(fill, wrap_angle(out) if angular else out, values)

    return replace(
        tracks,
        x=interpolate(tracks.x),
        y=interpolate(tracks.y),
        heading=interpolate(tracks.heading, angular=True),
        speed=interpolate(tracks.speed),
        accel=interpolate(tracks.accel),
        valid=valid | fill,
    )


def extract_events(
    tracks: Tracks,
    criteria: Criteria,
    *,
    dt: float,
    source: str,
    recording: str,
    max_lateral_offset: float = MAX_LATERAL_OFFSET,
    max_heading_diff: float = MAX_HEADING_DIFF,
    max_fill_gap: float = MAX_FILL_GAP,
    vehicle_class: str = "Vehicle",
) -> list[Event]:
    """Car-following events of one recording.

    Args:
        tracks: the recording's vehicles on a grid of period ``dt``.
        criteria: extraction criteria. With ``require_valid`` False, gaps of up to ``max_fill_gap`` in a track
            are interpolated first (see :func:`fill_gaps`); longer gaps still break runs, since nothing is
            known there. ``same_lane`` is the corridor itself (lanes are not known).
        dt: frame period [s].
        source, recording: for the events' ids and fields.
        max_lateral_offset: corridor half width [m].
        max_heading_diff: largest heading difference between follower and leader [deg].
        max_fill_gap: longest gap interpolated when ``require_valid`` is False [s].
        vehicle_class: class written into the events.

    Returns:
        Events ordered by follower row, then time. Ids are ``{source}/{recording}/{follower}-{leader}/{frame}``.
    """
    if not criteria.require_valid:
        tracks = fill_gaps(tracks, round(max_fill_gap / dt))
    leader, gap = find_leaders(tracks, max_lateral_offset, max_heading_diff)
    n_agents, n_frames = tracks.shape
    leader_speed = np.take_along_axis(tracks.speed, np.maximum(leader, 0), axis=0) if n_agents else tracks.speed
    finite = np.isfinite(tracks.speed) & np.isfinite(leader_speed)
    finite &= np.isfinite(gap)  # no leader (NaN), or positions so far out that the gap overflows
    ok = tracks.valid & (leader >= 0) & (np.nan_to_num(gap, nan=-np.inf) > criteria.min_gap) & finite
    frame = np.tile(np.arange(n_frames), n_agents)
    agent = np.repeat(np.arange(n_agents), n_frames)
    runs = find_runs(frame, [agent, leader.ravel()], ok.ravel(), criteria.min_samples(dt))
    events = []
    for start, stop in runs:
        a, k0 = int(agent[start]), int(frame[start])
        k1 = k0 + stop - start
        b = int(leader[a, k0])
        follower_id, leader_id = str(tracks.ids[a]), str(tracks.ids[b])
        events.append(
            Event(
                event_id=f"{source}/{recording}/{follower_id}-{leader_id}/{k0}",
                source=source,
                recording=recording,
                follower_id=follower_id,
                leader_id=leader_id,
                dt=dt,
                t0=k0 * dt,
                gap=gap[a, k0:k1],
                v_follower=tracks.speed[a, k0:k1],
                v_leader=tracks.speed[b, k0:k1],
                a_follower=tracks.accel[a, k0:k1],
                a_leader=tracks.accel[b, k0:k1],
                follower_length=float(tracks.length[a]),
                leader_length=float(tracks.length[b]),
                follower_class=vehicle_class,
                leader_class=vehicle_class,
            )
        )
    return events
