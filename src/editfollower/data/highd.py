"""HighD drone recordings of German highways (Krajewski et al., ITSC 2018), 25 Hz.

A recording ``NN`` is three CSV files side by side, in the layout of the official highD tools:

- ``NN_tracks.csv``: one row per vehicle and frame: ``frame, id, x, y, width, height, xVelocity, yVelocity,
  xAcceleration, yAcceleration, frontSightDistance, backSightDistance, dhw, thw, ttc, precedingXVelocity,
  precedingId, followingId, leftPrecedingId, leftAlongsideId, leftFollowingId, rightPrecedingId,
  rightAlongsideId, rightFollowingId, laneId``. ``(x, y)`` is the top-left corner of the bounding box [m],
  ``width`` its length along x [m] (the vehicle's length), velocities [m/s] and accelerations [m/s^2] are signed
  along the image x axis, ``precedingId`` is the vehicle ahead in the same lane (0: none), frames count from 1.
- ``NN_tracksMeta.csv``: one row per vehicle: ``id, width, height, initialFrame, finalFrame, numFrames, class
  (Car or Truck), drivingDirection (1: upper lanes, toward -x; 2: lower lanes, toward +x), ...``.
- ``NN_recordingMeta.csv``: one row: ``id, frameRate [Hz], locationId, speedLimit, ...``.

How an event is measured (the choices this loader makes where the format leaves room):

- The gap comes from the boxes, in either direction: leader rear minus follower front along the direction of
  travel, ``s * (c_leader - c_follower) - (length_leader + length_follower) / 2`` with ``c = x + width / 2`` the
  box centre and ``s = +1`` toward +x (direction 2), ``-1`` toward -x (direction 1).
- The leader's speed, acceleration and box come from the leader's own row at the same frame (joined on
  ``(precedingId, frame)``), not from ``precedingXVelocity``. A frame where the leader has no row cannot be
  measured and ends the run whatever ``require_valid`` says; so does a missing frame of the follower.
- Speeds and accelerations are signed along the direction of travel (``s * xVelocity``, ``s * xAcceleration``). A
  speed a little below 0 there (tracking noise at standstill) is a measurement of standstill and is stored as 0;
  one further below than the standstill tolerance of :mod:`editfollower.data.plausibility` refuses the file, and
  so does a vehicle whose speeds add up against its ``drivingDirection``. ``xAcceleration`` is the release's own
  column and keeps the strict limit.
- ``dhw`` is only a cross-check. The highD format documentation calls it "the distance headway" (0 without a
  leader) without saying between which points; third-party code written against the real files treats it as the
  difference of the boxes' top-left x (rear to rear in direction 2, front to front in direction 1), which could
  not be checked on real data here. So no single convention is assumed: each file is matched against the usual
  ones (net gap, front to front, rear to rear, top-left x difference, centre to centre) and the one that explains
  most rows with a leader is taken. If none explains at least half of them within :data:`DHW_TOLERANCE`, the
  boxes, ids or directions are not in the highD layout and the file is refused. A row that disagrees with the
  file's convention (a tracking glitch, a wrong leader id) is an invalid sample: it breaks runs when
  ``criteria.require_valid``, and is kept, with the gap from the boxes, otherwise. A leader in the other
  carriageway is never usable.
- The follower keeps its lane: ``laneId`` is a key of :func:`~editfollower.data.common.find_runs` when
  ``criteria.same_lane``; the leader id always is.
- ``dt = 1 / frameRate`` from the recording meta file; ``t0 = (frame - 1) * dt`` of the event's first frame.
- The recording is the file name's prefix (``"01"`` for ``01_tracks.csv``); lengths and classes come from
  ``tracksMeta``.

The tracks file must agree with its meta file: every vehicle listed, as many rows as ``numFrames`` (a file cut at
a line boundary is caught here; one cut mid-row already fails to parse).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from editfollower.core.errors import DataError
from editfollower.core.types import Event
from editfollower.data.common import Criteria, find_runs, list_files, require_columns, require_finite
from editfollower.data.plausibility import check_events, check_plausible, speed_along_travel

SOURCE = "highd"
TRACKS_SUFFIX = "_tracks.csv"
TRACKS_META_SUFFIX = "_tracksMeta.csv"
RECORDING_META_SUFFIX = "_recordingMeta.csv"
#: The vehicle classes highD labels.
CLASSES = ("Car", "Truck")
#: Largest disagreement between ``dhw`` and the gap from the boxes that still counts as agreement [m]. The files
#: round positions to 0.01 m; 0.5 m is far below a vehicle length, so the conventions stay distinguishable.
DHW_TOLERANCE = 0.5  # [m]
#: Smallest share of rows with a leader whose ``dhw`` must match the boxes for the file to be in highD layout.
DHW_MIN_AGREEMENT = 0.5
#: Rows used to choose the file's ``dhw`` convention (evenly spread; the full check runs on the chosen one).
DHW_SAMPLE_ROWS = 20_000

_INT = pa.int64()
_FLOAT = pa.float64()
#: Columns this loader reads, with the type each is parsed as.
TRACKS_COLUMNS: dict[str, pa.DataType] = {
    "frame": _INT,
    "id": _INT,
    "x": _FLOAT,
    "width": _FLOAT,
    "xVelocity": _FLOAT,
    "xAcceleration": _FLOAT,
    "dhw": _FLOAT,
    "precedingId": _INT,
    "laneId": _INT,
}
TRACKS_META_COLUMNS: dict[str, pa.DataType] = {
    "id": _INT,
    "width": _FLOAT,
    "numFrames": _INT,
    "class": pa.string(),
    "drivingDirection": _INT,
}
RECORDING_META_COLUMNS: dict[str, pa.DataType] = {"frameRate": _FLOAT}


def discover(path: Path) -> list[Path]:
    """Every recording's ``NN_tracks.csv`` under ``path`` (or ``path`` itself, which must be one)."""
    path = Path(path)
    files = list_files(path, [f"*{TRACKS_SUFFIX}"], "HighD recordings")
    if path.is_file() and not path.name.endswith(TRACKS_SUFFIX):
        raise DataError(f"not a HighD tracks file (expected a name ending in {TRACKS_SUFFIX})", path)
    return files


