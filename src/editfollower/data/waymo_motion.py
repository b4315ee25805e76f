"""Waymo Open Motion Dataset (source ``"waymo-motion"``): TFRecords of ``Scenario`` records.

The scenario files (``scenario/training/training.tfrecord-00000-of-01000`` and alike, not the ``tf_example``
ones) hold many scenarios each; a unit is one file, a recording one scenario (its ``scenario_id``). A scenario
has 91 states per track at 10 Hz (9.1 s: 1 s of history, the current state, 8 s of future), so the default
15 s duration criterion finds nothing; lower it (``--min-duration 8``), or use the 20 s ``training_20s``
scenarios. :func:`no_events_hint` says so when nothing is found.

Tracks of type ``TYPE_VEHICLE`` (the SDC's track included) are the vehicles; the other types are ignored. An
``ObjectState`` gives the box centre and heading in the scenario's global frame, its length, its velocity
``(velocity_x, velocity_y)`` in the same frame, and ``valid``; states with ``valid`` False hold placeholder
values and are never used. Speed is the velocity's component along the heading, clipped at 0; the length of a
vehicle is the median over its valid states. The source has no accelerations: the events' are NaN. Leaders:
the corridor rule of :mod:`editfollower.data.corridor`. A scenario's time span, its vehicles times frames and the
vehicles of one frame are checked against that module's stated limits before anything is allocated for them.
"""

from __future__ import annotations

import operator
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from editfollower.core.errors import DataError
from editfollower.core.types import Event
from editfollower.data.common import Criteria, list_files
from editfollower.data.corridor import (
    MAX_FILL_GAP,
    MAX_HEADING_DIFF,
    MAX_LATERAL_OFFSET,
    Tracks,
    check_crowd,
    check_grid,
    extract_events,
)
from editfollower.data.plausibility import check_events, check_plausible
from editfollower.data.tfrecord import PATTERNS, iter_records
from editfollower.data.waymo import frame_grid
from editfollower.data.waymo_protos import TRACK_TYPE_VEHICLE, parse

SOURCE = "waymo-motion"
DT = 0.1  # [s] states are 10 Hz
SCENARIO_STATES = 91  # states per track in the standard scenarios (9.1 s)
_FIELDS = ("center_x", "center_y", "heading", "velocity_x", "velocity_y", "length")


def discover(path: Path) -> list[Path]:
    """Every TFRecord file under ``path`` (or ``path`` itself); one file holds many scenarios."""
    return list_files(path, PATTERNS, "Waymo Motion TFRecord files")


def scenario_tracks(scenario: Any, path: Path, index: int) -> Tracks:
    """The vehicles of one parsed ``Scenario`` record on its frame grid."""
    label = f"record {index} (scenario {scenario.scenario_id or '?'})"
    times = np.asarray(scenario.timestamps_seconds, dtype=np.float64)
    if len(times) == 0:
        raise DataError(
            f"record {index} has no timestamps_seconds: not a Waymo Motion Scenario "
            "(a tf.Example file? use the scenario/ files; a perception segment? use source 'waymo')",
            path,
        )
    grid = frame_grid(times, path, label)
    vehicles = [track for track in scenario.tracks if track.object_type == TRACK_TYPE_VEHICLE]
    for track in vehicles:
        if len(track.states) != len(times):
            raise DataError(
                f"{label}: track {track.id} has {len(track.states)} states for {len(times)} timestamps", path
            )
    ids = [str(track.id) for track in vehicles]
    if len(set(ids)) != len(ids):
        raise DataError(f"{label}: two tracks share one id", path)
    n_agents, n_frames = len(vehicles), int(grid.max()) + 1
    check_grid(n_agents, n_frames, path, label)  # before the (A, T) arrays
    fields = operator.attrgetter(*_FIELDS, "valid")  # one C call per state
    values = np.array([[fields(state) for state in track.states] for track in vehicles], dtype=np.float64)
    values = values.reshape(n_agents, len(times), len(_FIELDS) + 1)
    observed = (values[:, :, -1] > 0) & np.isfinite(values).all(axis=2) & (values[:, :, 5] > 0)
    check_crowd(observed, path, label)  # the leader search compares the vehicles of a frame pairwise
    x, y, heading, vx, vy, length = (np.where(observed, values[:, :, i], np.nan) for i in range(len(_FIELDS)))
    speed = np.maximum(vx * np.cos(heading) + vy * np.sin(heading), 0.0)
    # The velocity of every valid state as recorded (an infinite one too): a corrupt one must not hide behind
    # the projection, the clipping at 0 or the finiteness mask.
    flagged = values[:, :, -1] > 0
    check_plausible(path, speed=np.hypot(values[:, :, 3], values[:, :, 4])[flagged], what=f"states.velocity in {label}")

    def on_grid(a: np.ndarray, fill: Any = np.nan) -> np.ndarray:
        out = np.full((n_agents, n_frames), fill, dtype=a.dtype)
        out[:, grid] = a
        return out

    has_state = observed.any(axis=1)
    lengths = np.full(n_agents, np.nan)
    if has_state.any():
        lengths[has_state] = np.nanmedian(length[has_state], axis=1)
    return Tracks(
        ids=np.asarray(ids, dtype=object),
        x=on_grid(x),
        y=on_grid(y),
        heading=on_grid(heading),
        speed=on_grid(speed),
        accel=np.full((n_agents, n_frames), np.nan),
        length=lengths,
        valid=on_grid(observed, False),
    )


