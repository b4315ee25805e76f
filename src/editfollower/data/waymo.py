"""Waymo Open Dataset, perception (source ``"waymo"``): segment TFRecords of ``Frame`` records.

One file is one segment (about 20 s at 10 Hz, named like ``segment-<id>_with_camera_labels.tfrecord``); the
recording is the segment's ``context.name``. Read with our own TFRecord reader and minimal protobuf messages
(:mod:`editfollower.data.waymo_protos`), so neither TensorFlow nor the ``waymo-open-dataset`` package is needed;
the camera and lidar data in each frame are skipped.

Vehicles:

- Laser labels of type ``TYPE_VEHICLE``. A box (centre, length, heading) is in the vehicle frame of its Frame;
  ``Frame.pose`` (4x4 row major) maps it to the global frame: ``c_world = R c + t``, heading rotated by ``R``.
  A vehicle's length is the median of its boxes' lengths (box lengths jitter from frame to frame; a constant
  length keeps that jitter out of the gap).
- ``metadata.speed_x, speed_y`` are the object's velocity over the ground, not relative to the data-collection
  vehicle: Waymo derives them from the box centre track in the global frame (waymo-open-dataset issues #39,
  #178), and parked cars read 0 while the SDC drives past. The vector is expressed in the axes of the Frame's
  vehicle frame, like the box (the camera-synced box moves the centre by ``v * dt`` inside that frame). The
  speed used is its component along the box heading, ``speed_x cos(h) + speed_y sin(h)`` with ``h`` the heading
  in the same axes, so no rotation is needed, and nothing is added for the SDC's own motion; it is clipped at 0
  (a vehicle backing up has speed 0 along its direction of travel). Accelerations likewise from ``accel_x,
  accel_y``. A label without metadata is an invalid sample. The accelerations are the tracker's estimates, so
  a label whose acceleration spikes beyond the plausible limit is an invalid sample too, and only an absurd one
  refuses the file (:func:`editfollower.data.plausibility.acceleration_spikes`).
- The data-collection vehicle (SDC) is a vehicle too, with id ``"sdc"``. ``Frame.pose`` locates the middle of
  its rear axle (the vehicle-frame origin, waymo-open-dataset issues #119, #165); its box centre is
  ``sdc_center_offset`` ahead of it. Its length defaults to that of the Chrysler Pacifica Hybrid that collected
  the data (5.18 m, rear overhang about 1.1 m). Its speed is the finite difference (second order, on the frame
  timestamps) of the rear-axle positions, projected on its heading; its acceleration the difference of that,
  an estimate like the labels': a frame where it spikes is an invalid sample of the SDC.

Frames are put on a 0.1 s grid from ``timestamp_micros``: consecutive frames must be a whole number of periods
apart within 25 ms (else a :class:`DataError`, as are two frames on one step); a missing frame is a gap. The
grid is bounded before it is built (:func:`editfollower.data.corridor.check_grid`: a clock spanning more than
10 minutes, or more vehicles and frames than a recording holds, is a corrupt file), and so are the vehicles of
one frame, which the leader search compares pairwise (:func:`~editfollower.data.corridor.check_crowd`).
Leaders: the corridor rule of :mod:`editfollower.data.corridor`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from editfollower.core.errors import DataError
from editfollower.core.types import Event
from editfollower.data.common import Criteria, list_files, require_finite
from editfollower.data.corridor import (
    MAX_FILL_GAP,
    MAX_FRAMES,
    MAX_HEADING_DIFF,
    MAX_LATERAL_OFFSET,
    Tracks,
    check_crowd,
    check_grid,
    extract_events,
)
from editfollower.data.plausibility import acceleration_spikes, check_events, check_plausible
from editfollower.data.tfrecord import PATTERNS, iter_records
from editfollower.data.waymo_protos import LABEL_TYPE_VEHICLE, parse

SOURCE = "waymo"
DT = 0.1  # [s] frames are 10 Hz
GRID_TOLERANCE = 0.025  # [s] largest deviation of a frame-to-frame step from a multiple of 0.1 s
SDC_ID = "sdc"
SDC_LENGTH = 5.18  # [m] Chrysler Pacifica Hybrid
SDC_CENTER_OFFSET = 1.5  # [m] rear axle to box centre: 5.18 m / 2 minus about 1.1 m rear overhang
SEGMENT_DURATION = 20.0  # [s] about, per segment
_NOT_A_FRAME = " (a Motion dataset Scenario file? use source 'waymo-motion')"


def discover(path: Path) -> list[Path]:
    """Every TFRecord file under ``path`` (or ``path`` itself); one file is one segment."""
    return list_files(path, PATTERNS, "Waymo TFRecord files")


def read_segment(path: Path) -> dict[str, Any]:
    """The poses and vehicle labels of one segment file, as arrays.

    Returns:
        ``name`` (segment context name), ``time`` (F,) [s], ``pose`` (F, 4, 4), and per vehicle label (N,):
        ``label_frame`` (index into the F frames), ``label_id``, ``center`` (N, 3) [m], ``length`` [m],
        ``heading`` [rad], ``velocity`` (N, 2) [m/s], ``acceleration`` (N, 2) [m/s^2] (vehicle frame, NaN where
        absent).
    """
    names: set[str] = set()
    times, poses = [], []
    label_frame, label_id, rows = [], [], []
    nan = math.nan
    for index, data in enumerate(iter_records(path)):
        frame = parse("Frame", data, path, index, hint=_NOT_A_FRAME)
        if not frame.HasField("pose") or len(frame.pose.transform) != 16:
            raise DataError(f"record {index} has no 4x4 vehicle pose: not a Waymo perception Frame{_NOT_A_FRAME}", path)
        if frame.context.name:
            names.add(frame.context.name)
        f = len(times)
        times.append(frame.timestamp_micros * 1e-6)
        poses.append(list(frame.pose.transform))  # a copy: the container would keep the whole Frame alive
        for label in frame.laser_labels:
            if label.type != LABEL_TYPE_VEHICLE:
                continue
            box, meta = label.box, label.metadata
            has_meta = label.HasField("metadata")
            has_accel = has_meta and meta.HasField("accel_x")
            label_frame.append(f)
            label_id.append(label.id)
            rows.append(
                (
                    box.center_x,
                    box.center_y,
                    box.center_z,
                    box.length,
                    box.heading,
                    meta.speed_x if has_meta else nan,
                    meta.speed_y if has_meta else nan,
                    meta.accel_x if has_accel else nan,
                    meta.accel_y if has_accel else nan,
                )
            )
    if not times:
        raise DataError("file holds no records", path)
    if len(names) > 1:
        raise DataError(f"frames of {len(names)} different segments in one file: {', '.join(sorted(names))}", path)
    values = np.asarray(rows, dtype=np.float64).reshape(-1, 9)
    return {
        "name": names.pop() if names else path.name.split(".tfrecord")[0],
        "time": np.asarray(times, dtype=np.float64),
        "pose": np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4),
        "label_frame": np.asarray(label_frame, dtype=np.int64),
        "label_id": np.asarray(label_id, dtype=object),
        "center": values[:, 0:3],
        "length": values[:, 3],
        "heading": values[:, 4],
        "velocity": values[:, 5:7],
        "acceleration": values[:, 7:9],
    }


def frame_grid(time: np.ndarray, path: Path, where: str = "", dt: float = DT) -> np.ndarray:
    """(F,) frame index on the ``dt`` grid of each timestamp [s]; off-grid or repeated times are a DataError.

    Consecutive timestamps (in time order) must be a whole number of periods apart, give or take
    ``GRID_TOLERANCE``; the check is per step, so a clock a little off 10 Hz never accumulates into an error.

    Args:
        time: (F,) timestamps [s], in any order.
        path: the file, for messages.
        where: what the timestamps belong to, prefixed to messages (``"record 3 (scenario ab12)"``).
        dt: grid period [s].
    """
    prefix = f"{where}: " if where else ""
    require_finite(time, f"{prefix}timestamp", path)
    span = float(time.max() - time.min()) if len(time) else 0.0
    if span > (MAX_FRAMES - 1) * dt + GRID_TOLERANCE:  # before the grid, whose arrays are this long
        raise DataError(
            f"{prefix}timestamps span {span:.6g} s, longer than the {(MAX_FRAMES - 1) * dt:g} s of the longest "
            f"recording this loader reads ({MAX_FRAMES} frames at {1 / dt:g} Hz): a corrupt clock?",
            path,
        )
    order = np.argsort(time, kind="stable")
    step = np.diff(time[order])
    periods = np.round(step / dt).astype(np.int64)
    off = np.abs(step - periods * dt)
    if off.max(initial=0.0) > GRID_TOLERANCE:
        i = int(np.argmax(off))
        raise DataError(
            f"{prefix}frames {int(order[i])} and {int(order[i + 1])} are {step[i]:.3f} s apart, not a multiple of "
            f"{dt:g} s: timestamps are not {1 / dt:g} Hz",
            path,
        )
    if (periods < 1).any():
        raise DataError(f"{prefix}two frames fall on the same {dt:g} s time step (repeated frames?)", path)
    index = np.empty(len(time), dtype=np.int64)
    index[order] = np.concatenate([[0], np.cumsum(periods)])
    return index


def sdc_track(time: np.ndarray, pose: np.ndarray, center_offset: float) -> dict[str, np.ndarray]:
    """The SDC's box centre (F, 2) [m], heading (F,) [rad], speed (F,) [m/s] and acceleration (F,) [m/s^2].

    Args:
        time: (F,) frame times [s], ascending, at least 3.
        pose: (F, 4, 4) vehicle-to-global transforms (rear-axle origin).
        center_offset: rear axle to box centre along the heading [m].
    """
    rotation, axle = pose[:, :3, :3], pose[:, :3, 3]
    heading = np.arctan2(rotation[:, 1, 0], rotation[:, 0, 0])
    forward = np.stack([np.cos(heading), np.sin(heading)], axis=1)
    velocity = np.gradient(axle[:, :2], time, axis=0, edge_order=2)  # rear axle: no side slip
    speed = np.maximum(np.sum(velocity * forward, axis=1), 0.0)
    return {
        "center": axle[:, :2] + center_offset * forward,
        "heading": heading,
        "speed": speed,
        "accel": np.gradient(speed, time, edge_order=2),
    }


def segment_tracks(segment: dict[str, Any], path: Path, sdc_length: float, sdc_center_offset: float) -> Tracks:
    """All vehicles of a segment (the SDC first) on the frame grid, in the global frame."""
    grid = frame_grid(segment["time"], path)  # (F,) grid column of each record
    order = np.argsort(grid)
    n_frames = int(grid.max()) + 1

    for name in ("center", "length", "heading"):
        require_finite(segment[name], f"laser_labels.box.{name}", path)
    ids, label_row = np.unique(segment["label_id"].astype(str), return_inverse=True)
    check_grid(len(ids) + 1, n_frames, path)
    if SDC_ID in ids:
        raise DataError(f"a laser label has the id {SDC_ID!r}, which this loader reserves for the SDC", path)
    record = segment["label_frame"]
    label_col = grid[record]
    if len(np.unique(label_row * n_frames + label_col)) != len(label_row):
        raise DataError("a laser label id appears twice in one frame", path)

    # Labels: vehicle frame -> global frame with their frame's pose.
    rotation, translation = segment["pose"][record, :3, :3], segment["pose"][record, :3, 3]
    center = np.einsum("nij,nj->ni", rotation, segment["center"]) + translation
    h = segment["heading"]
    direction = np.einsum("nij,nj->ni", rotation, np.stack([np.cos(h), np.sin(h), np.zeros_like(h)], axis=1))
    heading = np.arctan2(direction[:, 1], direction[:, 0])
    along = np.stack([np.cos(h), np.sin(h)], axis=1)  # heading in the vehicle-frame axes of speed and accel
    speed = np.maximum(np.sum(segment["velocity"] * along, axis=1), 0.0)
    accel = np.sum(segment["acceleration"] * along, axis=1)
    # The vectors as recorded: a corrupt one must not hide behind the projection or the clipping at 0.
    check_plausible(path, speed=np.hypot(*segment["velocity"].T), what="laser_labels.metadata.speed")
    spike = acceleration_spikes(path, np.hypot(*segment["acceleration"].T), what="laser_labels.metadata.accel")

    n_agents = len(ids) + 1
    shape = (n_agents, n_frames)
    x, y, yaw, v, a = (np.full(shape, np.nan) for _ in range(5))
    valid = np.zeros(shape, dtype=bool)
    rows, cols = label_row + 1, label_col
    x[rows, cols], y[rows, cols], yaw[rows, cols] = center[:, 0], center[:, 1], heading
    v[rows, cols], a[rows, cols] = speed, np.where(spike, np.nan, accel)
    valid[rows, cols] = np.isfinite(speed) & ~spike

    box_length = np.full(shape, np.nan)
    box_length[rows, cols] = segment["length"]
    medians = np.nanmedian(box_length[1:], axis=1) if len(ids) else np.empty(0)
    length = np.concatenate([[sdc_length], medians])

    sdc = sdc_track(segment["time"][order], segment["pose"][order], sdc_center_offset)
    check_plausible(path, speed=sdc["speed"], what="the SDC's speed from its poses")
    sdc_spike = acceleration_spikes(path, sdc["accel"], what="the SDC's acceleration from its poses")
    cols = grid[order]
    x[0, cols], y[0, cols] = sdc["center"][:, 0], sdc["center"][:, 1]
    yaw[0, cols], v[0, cols], a[0, cols] = sdc["heading"], sdc["speed"], np.where(sdc_spike, np.nan, sdc["accel"])
    valid[0, cols] = ~sdc_spike
    check_crowd(valid, path)
    return Tracks(
        ids=np.concatenate([[SDC_ID], ids]).astype(object),
        x=x,
        y=y,
        heading=yaw,
        speed=v,
        accel=a,
        length=length,
        valid=valid,
    )


def load_unit(
    path: Path,
    criteria: Criteria,
    *,
    max_lateral_offset: float = MAX_LATERAL_OFFSET,
    max_heading_diff: float = MAX_HEADING_DIFF,
    max_fill_gap: float = MAX_FILL_GAP,
    sdc_length: float = SDC_LENGTH,
    sdc_center_offset: float = SDC_CENTER_OFFSET,
) -> list[Event]:
    """Events of one Waymo perception segment file.

    Args:
        path: a segment TFRecord.
        criteria: extraction criteria (``same_lane``: the corridor stands in for lanes, which are not known).
        max_lateral_offset: corridor half width: largest |lateral offset| of a leader's box centre from the
            follower's heading line [m].
        max_heading_diff: largest |heading difference| between follower and leader [deg].
        max_fill_gap: with ``criteria.require_valid`` False, vehicles unseen for up to this long [s] are
            interpolated across the gap; longer gaps still break events.
        sdc_length: length of the data-collection vehicle [m].
        sdc_center_offset: distance from the SDC's rear axle (its pose origin) forward to its box centre [m].
    """
    segment = read_segment(path)
    if len(segment["time"]) < 3:
        return []  # too short for any event, and for second-order speed differences
    tracks = segment_tracks(segment, path, sdc_length, sdc_center_offset)
    events = extract_events(
        tracks,
        criteria,
        dt=DT,
        source=SOURCE,
        recording=segment["name"],
        max_lateral_offset=max_lateral_offset,
        max_heading_diff=max_heading_diff,
        max_fill_gap=max_fill_gap,
    )
    check_events(path, events)
    return events


def no_events_hint(criteria: Criteria, options: dict[str, Any]) -> str:
    """Advice when no event was found: segments last about 20 s."""
    if criteria.min_duration > SEGMENT_DURATION - DT:
        return (
            f"perception segments last about {SEGMENT_DURATION:g} s, shorter than the "
            f"{criteria.min_duration:g} s duration criterion: lower it, e.g. --min-duration 15"
        )
    return ""
