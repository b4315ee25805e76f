"""NGSIM vehicle trajectories (US-101, I-80, Lankershim Boulevard, Peachtree Street).

One CSV per recording (the per-location release, header ``Vehicle_ID, Frame_ID, Total_Frames, Global_Time,
Local_X, Local_Y, Global_X, Global_Y, v_Length, v_Width, v_Class, v_Vel, v_Acc, Lane_ID, Preceding, Following,
Space_Headway, Time_Headway``), or the combined file of the US DOT data portal, which writes ``v_length`` in
lower case, adds ``O_Zone, D_Zone, Int_ID, Section_ID, Direction, Movement`` and a ``Location`` column
(``us-101``, ``i-80``, ``lankershim``, ``peachtree``) and repeats some rows verbatim (a repeat is dropped; two
rows of one vehicle at one frame and time that differ in any value contradict each other and the file is
refused). Column names are matched
without regard to case, so both releases read the same way. The header-less, space-separated ``.txt`` files of
the original release are not read: use the ``.csv`` files.

Units: feet, ft/s, ft/s^2, 10 Hz frames; ``Local_Y`` is the front bumper along the section; ``Preceding`` is the
vehicle ahead in the same lane, 0 when there is none; ``Global_Time`` is epoch milliseconds.

Extraction, per follower row with a leader:

- the leader's own row at the same frame gives its position, length, speed and acceleration;
  ``gap = (Local_Y[leader] - Local_Y[follower]) * direction - v_length[leader]``, converted to metres, where
  ``direction`` is +1 for a vehicle whose ``Local_Y`` grows over its track (every freeway vehicle) and -1 for
  one driving the other way (arterial sections record both directions in one frame);
- the front-to-front distance must agree with the file's ``Space_Headway`` within ``headway_tolerance``; a
  sample that does not is invalid (the two rows disagree about who is where);
- runs break at a change of follower, leader (``Preceding``) or, with ``same_lane``, ``Lane_ID``, at a missing
  frame, and at an invalid sample.

``require_valid=False`` keeps samples that fail the ``Space_Headway`` cross-check. A sample whose leader has no
row at that frame never has a gap, so it always breaks the run.

Recordings: ``recording`` is the file stem, plus ``/<Location>`` when the file has a ``Location`` column; vehicle
ids are per location. Where one location reuses a ``Vehicle_ID`` at the same ``Frame_ID`` with another
``Global_Time`` (several 15-minute periods in one file whose vehicle and frame numbers overlap), each period
becomes its own recording ``<stem>/<Location>/<UTC start of its frame clock>``, found from
``Global_Time - 100 ms * Frame_ID``, which is constant within one period (as in the released rows, where
``Global_Time`` advances 100 ms per frame).

Units are checked, not assumed: the median ``v_length`` must look like feet (cars are 14-16 ft; a median below
8 means the file is already in metres: pass ``units="m"``), speeds and accelerations after conversion must be plausible
(:mod:`editfollower.data.plausibility`), and ``v_Vel`` must agree with the frame-to-frame motion of ``Local_Y``
(summed along each track, within :data:`SPEED_POSITION_RATIO`): a speed column in mph (a ratio of 1.47) or m/s
against positions in feet is refused with a message naming the unit it looks like, never stored. A km/h column
read as ft/s is only 10 % off and cannot be told from the values: such a file passes unnoticed. ``v_Vel`` is
derived from noisy positions, so it may read a little below 0 at standstill: within the standstill tolerance it is
stored as 0.
``v_Acc`` is the release's own column and keeps the strict limit.
"""

from __future__ import annotations

import csv
import datetime as dt_module
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from editfollower.core.errors import DataError
from editfollower.core.types import Event
from editfollower.data.common import Criteria, find_runs, list_files, require_finite
from editfollower.data.plausibility import check_events, check_plausible, speed_along_travel