def meta_paths(tracks: Path) -> tuple[Path, Path]:
    """``(NN_tracksMeta.csv, NN_recordingMeta.csv)`` beside ``NN_tracks.csv``."""
    prefix = recording_name(tracks)
    return tracks.with_name(prefix + TRACKS_META_SUFFIX), tracks.with_name(prefix + RECORDING_META_SUFFIX)


def unit_files(unit: Path) -> list[Path]:
    """Every file one recording reads: its tracks file and the two meta files beside it (what the extraction
    driver copies together from object storage)."""
    return [unit, *meta_paths(unit)]


def recording_name(tracks: Path) -> str:
    """The recording a tracks file belongs to: its name's prefix (``"01"`` for ``01_tracks.csv``)."""
    name = Path(tracks).name
    return name[: -len(TRACKS_SUFFIX)] if name.endswith(TRACKS_SUFFIX) else Path(tracks).stem


def read_columns(path: Path, columns: dict[str, pa.DataType], what: str) -> dict[str, np.ndarray]:
    """The named columns of one CSV as numpy arrays (strings as object arrays).

    Raises:
        DataError: a missing file or column, a file that does not parse (truncated mid-row, corrupt), no data
            rows, or a missing, NaN or infinite value in any of the columns.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"missing {what} file (expected beside the tracks file)", path)
    require_columns(_header(path), columns, path)
    options = pacsv.ConvertOptions(include_columns=list(columns), column_types=columns)
    try:
        table = pacsv.read_csv(path, convert_options=options)
    except (pa.ArrowInvalid, OSError) as error:
        raise DataError(f"cannot read as CSV; the file is truncated or corrupt ({error})", path) from None
    if table.num_rows == 0:
        raise DataError("file has a header but no data rows", path)
    out = {}
    for name, kind in columns.items():
        column = table.column(name)
        if column.null_count:
            row = int(np.flatnonzero(column.is_null().to_numpy(zero_copy_only=False))[0])
            raise DataError(
                f"column {name} has {column.null_count} missing or NaN value(s), first at data row {row}", path
            )
        values = column.to_numpy()
        if kind == _FLOAT:
            require_finite(values, name, path)
        out[name] = values
    return out


def _header(path: Path) -> list[str]:
    """Column names from the first line (read alone, so that a missing column is reported by name)."""
    with open(path, "rb") as file:
        line = file.readline().decode("utf-8-sig", errors="replace").strip()
    if not line:
        raise DataError("file is empty", path)
    return [name.strip().strip('"') for name in line.split(",")]


def read_frame_rate(path: Path) -> float:
    """``frameRate`` [Hz] of a ``NN_recordingMeta.csv``; a rate whose period is implausible is a DataError."""
    rate = read_columns(path, RECORDING_META_COLUMNS, "recording meta")["frameRate"]
    if len(rate) != 1 or not rate[0] > 0:
        raise DataError(f"expected one recording with a positive frameRate, got {rate.tolist()}", path)
    check_plausible(path, dt=1.0 / rate[0], what=f"frameRate {rate[0]:g} Hz")
    return float(rate[0])


def read_tracks_meta(path: Path) -> dict[str, np.ndarray]:
    """The per-vehicle table of a ``NN_tracksMeta.csv``, sorted by id; ``sign`` is +1 toward +x, -1 toward -x."""
    meta = read_columns(path, TRACKS_META_COLUMNS, "tracks meta")
    order = np.argsort(meta["id"], kind="stable")
    meta = {name: values[order] for name, values in meta.items()}
    repeated = meta["id"][1:][np.diff(meta["id"]) == 0]
    if repeated.size:
        raise DataError(f"vehicle {repeated[0]} is listed more than once", path)
    direction = meta["drivingDirection"]
    bad = ~np.isin(direction, (1, 2))
    if bad.any():
        raise DataError(f"drivingDirection must be 1 or 2, vehicle {meta['id'][bad][0]} has {direction[bad][0]}", path)
    meta["sign"] = np.where(direction == 2, 1.0, -1.0)
    return meta


def row_key(ids: np.ndarray, frame: np.ndarray, f0: int, span: int) -> np.ndarray:
    """(N,) int64 that sorts like (id, frame): ``id * span + frame - f0``, frames in [f0, f0 + span)."""
    return ids * span + (frame - f0)


def read_tracks(path: Path) -> dict[str, np.ndarray]:
    """The columns of a ``NN_tracks.csv`` this loader needs, sorted by (id, frame), and their ``key``
    (:func:`row_key` with the file's first frame and frame span)."""
    tracks = read_columns(path, TRACKS_COLUMNS, "tracks")
    # The magnitude now (a unit error is named before anything else); the sign once drivingDirection is joined.
    check_plausible(path, speed=np.abs(tracks["xVelocity"]), what="column xVelocity")
    check_plausible(path, acceleration=tracks["xAcceleration"], what="column xAcceleration")
    frame, ids = tracks["frame"], tracks["id"]
    f0, span = int(frame.min()), int(frame.max() - frame.min()) + 1
    if max(abs(int(ids.min())), abs(int(ids.max())), 1) * span >= 2**62:
        raise DataError("ids or frame numbers are too large to be highD ids", path)
    key = row_key(ids, frame, f0, span)
    if not (key[1:] > key[:-1]).all():  # highD files come sorted; sort only when they are not
        order = np.argsort(key, kind="stable")
        tracks = {name: values[order] for name, values in tracks.items()}
        key = key[order]
        twice = np.flatnonzero(key[1:] == key[:-1])
        if twice.size:
            row = int(twice[0])
            raise DataError(f"vehicle {tracks['id'][row]} has two rows for frame {tracks['frame'][row]}", path)
    tracks["key"] = key
    return tracks


def vehicle_lookup(ids: np.ndarray, vehicle_ids: np.ndarray) -> np.ndarray:
    """(N,) index into ``vehicle_ids`` (sorted, unique) of each of ``ids``, -1 where absent."""
    lo, hi = int(vehicle_ids[0]), int(vehicle_ids[-1])
    if lo >= 0 and hi <= 16 * len(vehicle_ids) + 4096:  # highD ids count from 1: a dense table is one gather
        table = np.full(hi + 2, -1, dtype=np.int64)
        table[vehicle_ids] = np.arange(len(vehicle_ids))
        return table[np.clip(ids, -1, hi + 1)]
    slot = np.minimum(np.searchsorted(vehicle_ids, ids), len(vehicle_ids) - 1)
    return np.where(vehicle_ids[slot] == ids, slot, -1)


def join_leader(tracks: dict[str, np.ndarray], starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each row's leader (``precedingId``) at the same frame.

    Args:
        tracks: columns sorted by (id, frame), with ``key`` from :func:`read_tracks`.
        starts: (V,) first row of each vehicle.

    Returns:
        ``(row, vehicle)``: (N,) row of the leader at that frame and its vehicle index, -1 where there is no
        leader or the leader has no row at that frame.
    """
    frame, pid, ids = tracks["frame"], tracks["precedingId"], tracks["id"]
    lv = np.where(pid != 0, vehicle_lookup(pid, ids[starts]), -1)
    # Tracks are normally complete, so the leader's row is its first row plus the frame difference; the row is
    # right when it holds the leader at that frame.
    base = starts - frame[starts]  # (V,)
    row = np.clip(base[np.maximum(lv, 0)] + frame, 0, len(frame) - 1)
    hit = (lv >= 0) & (ids[row] == pid) & (frame[row] == frame)
    miss = np.flatnonzero((lv >= 0) & ~hit)
    if miss.size:  # the leader's track has missing frames: look these rows up by (id, frame)
        key = tracks["key"]
        f0 = int(frame.min())
        wanted = row_key(pid[miss], frame[miss], f0, int(frame.max()) - f0 + 1)
        found = np.minimum(np.searchsorted(key, wanted), len(key) - 1)
        ok = key[found] == wanted
        row[miss[ok]] = found[ok]
        hit[miss[ok]] = True
    return np.where(hit, row, -1), np.where(hit, lv, -1)


def box_gap(x: np.ndarray, length: np.ndarray, sign: np.ndarray, leader: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bumper-to-bumper gap [m] and leader length [m] for every row with a leader row.

    Args:
        x, length: (N,) top-left x and box length along x [m].
        sign: (N,) direction of travel, +1 toward +x, -1 toward -x.
        leader: (N,) leader row, -1 where none.

    Returns:
        ``(gap, leader_length)``, both (N,), NaN where ``leader`` is -1.
    """
    has = leader >= 0
    lead = np.where(has, leader, 0)
    centre = x + 0.5 * length
    leader_length = np.where(has, length[lead], np.nan)
    gap = sign * (centre[lead] - centre) - 0.5 * (leader_length + length)
    return gap, leader_length


#: What ``dhw`` may measure; the file's convention is the one that matches most rows.
DHW_CONVENTIONS = ("net gap", "front to front", "rear to rear", "top-left x difference", "centre to centre")


def dhw_offset(convention: str, length: np.ndarray, leader_length: np.ndarray, sign: np.ndarray) -> np.ndarray:
    """``dhw - gap`` [m] under one of :data:`DHW_CONVENTIONS`, from the follower's and the leader's box lengths
    [m] and the direction of travel (all of one shape)."""
    if convention == "net gap":
        return np.zeros_like(length)
    if convention == "front to front":
        return leader_length
    if convention == "rear to rear":
        return length
    if convention == "top-left x difference":  # rear to rear toward +x, front to front toward -x
        return np.where(sign > 0, length, leader_length)
    if convention == "centre to centre":
        return 0.5 * (length + leader_length)
    raise ValueError(f"unknown dhw convention {convention!r}")


def dhw_agrees(
    dhw: np.ndarray,
    gap: np.ndarray,
    length: np.ndarray,
    leader_length: np.ndarray,
    sign: np.ndarray,
    checked: np.ndarray,
    path: Path,
) -> np.ndarray:
    """(N,) bool: ``dhw`` [m] matches the gap [m] from the boxes under the file's convention (True where not
    ``checked``, the rows with a usable leader).

    Raises:
        DataError: no convention explains at least :data:`DHW_MIN_AGREEMENT` of the checked rows (a wrong layout).
    """
    rows = np.flatnonzero(checked)
    if rows.size == 0:
        return np.ones(len(dhw), dtype=bool)
    sample = rows[np.unique(np.linspace(0, len(rows) - 1, min(len(rows), DHW_SAMPLE_ROWS)).astype(np.int64))]
    lengths = length[sample], leader_length[sample], sign[sample]
    residual = dhw[sample] - gap[sample]
    share = {c: float(np.mean(np.abs(residual - dhw_offset(c, *lengths)) <= DHW_TOLERANCE)) for c in DHW_CONVENTIONS}
    best = max(share, key=share.__getitem__)
    if share[best] < DHW_MIN_AGREEMENT:
        raise DataError(
            f"dhw contradicts the gap computed from the bounding boxes in {100 * (1 - share[best]):.0f}% of the rows "
            f"with a leader under every distance-headway convention (tolerance {DHW_TOLERANCE:g} m): the columns are "
            "not in the highD layout (x, y the top-left corner, width the length along x, precedingId the vehicle "
            "ahead, the tracksMeta of this recording)",
            path,
        )
    residual = dhw - gap - dhw_offset(best, length, leader_length, sign)
    return ~(np.abs(residual) > DHW_TOLERANCE) | ~checked  # NaN gaps (no leader) compare False


def _classes(classes: Sequence[str] | str) -> tuple[str, ...]:
    classes = (classes,) if isinstance(classes, str) else tuple(classes)
    unknown = [c for c in classes if c not in CLASSES]
    if unknown or not classes:
        raise DataError(f"classes must name highD vehicle classes ({', '.join(CLASSES)}), got {list(classes)}")
    return classes


def vehicle_blocks(
    tracks: dict[str, np.ndarray], meta: dict[str, np.ndarray], path: Path, meta_path: Path
) -> tuple[np.ndarray, np.ndarray]:
    """Each vehicle's block of rows, checked against its meta file.

    Args:
        tracks: columns sorted by (id, frame); meta: from :func:`read_tracks_meta`.

    Returns:
        ``(starts, slot)``: (V,) first row of each vehicle and its row in ``meta``.

    Raises:
        DataError: a vehicle the meta file does not list, a row count other than ``numFrames`` (a file cut at a
            line boundary), or a vehicle moving against its ``drivingDirection``.
    """
    ids = tracks["id"]
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    counts = np.diff(np.r_[starts, len(ids)])
    vehicle_ids = ids[starts]
    slot = np.minimum(np.searchsorted(meta["id"], vehicle_ids), len(meta["id"]) - 1)
    unlisted = meta["id"][slot] != vehicle_ids
    if unlisted.any():
        raise DataError(
            f"vehicle {vehicle_ids[unlisted][0]} of {path.name} is not listed ({int(unlisted.sum())} vehicle(s) "
            "missing): the meta file belongs to another recording",
            meta_path,
        )
    short = np.flatnonzero(counts != meta["numFrames"][slot])
    if short.size:
        i = short[0]
        raise DataError(
            f"vehicle {vehicle_ids[i]} has {counts[i]} rows but {meta_path.name} gives numFrames="
            f"{meta['numFrames'][slot[i]]} ({short.size} vehicle(s) disagree): the file is truncated or rows are "
            "missing",
            path,
        )
    against = np.flatnonzero(np.add.reduceat(tracks["xVelocity"], starts) * meta["sign"][slot] < 0)
    if against.size:
        i = against[0]
        raise DataError(
            f"vehicle {vehicle_ids[i]} moves against its drivingDirection {meta['drivingDirection'][slot[i]]} "
            f"({against.size} vehicle(s)): the meta file belongs to another recording",
            meta_path,
        )
    return starts, slot


def load_unit(path: Path, criteria: Criteria, *, classes: Sequence[str] = CLASSES) -> list[Event]:
    """Events of one highD recording.

    Args:
        path: the recording's ``NN_tracks.csv``; ``NN_tracksMeta.csv`` and ``NN_recordingMeta.csv`` lie beside it.
        criteria: extraction criteria.
        classes: vehicle classes kept as followers (``"Car"``, ``"Truck"``). The leader's class is not filtered:
            a car behind a truck is the car's event; ``Event.leader_class`` says what it follows.

    Returns:
        Events in (follower id, frame) order.

    Raises:
        DataError: a missing file or column, NaN, a value beyond physics (:mod:`editfollower.data.plausibility`),
            a truncated or corrupt file, a meta file that does not describe the tracks, or ``dhw`` that contradicts
            the boxes (see the module doc).
    """
    path = Path(path)
    classes = _classes(classes)
    tracks_meta_path, recording_meta_path = meta_paths(path)
    dt = 1.0 / read_frame_rate(recording_meta_path)
    meta = read_tracks_meta(tracks_meta_path)
    t = read_tracks(path)
    check_plausible(path, duration=float(np.ptp(t["frame"])) * dt, what="column frame")
    starts, slot = vehicle_blocks(t, meta, path, tracks_meta_path)
    vehicle = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(t["id"])]))  # (N,) vehicle of each row
    sign_v = meta["sign"][slot]  # (V,) +1 toward +x, -1 toward -x
    sign = sign_v[vehicle]
    speed = speed_along_travel(path, sign * t["xVelocity"], what="column xVelocity")  # (N,) [m/s]

    leader, leader_vehicle = join_leader(t, starts)
    usable = (leader >= 0) & (sign_v[np.maximum(leader_vehicle, 0)] == sign)  # a leader in the same carriageway
    gap, leader_length = box_gap(t["x"], t["width"], sign, leader)
    agree = dhw_agrees(t["dhw"], gap, t["width"], leader_length, sign, usable, path)
    ok = usable & np.isin(meta["class"][slot], classes)[vehicle] & (gap > criteria.min_gap)
    if criteria.require_valid:
        ok &= agree
    keys = [t["id"], t["precedingId"]] + ([t["laneId"]] if criteria.same_lane else [])
    runs = find_runs(t["frame"], keys, ok, criteria.min_samples(dt))
    if not runs:
        return []

    # One gather per column into arrays holding the event rows only, so events do not keep the whole file alive.
    begin, end = (np.asarray(r, dtype=np.int64) for r in zip(*runs, strict=True))
    offsets = np.r_[0, np.cumsum(end - begin)]
    rows = np.repeat(begin - offsets[:-1], end - begin) + np.arange(offsets[-1])
    lead = leader[rows]
    packed = {
        "gap": gap[rows],
        "v_follower": speed[rows],
        "v_leader": speed[lead],
        "a_follower": sign[rows] * t["xAcceleration"][rows],
        "a_leader": sign[rows] * t["xAcceleration"][lead],
    }
    recording = recording_name(path)
    events = []
    for i, (b, e) in enumerate(zip(offsets[:-1].tolist(), offsets[1:].tolist(), strict=True)):
        row = begin[i]
        fid, lid, frame = int(t["id"][row]), int(t["precedingId"][row]), int(t["frame"][row])
        fm, lm = slot[vehicle[row]], slot[leader_vehicle[row]]
        events.append(
            Event(
                event_id=f"{SOURCE}/{recording}/{fid}-{lid}/{frame}",
                source=SOURCE,
                recording=recording,
                follower_id=str(fid),
                leader_id=str(lid),
                dt=dt,
                t0=(frame - 1) * dt,
                **{name: values[b:e] for name, values in packed.items()},
                follower_length=float(meta["width"][fm]),
                leader_length=float(meta["width"][lm]),
                follower_class=str(meta["class"][fm]),
                leader_class=str(meta["class"][lm]),
            )
        )
    check_events(path, events)
    return events


def no_events_hint(criteria: Criteria, options: dict[str, Any]) -> str:
    """Advice when a highD extraction finds nothing."""
    hint = (
        "highD vehicles stay in view for a median of about 13.6 s over a ~420 m section, so few follow one leader "
        f"for {criteria.min_duration:g} s in free flow; a shorter min_duration finds more"
    )
    classes = options.get("classes")
    if classes is not None and tuple(classes) != CLASSES:
        hint += f"; only followers of class {', '.join(classes)} were kept"
    return hint
