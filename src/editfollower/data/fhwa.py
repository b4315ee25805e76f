"""FHWA To-21-426 car-following pairs (bundled with the package, Apache-2.0).

One CSV per follower/leader pair at 10 Hz with columns ``run_no, timestamp [s], xLeaderReal [m],
vLeaderReal [m/s], aLeaderReal [m/s^2], xFollowerReal, vFollowerReal, aFollowerReal``, the same six with
suffix ``_next``, ``spacing [m]`` (= xLeader - xFollower - 5 m), ``speed_difference``, ``follower_id``,
``leader_id``. Pairs under ``HV/`` follow a human-driven leader, pairs under ``CAV/`` an ACC-equipped one.

The gap is the source's ``spacing``: it already subtracts a fixed 5 m vehicle length, so both lengths are
recorded as 5 m. With the default criteria the bundled data give 61 events behind HV leaders and 21 behind
ACC leaders.

The pairs are released without gaps, so a NaN, a timestamp off the 0.1 s grid or repeated, or a value beyond
physics (:mod:`editfollower.data.plausibility`) refuses the file. The smoothed speeds may read a little below 0
at standstill: within the standstill tolerance they are stored as 0. The accelerations are the release's own
columns and keep the strict limit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from editfollower.core.errors import DataError
from editfollower.core.types import Event
from editfollower.data.common import Criteria, find_runs, list_files, require_columns, require_finite
from editfollower.data.plausibility import check_events, check_plausible, speed_along_travel

DT = 0.1  # [s] the pairs are sampled at 10 Hz
GRID_TOLERANCE = 1e-3  # [s] largest distance of a timestamp from the 0.1 s grid (the files round to 0.1 s)
VEHICLE_LENGTH = 5.0  # [m] the length the source subtracts in `spacing`
COLUMNS = (
    "run_no",
    "timestamp",
    "vLeaderReal",
    "aLeaderReal",
    "vFollowerReal",
    "aFollowerReal",
    "spacing",
    "follower_id",
    "leader_id",
)
#: folder name -> leader type
LEADER_TYPES = {"HV": "HV", "CAV": "ACC"}


def discover(path: Path) -> list[Path]:
    """Every pair CSV under ``path`` (or ``path`` itself); ``index.csv`` is not a pair."""
    files = [p for p in list_files(path, ["*.csv"], "FHWA pair CSV files") if p.name != "index.csv"]
    if not files:
        raise DataError("directory holds no FHWA pair CSV files (*.csv)", path)
    return files


def read_pair(path: Path) -> dict[str, np.ndarray]:
    """The columns of one pair file as float arrays; a truncated, malformed or implausible file is a DataError."""
    try:
        table = pacsv.read_csv(path)
    except (pa.ArrowInvalid, OSError) as error:
        raise DataError(f"cannot read as CSV ({error})", path) from None
    require_columns(table.column_names, COLUMNS, path)
    if table.num_rows == 0:
        raise DataError("file has a header but no data rows", path)
    columns = {}
    for name in COLUMNS:
        try:
            values = table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
        except (ValueError, TypeError, pa.ArrowInvalid):
            raise DataError(f"column {name} is not numeric", path) from None
        require_finite(values, name, path)
        columns[name] = values
    for name in ("vLeaderReal", "vFollowerReal"):
        columns[name] = speed_along_travel(path, columns[name], what=f"column {name}")
    for name in ("aLeaderReal", "aFollowerReal"):
        check_plausible(path, acceleration=columns[name], what=f"column {name}")
    return columns


def load_unit(path: Path, criteria: Criteria) -> list[Event]:
    """Events of one FHWA pair file."""
    c = read_pair(path)
    leader_type = LEADER_TYPES.get(path.parent.name, "")
    order = np.argsort(c["timestamp"], kind="stable")
    c = {name: values[order] for name, values in c.items()}
    with np.errstate(over="ignore", invalid="ignore"):  # a huge timestamp overflows to inf: off the grid below
        grid = np.round(c["timestamp"] / DT)
        off_grid = ~(np.abs(c["timestamp"] - grid * DT) <= GRID_TOLERANCE)
    if off_grid.any():
        value = c["timestamp"][np.flatnonzero(off_grid)[0]]
        raise DataError(f"timestamp {value:.6g} s is not on the 0.1 s grid", path)
    check_plausible(path, duration=float(c["timestamp"][-1] - c["timestamp"][0]), what="column timestamp")
    frame = grid.astype(np.int64)
    if len(np.unique(frame)) != len(frame):
        raise DataError("timestamps repeat", path)
    ok = c["spacing"] > criteria.min_gap
    runs = find_runs(frame, [c["run_no"], c["follower_id"], c["leader_id"]], ok, criteria.min_samples(DT))
    events = []
    for start, stop in runs:
        run, follower, leader = (int(c[k][start]) for k in ("run_no", "follower_id", "leader_id"))
        rows = slice(start, stop)
        events.append(
            Event(
                event_id=f"fhwa/{path.stem}/{frame[start]}",
                source="fhwa",
                recording=f"run-{run}",
                follower_id=str(follower),
                leader_id=str(leader),
                dt=DT,
                t0=float(c["timestamp"][start]),
                gap=c["spacing"][rows],
                v_follower=c["vFollowerReal"][rows],
                v_leader=c["vLeaderReal"][rows],
                a_follower=c["aFollowerReal"][rows],
                a_leader=c["aLeaderReal"][rows],
                follower_length=VEHICLE_LENGTH,
                leader_length=VEHICLE_LENGTH,
                follower_class="Car",
                leader_class="Car",
                leader_type=leader_type,
            )
        )
    check_events(path, events)
    return events