DT = 0.1  # [s] NGSIM frames are 1/10 s
FOOT = 0.3048  # [m]
FRAME_MS = 100  # [ms] Global_Time step of one frame
#: numeric columns read from every file (canonical spelling; matched case-insensitively)
NUMERIC = (
    "Vehicle_ID",
    "Frame_ID",
    "Global_Time",
    "Local_Y",
    "v_Length",
    "v_Class",
    "v_Vel",
    "v_Acc",
    "Lane_ID",
    "Preceding",
    "Space_Headway",
)
INTEGER = ("Vehicle_ID", "Frame_ID", "Global_Time", "v_Class", "Lane_ID", "Preceding")
#: largest integer column value read: every integer below it is exact as a float64 and fits an int64
MAX_INTEGER = 2**53
LOCATION = "Location"
CLASSES = {1: "Motorcycle", 2: "Car", 3: "Truck"}
#: a file whose median vehicle length is below this, read as feet, is in metres (and above it, read as metres,
#: in feet): no fleet's median vehicle is 8 ft (2.4 m) or 8 m long
LENGTH_UNIT_THRESHOLD = 8.0
#: accepted range of (Local_Y motion) / (v_Vel * dt). In one unit the ratio is 1 up to noise; mph beside feet gives
#: 5280 / 3600 = 1.47, m/s beside feet 3.28 (and their inverses for feet beside metres), all outside it. km/h beside
#: feet (0.91 ft/s per km/h, a ratio of 1.10) cannot be told from noise.
SPEED_POSITION_RATIO = (0.8, 1.25)
#: the speed units a mismatch is named after: ft/s (or m/s) per unit -> its name, for the message
SPEED_UNIT_RATIOS = {5280 / 3600: "mph", 1 / FOOT: "m/s", 1000 / 3600 / FOOT: "km/h"}
UNITS = {"ft": FOOT, "m": 1.0}


def discover(path: Path) -> list[Path]:
    """Every NGSIM trajectory CSV under ``path`` (or ``path`` itself)."""
    return list_files(path, ["*.csv"], "NGSIM trajectory CSV files")


def no_events_hint(criteria: Criteria, options: dict) -> str:
    """Advice when nothing was found."""
    return (
        "NGSIM events need a Preceding vehicle whose own row exists at every frame and whose position agrees with "
        "Space_Headway; try headway_tolerance=None, criteria.same_lane=False or a shorter min_duration"
    )


def header(path: Path) -> list[str]:
    """The column names of the first line; an empty or unreadable file is a DataError."""
    try:
        with open(path, newline="", encoding="utf-8-sig", errors="replace") as file:
            names = next(csv.reader(file), [])
    except OSError as error:
        raise DataError(f"cannot read ({error})", path) from None
    if not names:
        raise DataError("file is empty", path)
    return [name.strip() for name in names]


def read_table(path: Path) -> tuple[dict[str, np.ndarray], np.ndarray | None, list[str]]:
    """The numeric columns as float arrays (canonical names), and location codes with their names.

    Returns:
        ``(columns, location, names)``: ``columns[name]`` is (N,) float64; ``location`` is (N,) int64 codes into
        ``names``, or None when the file has no ``Location`` column.
    """
    names = header(path)
    by_lower = {name.lower(): name for name in names}
    missing = [c for c in NUMERIC if c.lower() not in by_lower]
    if missing:
        raise DataError(f"missing column(s) {', '.join(missing)} (not an NGSIM trajectory file?)", path)
    actual = {c: by_lower[c.lower()] for c in NUMERIC}
    has_location = LOCATION.lower() in by_lower
    include = list(actual.values()) + ([by_lower[LOCATION.lower()]] if has_location else [])
    types = {name: pa.float64() for name in actual.values()}
    if has_location:
        types[by_lower[LOCATION.lower()]] = pa.string()
    try:
        table = pacsv.read_csv(
            path,
            read_options=pacsv.ReadOptions(use_threads=True),
            convert_options=pacsv.ConvertOptions(include_columns=include, column_types=types, strings_can_be_null=True),
        )
    except (pa.ArrowInvalid, OSError) as error:
        raise DataError(f"cannot read as an NGSIM CSV ({error})", path) from None
    if table.num_rows == 0:
        raise DataError("file has a header but no data rows", path)
    columns = {}
    for canonical, name in actual.items():
        values = table.column(name).to_numpy(zero_copy_only=False).astype(np.float64, copy=False)
        require_finite(values, name, path)
        if canonical in INTEGER and (values != np.round(values)).any():
            raise DataError(f"column {name} holds non-integer values", path)
        if canonical in INTEGER and (np.abs(values) >= MAX_INTEGER).any():
            raise DataError(f"column {name} holds integers of {MAX_INTEGER:.3g} or more, too large for an id", path)
        columns[canonical] = values
    location, location_names = None, []
    if has_location:
        encoded = table.column(by_lower[LOCATION.lower()]).combine_chunks().dictionary_encode()
        location = encoded.indices.fill_null(len(encoded.dictionary)).to_numpy(zero_copy_only=False).astype(np.int64)
        location_names = [str(name).strip() for name in encoded.dictionary.to_pylist()] + [""]
    return columns, location, location_names