def iter_scenarios(path: Path) -> Iterator[tuple[int, Any]]:
    """``(record index, Scenario)`` for each record of a scenario file, streamed."""
    for index, data in enumerate(iter_records(path)):
        yield index, parse("Scenario", data, path, index, hint=" (a perception segment? use source 'waymo')")


def load_unit(
    path: Path,
    criteria: Criteria,
    *,
    max_lateral_offset: float = MAX_LATERAL_OFFSET,
    max_heading_diff: float = MAX_HEADING_DIFF,
    max_fill_gap: float = MAX_FILL_GAP,
) -> list[Event]:
    """Events of every scenario in one Waymo Motion TFRecord file.

    Args:
        path: a scenario TFRecord.
        criteria: extraction criteria (``same_lane``: the corridor stands in for lanes, which are not read).
        max_lateral_offset: corridor half width: largest |lateral offset| of a leader's box centre from the
            follower's heading line [m].
        max_heading_diff: largest |heading difference| between follower and leader [deg].
        max_fill_gap: with ``criteria.require_valid`` False, invalid states of up to this long [s] between valid
            ones are interpolated; longer gaps still break events.
    """
    events: list[Event] = []
    recordings: set[str] = set()
    for index, scenario in iter_scenarios(path):
        recording = scenario.scenario_id or f"{path.name}-{index}"
        if recording in recordings:
            raise DataError(f"record {index}: scenario {recording} appears twice in the file", path)
        recordings.add(recording)
        tracks = scenario_tracks(scenario, path, index)
        if tracks.shape[0] < 2:
            continue
        events += extract_events(
            tracks,
            criteria,
            dt=DT,
            source=SOURCE,
            recording=recording,
            max_lateral_offset=max_lateral_offset,
            max_heading_diff=max_heading_diff,
            max_fill_gap=max_fill_gap,
        )
    if not recordings:
        raise DataError("file holds no records", path)
    check_events(path, events)
    return events


def no_events_hint(criteria: Criteria, options: dict[str, Any]) -> str:
    """Advice when no event was found: a standard scenario is shorter than the default 15 s criterion."""
    longest = SCENARIO_STATES * DT
    if criteria.min_samples(DT) > SCENARIO_STATES:
        return (
            f"Motion scenarios last {longest:.1f} s ({SCENARIO_STATES} states at {1 / DT:g} Hz), shorter than the "
            f"{criteria.min_duration:g} s duration criterion: lower it, e.g. --min-duration 8"
        )
    return (
        f"a follower must keep one leader for {criteria.min_duration:g} s of a {longest:.1f} s scenario; "
        "a shorter --min-duration or a wider corridor (max_lateral_offset) finds more"
    )