def check_length_unit(length: np.ndarray, units: str, path: Path) -> None:
    """Refuse vehicle lengths that cannot be in ``units`` (feet or metres)."""
    median = float(np.median(length))
    if units == "ft" and median < LENGTH_UNIT_THRESHOLD:
        raise DataError(
            f"v_Length has a median of {median:.2f}, read as feet: vehicles of 1.5-8 ft do not exist (a car is "
            "14-16 ft), so the file is already in metres; pass units='m'",
            path,
        )
    if units == "m" and median > LENGTH_UNIT_THRESHOLD:
        raise DataError(
            f"v_Length has a median of {median:.2f}, read as metres: the file is in feet; pass units='ft'", path
        )


def check_speed_matches_positions(
    y: np.ndarray, v: np.ndarray, step: np.ndarray, direction: np.ndarray, path: Path
) -> None:
    """Refuse a speed column whose unit differs from the positions' (both in the file's units), naming the unit
    the ratio of the two points to (mph, m/s or km/h).

    Args:
        y: (N,) ``Local_Y`` sorted by vehicle and frame.
        v: (N,) ``v_Vel`` in the same order.
        step: (N-1,) True where row i+1 is the same vehicle one frame after row i.
        direction: (N,) +1 or -1, the row's direction of travel (:func:`track_direction`).
    """
    moving = step & (v[:-1] > 1.0) & (v[1:] > 1.0)
    if moving.sum() < 20:
        return
    # signed motion along the track: position noise cancels in the sum (absolute steps would add it up)
    travelled = abs(float((np.diff(y) * direction[:-1])[moving].sum()))
    implied = float(((v[:-1] + v[1:]) / 2)[moving].sum()) * DT
    ratio = travelled / implied
    low, high = SPEED_POSITION_RATIO
    if not low <= ratio <= high:
        factor, unit = min((abs(np.log(ratio / k)), name) for k, name in SPEED_UNIT_RATIOS.items())
        hint = f" (a ratio of {ratio:.2f} is what {unit} beside feet gives)" if factor < 0.1 else ""
        raise DataError(
            f"v_Vel disagrees with the motion of Local_Y: vehicles move {ratio:.2f} times the distance their speed "
            f"implies, so speeds and positions are in different units{hint}; convert v_Vel to the positions' "
            "unit per second (ft/s, or m/s with units=m)",
            path,
        )


def split_periods(
    location: np.ndarray, vehicle: np.ndarray, frame: np.ndarray, clock: np.ndarray
) -> tuple[np.ndarray, list[str]] | None:
    """Period codes where one location reuses (vehicle, frame) at another time, else None.

    Rows must be sorted by (location, vehicle, frame, clock) with verbatim repeats already dropped.

    Returns:
        ``(period, labels)``: (N,) int codes and the UTC start of each period's frame clock; None when no
        (location, vehicle, frame) occurs twice.
    """
    same = (location[1:] == location[:-1]) & (vehicle[1:] == vehicle[:-1]) & (frame[1:] == frame[:-1])
    if not same.any():
        return None
    # The frame clock's start, rounded to 1 s: constant within one period's file, different between periods.
    start = np.round((clock - FRAME_MS * frame) / 1000.0).astype(np.int64)
    starts, period = np.unique(start, return_inverse=True)
    return period.reshape(-1), [period_label(int(s)) for s in starts]


def period_label(start_s: int) -> str:
    """UTC start of a period's frame clock, for recording names."""
    return dt_module.datetime.fromtimestamp(start_s, tz=dt_module.timezone.utc).strftime("%Y%m%dT%H%M%SZ")


def sort_rows(
    columns: dict[str, np.ndarray], location: np.ndarray | None, path: Path
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Rows sorted by (location, period, vehicle, frame), verbatim repeats dropped.

    Args:
        columns: (N,) numeric columns from :func:`read_table`, in file order.
        location: (N,) location codes, or None when the file has no ``Location`` column.

    Returns:
        ``(columns, location, vehicle, frame, period, period_names)``: the columns in sorted order, (M,) int64
        location codes, vehicle ids, frames and period codes, and the label of each period (``[""]`` when the file
        holds one period).

    Raises:
        DataError: two rows of one vehicle at one frame that contradict each other.
    """
    loc = np.zeros(len(columns["Frame_ID"]), dtype=np.int64) if location is None else location
    vehicle = columns["Vehicle_ID"].astype(np.int64)
    frame = columns["Frame_ID"].astype(np.int64)
    if len(frame):  # frames count 0.1 s steps from the recording's start
        check_plausible(path, duration=float(np.abs(frame).max()) * FRAME_MS / 1000, what="column Frame_ID")
    clock = columns["Global_Time"].astype(np.int64)
    order = np.lexsort((clock, frame, vehicle, loc))
    loc, vehicle, frame, clock = loc[order], vehicle[order], frame[order], clock[order]
    # The portal's combined file repeats some rows: same vehicle, frame and time. Keep the first.
    differs = (loc[1:] != loc[:-1]) | (vehicle[1:] != vehicle[:-1]) | (frame[1:] != frame[:-1])
    keep = np.concatenate([[True], differs | (clock[1:] != clock[:-1])])
    if not keep.all():
        require_verbatim_repeats(columns, order, ~keep[1:], path)
        order, loc, vehicle, frame, clock = order[keep], loc[keep], vehicle[keep], frame[keep], clock[keep]
    columns = {name: values[order] for name, values in columns.items()}

    periods = split_periods(loc, vehicle, frame, clock)
    if periods is None:
        period = np.zeros(len(frame), dtype=np.int64)
        period_names = [""]
    else:
        period, period_names = periods
        order = np.lexsort((frame, vehicle, period, loc))
        loc, vehicle, frame, period = loc[order], vehicle[order], frame[order], period[order]
        columns = {name: values[order] for name, values in columns.items()}
        clash = (
            (loc[1:] == loc[:-1])
            & (period[1:] == period[:-1])
            & (vehicle[1:] == vehicle[:-1])
            & (frame[1:] == frame[:-1])
        )
        if clash.any():
            row = int(np.flatnonzero(clash)[0])
            raise DataError(
                f"vehicle {vehicle[row]} has two different rows at frame {frame[row]} of the same recording", path
            )
    return columns, loc, vehicle, frame, period, period_names


def load_unit(
    path: Path,
    criteria: Criteria,
    *,
    units: str = "ft",
    headway_tolerance: float | None = 1.0,
) -> list[Event]:
    """Events of one NGSIM trajectory CSV.

    Args:
        path: the CSV file.
        criteria: extraction criteria.
        units: length unit of the file, ``"ft"`` (every NGSIM release) or ``"m"`` (a file converted by someone
            else); speeds are then ft/s or m/s. The loader refuses a file whose vehicle lengths contradict it.
        headway_tolerance: largest accepted difference [m] between the front-to-front distance computed from
            the two vehicles' ``Local_Y`` and the file's ``Space_Headway``; None skips the cross-check. A file in
            which most samples disagree is refused (its ``Local_Y`` or ``Space_Headway`` means something else).

    Returns:
        Events in the order (location, follower, frame); arrays in SI units.
    """
    if units not in UNITS:
        raise DataError(f"units must be one of {', '.join(UNITS)}, got {units!r}", path)
    to_m = UNITS[units]
    c, location, location_names = read_table(path)
    check_length_unit(c["v_Length"], units, path)
    # The speed to store [m/s], a column of its own so that the row sorting below carries it along.
    c["speed"] = speed_along_travel(path, c["v_Vel"] * to_m, what="column v_Vel", unit=f"{units}/s")
    check_plausible(path, acceleration=c["v_Acc"] * to_m, what="column v_Acc")

    c, loc, vehicle, frame, period, period_names = sort_rows(c, location, path)
    # One group per (location, period), the scope of vehicle ids; rows are sorted by both.
    new_group = np.concatenate([[True], (loc[1:] != loc[:-1]) | (period[1:] != period[:-1])])
    group = np.cumsum(new_group) - 1
    names = location_names if location is not None else None
    recordings = recording_names(path.stem, names, period_names, loc[new_group], period[new_group])

    same_track = (group[1:] == group[:-1]) & (vehicle[1:] == vehicle[:-1])
    step = same_track & (np.diff(frame) == 1)
    direction = track_direction(same_track, c["Local_Y"])
    check_speed_matches_positions(c["Local_Y"], c["v_Vel"], step, direction, path)

    leader_row, found = leader_rows(group, vehicle, frame, c["Preceding"].astype(np.int64), path)
    front_to_front = direction * (c["Local_Y"][leader_row] - c["Local_Y"])  # [file units]
    gap = (front_to_front - c["v_Length"][leader_row]) * to_m  # [m]
    ok = found & (gap > criteria.min_gap)  # speeds are >= 0: checked above
    if headway_tolerance is not None:
        agrees = headway_agrees(front_to_front, c["Space_Headway"], found, to_m, headway_tolerance, path)
        if criteria.require_valid:
            ok &= agrees
    keys = [group, vehicle, c["Preceding"]]
    if criteria.same_lane:
        keys.append(c["Lane_ID"])
    runs = find_runs(frame, keys, ok, criteria.min_samples(DT))

    rows = SortedRows(c, vehicle, frame, gap, leader_row, to_m)
    events = [rows.event(start, stop, recordings[group[start]]) for start, stop in runs]
    check_events(path, events)
    return events


def recording_names(
    stem: str,
    location_names: list[str] | None,
    period_names: list[str],
    group_location: np.ndarray,
    group_period: np.ndarray,
) -> list[str]:
    """The recording name of each (location, period) group: ``<stem>[/<Location>][/<period start>]``.

    Args:
        location_names: the name of each location code, or None when the file has no ``Location`` column.
        period_names: the label of each period code (``[""]`` for a file of one period).
        group_location, group_period: (G,) the location and period code of each group.
    """
    names = []
    for loc, period in zip(group_location, group_period, strict=True):
        location = location_names[loc] if location_names is not None else ""
        names.append("/".join(part for part in (stem, location, period_names[period]) if part))
    return names


def headway_agrees(
    front_to_front: np.ndarray, space_headway: np.ndarray, found: np.ndarray, to_m: float, tolerance: float, path: Path
) -> np.ndarray:
    """(N,) True where the computed front-to-front distance agrees with ``Space_Headway`` within ``tolerance``.

    Args:
        front_to_front, space_headway: (N,) distances [file units].
        found: (N,) True where the row has a leader row at its frame.
        to_m: metres per file unit; tolerance [m].

    Raises:
        DataError: most of at least 10 samples with a leader disagree (the columns mean something else here).
    """
    agrees = np.abs(front_to_front - space_headway) * to_m <= tolerance
    checked = int(found.sum())
    disagree = int((found & ~agrees).sum())
    if checked >= 10 and disagree > checked / 2:
        raise DataError(
            f"{disagree} of {checked} samples with a leader disagree with Space_Headway by more than "
            f"{tolerance:g} m: Local_Y is not the front bumper or Space_Headway is not front-to-front "
            "here; pass headway_tolerance=None to skip the cross-check",
            path,
        )
    return agrees


@dataclass(frozen=True)
class SortedRows:
    """The sorted rows of one file, from which each run becomes an :class:`Event`.

    Attributes:
        columns: (N,) numeric columns in sorted order, with ``speed`` [m/s].
        vehicle, frame: (N,) int64 vehicle ids and frames.
        gap: (N,) bumper-to-bumper gap [m] to the row's leader.
        leader_row: (N,) the row of each row's leader at the same frame.
        to_m: metres per file unit.
    """

    columns: dict[str, np.ndarray]
    vehicle: np.ndarray
    frame: np.ndarray
    gap: np.ndarray
    leader_row: np.ndarray
    to_m: float

    def event(self, start: int, stop: int, recording: str) -> Event:
        """The event of rows ``start:stop`` (one follower behind one leader, consecutive frames)."""
        c, to_m = self.columns, self.to_m
        rows = slice(start, stop)
        lead = self.leader_row[rows]
        follower, leader = int(self.vehicle[start]), int(c["Preceding"][start])
        frame0 = self.frame[start]
        return Event(
            event_id=f"ngsim/{recording}/{follower}-{leader}/{frame0}",
            source="ngsim",
            recording=recording,
            follower_id=str(follower),
            leader_id=str(leader),
            dt=DT,
            t0=float(frame0 * DT),
            gap=self.gap[rows],
            v_follower=c["speed"][rows],
            v_leader=c["speed"][lead],
            a_follower=c["v_Acc"][rows] * to_m,
            a_leader=c["v_Acc"][lead] * to_m,
            follower_length=float(c["v_Length"][start] * to_m),
            leader_length=float(c["v_Length"][lead[0]] * to_m),
            follower_class=vehicle_class(c["v_Class"][start]),
            leader_class=vehicle_class(c["v_Class"][lead[0]]),
        )


def require_verbatim_repeats(columns: dict[str, np.ndarray], order: np.ndarray, repeat: np.ndarray, path: Path) -> None:
    """Refuse two rows of one vehicle at one frame and time that differ (another position, speed...).

    Args:
        columns: (N,) numeric columns in file order.
        order: (N,) rows sorted by (location, vehicle, frame, time).
        repeat: (N-1,) True where sorted row i+1 has the same (location, vehicle, frame, time) as row i.
    """
    first, second = order[:-1][repeat], order[1:][repeat]
    for name, values in columns.items():
        conflict = values[first] != values[second]
        if conflict.any():
            i = int(np.flatnonzero(conflict)[0])
            a, b = int(first[i]), int(second[i])
            raise DataError(
                f"vehicle {int(columns['Vehicle_ID'][a])} has two different rows at frame {int(columns['Frame_ID'][a])}"
                f" and Global_Time {int(columns['Global_Time'][a])}: {name} is {values[a]:g} in data row {a} and "
                f"{values[b]:g} in data row {b}",
                path,
            )


def leader_rows(
    group: np.ndarray, vehicle: np.ndarray, frame: np.ndarray, preceding: np.ndarray, path: Path
) -> tuple[np.ndarray, np.ndarray]:
    """Row of each row's leader at the same frame.

    Rows must be sorted by (group, vehicle, frame) and unique in that key.

    Returns:
        ``(row, found)``: (N,) int index (0 where there is no leader row) and (N,) bool.
    """
    frame0 = frame - frame.min()
    n_groups, n_frames = int(group.max()) + 1, int(frame0.max()) + 1
    low = int(min(vehicle.min(), preceding.min()))
    own_rank, lead_rank = vehicle - low, preceding - low
    n_ids = int(max(vehicle.max(), preceding.max())) - low + 1
    if n_groups * n_ids * n_frames >= 2**62:  # sparse huge ids: index by rank instead (slower, sorts 2N ids)
        ids, ranks = np.unique(np.concatenate([vehicle, preceding]), return_inverse=True)
        own_rank, lead_rank = ranks[: len(vehicle)], ranks[len(vehicle) :]
        n_ids = len(ids)
    if n_groups * n_ids * n_frames >= 2**62:
        raise DataError("too many vehicles and frames to index in one file; split it by location", path)
    own = (group * n_ids + own_rank) * n_frames + frame0
    wanted = (group * n_ids + lead_rank) * n_frames + frame0
    at = np.minimum(np.searchsorted(own, wanted), len(own) - 1)
    found = (preceding != 0) & (own[at] == wanted)
    return np.where(found, at, 0), found


def track_direction(same_track: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(N,) +1 where the row's vehicle moves towards growing ``Local_Y`` over its track, else -1."""
    n = len(y)
    first = np.flatnonzero(np.concatenate([[True], ~same_track]))
    last = np.append(first[1:], n) - 1
    sign = np.where(y[last] >= y[first], 1.0, -1.0)
    return np.repeat(sign, last - first + 1)


def vehicle_class(code: float) -> str:
    """NGSIM v_Class code -> class name (1 motorcycle, 2 auto, 3 truck)."""
    return CLASSES.get(int(code), str(int(code)))
