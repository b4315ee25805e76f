"""HighD loader: a simulated recording in the real three-file layout, whose events the test knows exactly.

The scenario (16 s at 25 Hz, frames 1-400; a 1 km road so that several platoons fit):

direction 2 (toward +x), lanes 6-8
  1 Car   lane 6, free
  2 Car   lane 6 behind 1                          -> 2-1   frames 1-400
  3 Truck lane 6 behind 2, no rows in 201-210       -> 3-2   1-200, 211-400
  13 Car  lane 6 behind the truck 3                -> 13-3  1-200, 211-400 (its leader has no row in 201-210)
  5 Car   lane 7, free
  4 Car   lane 7 behind 5; 6 cuts in at 251        -> 4-5   1-250, 4-6 251-400
  6 Car   lane 8 free, lane 7 behind 5 from 251    -> 6-5   251-400
  12, 11  lane 8 from frame 321 only, 11 behind 12  -> 11-12 321-400: 80 samples, too short for 4 s
direction 1 (toward -x), lanes 2-4
  7 Car   lane 2, free
  8 Car   lane 2 behind 7                          -> 8-7   1-400
  9 Car   lane 3, lane 4 from 201, free
  10 Car  behind 9, changes lane with it at 201    -> 10-9  1-200, 201-400 (one event when same_lane=False)
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from editfollower.core.errors import DataError, NoEventsError
from editfollower.data import Criteria, highd, load_events

FPS = 25
DT = 1.0 / FPS
N_FRAMES = 400
ROAD = 1000.0  # [m] length of the simulated section
FRAMES = np.arange(1, N_FRAMES + 1)
T = (FRAMES - 1) * DT  # [s]
LANE_Y = {2: 9.5, 3: 13.5, 4: 17.5, 6: 23.0, 7: 27.0, 8: 31.0}  # [m] lane centres
CRITERIA = Criteria(min_duration=4.0)  # 100 samples at 25 Hz

# fmt: off
TRACKS_HEADER = [
    "frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity", "xAcceleration", "yAcceleration",
    "frontSightDistance", "backSightDistance", "dhw", "thw", "ttc", "precedingXVelocity", "precedingId",
    "followingId", "leftPrecedingId", "leftAlongsideId", "leftFollowingId", "rightPrecedingId", "rightAlongsideId",
    "rightFollowingId", "laneId",
]
TRACKS_META_HEADER = [
    "id", "width", "height", "initialFrame", "finalFrame", "numFrames", "class", "drivingDirection",
    "traveledDistance", "minXVelocity", "maxXVelocity", "meanXVelocity", "minDHW", "minTHW", "minTTC",
    "numLaneChanges",
]
RECORDING_META_HEADER = [
    "id", "frameRate", "locationId", "speedLimit", "month", "weekDay", "startTime", "duration",
    "totalDrivenDistance", "totalDrivenTime", "numVehicles", "numCars", "numTrucks", "upperLaneMarkings",
    "lowerLaneMarkings",
]
# fmt: on


@dataclass
class Vehicle:
    """One simulated vehicle; arrays cover every frame 1..N_FRAMES, ``present`` says which frames have a row."""

    id: int
    cls: str
    length: float  # [m] box width along x
    width: float  # [m] box height
    direction: int
    p: np.ndarray  # [m] front bumper along the direction of travel
    lane: np.ndarray
    leader: np.ndarray  # precedingId
    present: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.present is None:
            self.present = np.ones(N_FRAMES, dtype=bool)

    @property
    def v(self) -> np.ndarray:  # [m/s] along travel
        return np.gradient(self.p, DT)

    @property
    def a(self) -> np.ndarray:  # [m/s^2] along travel
        return np.gradient(self.v, DT)

    @property
    def x(self) -> np.ndarray:  # top-left corner of the box [m]
        return self.p - self.length if self.direction == 2 else ROAD - self.p


def cruise(p0: float, v0: float, amp: float, omega: float) -> np.ndarray:
    """Front position [m] of a free driver: speed v0 + amp sin(omega t)."""
    return p0 + v0 * T + amp / omega * (1.0 - np.cos(omega * T))


def steps(*pieces: tuple[int, int]) -> np.ndarray:
    """Per-frame values from (first_frame, value) pieces."""
    out = np.zeros(N_FRAMES, dtype=np.int64)
    for first, value in pieces:
        out[first - 1 :] = value
    return out


#: designed bumper-to-bumper gaps [m] of the pairs the assertions look at
GAPS = {
    (2, 1): 25.0 + 3.0 * np.sin(0.3 * T),
    (3, 2): 35.0 + 2.0 * np.sin(0.2 * T + 1.0),
    (13, 3): 30.0 + 2.0 * np.cos(0.35 * T),
    (4, 5): 50.0 + 2.0 * np.sin(0.25 * T),
    (6, 5): 20.0 + 1.5 * np.sin(0.4 * T),
    (11, 12): 18.0 + np.sin(0.6 * T),
    (8, 7): 30.0 + 4.0 * np.sin(0.25 * T),
    (10, 9): 22.0 + 2.0 * np.sin(0.5 * T),
}
GAPS[(4, 6)] = GAPS[(4, 5)] - GAPS[(6, 5)] - 4.5


def scenario() -> dict[int, Vehicle]:
    """The vehicles of the module docstring."""
    veh: dict[int, Vehicle] = {}

    def add(vid, cls, length, direction, p, lane, leader=0, present=None):
        lane = steps((1, lane)) if isinstance(lane, int) else lane
        leader = steps((1, leader)) if isinstance(leader, int) else leader
        veh[vid] = Vehicle(vid, cls, length, 2.5 if cls == "Truck" else 1.9, direction, p, lane, leader, present)

    def behind(leader_id, gap):
        ahead = veh[leader_id]
        return ahead.p - ahead.length - gap

    add(1, "Car", 4.6, 2, cruise(300.0, 24.0, 1.0, 0.4), 6)
    add(2, "Car", 4.2, 2, behind(1, GAPS[(2, 1)]), 6, leader=1)
    gone = (FRAMES >= 201) & (FRAMES <= 210)
    add(3, "Truck", 12.0, 2, behind(2, GAPS[(3, 2)]), 6, leader=2, present=~gone)
    add(13, "Car", 4.4, 2, behind(3, GAPS[(13, 3)]), 6, leader=3)
    add(5, "Car", 4.8, 2, cruise(320.0, 23.0, 0.8, 0.5), 7)
    add(6, "Car", 4.5, 2, behind(5, GAPS[(6, 5)]), steps((1, 8), (251, 7)), leader=steps((1, 0), (251, 5)))
    add(4, "Car", 4.4, 2, behind(5, GAPS[(4, 5)]), 7, leader=steps((1, 5), (251, 6)))
    late = FRAMES >= 321
    add(12, "Car", 4.5, 2, cruise(-270.0, 25.0, 0.5, 0.3), 8, present=late)
    add(11, "Car", 4.3, 2, behind(12, GAPS[(11, 12)]), 8, leader=12, present=late)
    add(7, "Car", 4.3, 1, cruise(280.0, 25.0, 1.2, 0.3), 2)
    add(8, "Car", 4.7, 1, behind(7, GAPS[(8, 7)]), 2, leader=7)
    add(9, "Car", 4.1, 1, cruise(310.0, 22.5, 0.6, 0.45), steps((1, 3), (201, 4)))
    add(10, "Car", 4.5, 1, behind(9, GAPS[(10, 9)]), steps((1, 3), (201, 4)), leader=9)
    return veh


def fmt(value: float) -> str:
    return f"{value:.2f}"


def track_rows(veh: dict[int, Vehicle], dhw_mode: str = "x") -> list[list[str]]:
    """tracks.csv rows sorted by (id, frame), every column computed from the simulated geometry."""
    follower_of = {(int(v.leader[i]), i): v.id for v in veh.values() for i in range(N_FRAMES) if v.leader[i]}
    rows = []
    for vid in sorted(veh):
        v = veh[vid]
        s = 1.0 if v.direction == 2 else -1.0
        vel, acc, x = v.v, v.a, v.x
        for i in np.flatnonzero(v.present):
            lid = int(v.leader[i])
            centre = v.p[i] - v.length / 2
            dhw = thw = ttc = lead_vx = 0.0
            if lid:
                lead = veh[lid]
                gap = lead.p[i] - lead.length - v.p[i]
                dhw = abs(round(lead.x[i], 2) - round(x[i], 2)) if dhw_mode == "x" else gap
                thw = dhw / vel[i]
                ttc = gap / (vel[i] - lead.v[i]) if vel[i] > lead.v[i] else 0.0
                lead_vx = s * lead.v[i]
            row = {
                "frame": i + 1, "id": vid, "x": fmt(x[i]), "y": fmt(LANE_Y[int(v.lane[i])] - v.width / 2),
                "width": fmt(v.length), "height": fmt(v.width), "xVelocity": fmt(s * vel[i]), "yVelocity": "0.00",
                "xAcceleration": fmt(s * acc[i]), "yAcceleration": "0.00", "frontSightDistance": fmt(ROAD - centre),
                "backSightDistance": fmt(centre), "dhw": fmt(dhw), "thw": fmt(thw), "ttc": fmt(ttc),
                "precedingXVelocity": fmt(lead_vx), "precedingId": lid, "followingId": follower_of.get((vid, i), 0),
                "laneId": int(v.lane[i]),
            }  # fmt: skip
            rows.append([str(row.get(name, 0)) for name in TRACKS_HEADER])  # left/right neighbours: none
    return rows


def meta_rows(veh: dict[int, Vehicle]) -> list[list[str]]:
    rows = []
    for vid in sorted(veh):
        v = veh[vid]
        frames = FRAMES[v.present]
        speed = v.v[v.present]
        ahead = v.present & (v.leader > 0)
        gaps = [veh[int(v.leader[i])].p[i] - veh[int(v.leader[i])].length - v.p[i] for i in np.flatnonzero(ahead)]
        min_dhw = fmt(min(gaps)) if gaps else "-1"
        min_thw = fmt(min(g / speed_i for g, speed_i in zip(gaps, v.v[ahead], strict=True))) if gaps else "-1"
        row = {
            "id": vid, "width": fmt(v.length), "height": fmt(v.width), "initialFrame": frames[0],
            "finalFrame": frames[-1], "numFrames": len(frames), "class": v.cls, "drivingDirection": v.direction,
            "traveledDistance": fmt(v.p[v.present][-1] - v.p[v.present][0]), "minXVelocity": fmt(speed.min()),
            "maxXVelocity": fmt(speed.max()), "meanXVelocity": fmt(speed.mean()), "minDHW": min_dhw,
            "minTHW": min_thw, "minTTC": -1, "numLaneChanges": int(np.count_nonzero(np.diff(v.lane[v.present]))),
        }  # fmt: skip
        rows.append([str(row[name]) for name in TRACKS_META_HEADER])
    return rows


def write_csv(path: Path, header: list[str], rows: list[list[str]]) -> None:
    with open(path, "w", newline="") as file:
        writer = csv.writer(file, lineterminator="\n")
        writer.writerow(header)
        writer.writerows(rows)


def write_recording(folder: Path, prefix: str = "01", veh: dict[int, Vehicle] | None = None, **kw) -> Path:
    """Write NN_tracks.csv, NN_tracksMeta.csv, NN_recordingMeta.csv; return the tracks path."""
    veh = scenario() if veh is None else veh
    folder.mkdir(parents=True, exist_ok=True)
    tracks = folder / f"{prefix}_tracks.csv"
    write_csv(tracks, TRACKS_HEADER, track_rows(veh, **kw))
    write_csv(folder / f"{prefix}_tracksMeta.csv", TRACKS_META_HEADER, meta_rows(veh))
    cars = sum(v.cls == "Car" for v in veh.values())
    recording = [prefix.lstrip("0") or "0", str(FPS), "2", "-1.00", "09.2017", "Tue", "08:38", fmt(N_FRAMES * DT)]
    recording += ["12345.67", "345.67", str(len(veh)), str(cars), str(len(veh) - cars)]
    recording += ["7.50;11.50;15.50;19.50", "21.00;25.00;29.00;33.00"]
    write_csv(folder / f"{prefix}_recordingMeta.csv", RECORDING_META_HEADER, [recording])
    return tracks


def edit_csv(path: Path, edit) -> None:
    """Rewrite a CSV through ``edit(header, rows) -> (header, rows)``."""
    with open(path, newline="") as file:
        header, *rows = list(csv.reader(file))
    write_csv(path, *edit(header, rows))


def set_cell(path: Path, column: str, value: str, where=lambda row: True) -> None:
    def edit(header, rows):
        j = header.index(column)
        for row in rows:
            if where(dict(zip(header, row, strict=True))):
                row[j] = value
        return header, rows

    edit_csv(path, edit)


def summary(events) -> set[tuple[int, int, int, int]]:
    """(follower, leader, first frame, last frame) of each event."""
    return {
        (int(e.follower_id), int(e.leader_id), round(e.t0 / DT) + 1, round(e.t0 / DT) + e.n_samples) for e in events
    }


EXPECTED = {
    (2, 1, 1, 400),
    (3, 2, 1, 200),
    (3, 2, 211, 400),
    (13, 3, 1, 200),
    (13, 3, 211, 400),
    (4, 5, 1, 250),
    (4, 6, 251, 400),
    (6, 5, 251, 400),
    (8, 7, 1, 400),
    (10, 9, 1, 200),
    (10, 9, 201, 400),
}


@pytest.fixture
def recording(tmp_path: Path) -> Path:
    return write_recording(tmp_path / "highd")


def by_pair(events, follower: int, leader: int, first: int = 1):
    (event,) = [e for e in events if e.event_id == f"highd/01/{follower}-{leader}/{first}"]
    return event


def test_events_of_the_simulated_recording(recording: Path):
    events = highd.load_unit(recording, CRITERIA)
    assert summary(events) == EXPECTED
    assert len(events) == len(EXPECTED)
    # row order: by follower id, then time
    assert [int(e.follower_id) for e in events] == sorted(int(e.follower_id) for e in events)
    truck = by_pair(events, 3, 2, 211)
    assert truck.event_id == "highd/01/3-2/211"
    assert (truck.source, truck.recording, truck.dt) == ("highd", "01", pytest.approx(0.04))
    assert truck.t0 == pytest.approx(210 * 0.04)
    assert (truck.follower_class, truck.leader_class) == ("Truck", "Car")
    assert (truck.follower_length, truck.leader_length) == (12.0, 4.2)
    assert by_pair(events, 13, 3).leader_class == "Truck"


def test_gap_speed_and_acceleration_follow_the_geometry_in_both_directions(recording: Path):
    events = highd.load_unit(recording, CRITERIA)
    veh = scenario()
    for follower, leader, first, direction in [(2, 1, 1, 2), (8, 7, 1, 1), (4, 6, 251, 2), (10, 9, 201, 1)]:
        assert veh[follower].direction == direction
        e = by_pair(events, follower, leader, first)
        frames = slice(first - 1, first - 1 + e.n_samples)
        # positions are written to 0.01 m: the gap from two rounded boxes is within 0.01 m of the design
        np.testing.assert_allclose(e.gap, GAPS[(follower, leader)][frames], atol=0.0101)
        np.testing.assert_allclose(e.v_follower, veh[follower].v[frames], atol=0.0051)
        np.testing.assert_allclose(e.v_leader, veh[leader].v[frames], atol=0.0051)
        np.testing.assert_allclose(e.a_follower, veh[follower].a[frames], atol=0.0051)
        np.testing.assert_allclose(e.a_leader, veh[leader].a[frames], atol=0.0051)
        assert (e.v_follower > 20).all() and (e.v_leader > 20).all()


def test_default_criteria_keep_only_events_of_15_s(recording: Path):
    events = highd.load_unit(recording, Criteria())
    assert summary(events) == {(2, 1, 1, 400), (8, 7, 1, 400)}
    assert all(e.duration >= 15.0 for e in events)


def test_lane_change_ends_an_event_unless_same_lane_is_off(recording: Path):
    # 10 follows 9 throughout; both move from lane 3 to lane 4 at frame 201
    events = highd.load_unit(recording, Criteria(min_duration=4.0, same_lane=False))
    assert summary(events) == (EXPECTED - {(10, 9, 1, 200), (10, 9, 201, 400)}) | {(10, 9, 1, 400)}


def test_min_duration_is_the_threshold(recording: Path):
    # 11-12 lasts 80 samples = 3.2 s: dropped when 3.3 s are asked for, kept at 3.2 s
    assert (11, 12, 321, 400) not in summary(highd.load_unit(recording, Criteria(min_duration=3.3)))
    assert summary(highd.load_unit(recording, Criteria(min_duration=3.2))) == EXPECTED | {(11, 12, 321, 400)}


def test_min_gap_ends_runs(recording: Path):
    events = highd.load_unit(recording, Criteria(min_duration=4.0, min_gap=23.0))
    assert all((e.gap > 23.0).all() for e in events)
    # the designed 2-1 gap (25 + 3 sin 0.3 t) first drops to 23 m at t = 12.9 s
    first_low = int(np.flatnonzero(GAPS[(2, 1)] <= 23.0)[0]) + 1
    assert (2, 1, 1, first_low - 1) in summary(events)
    assert not any(f == 6 for f, *_ in summary(events))  # 6-5 keeps about 20 m


def test_classes_filter_followers_only(recording: Path):
    cars = highd.load_unit(recording, CRITERIA, classes=("Car",))
    assert summary(cars) == EXPECTED - {(3, 2, 1, 200), (3, 2, 211, 400)}
    assert {e.leader_class for e in cars} == {"Car", "Truck"}  # 13 follows the truck
    trucks = highd.load_unit(recording, CRITERIA, classes="Truck")
    assert summary(trucks) == {(3, 2, 1, 200), (3, 2, 211, 400)}
    with pytest.raises(DataError, match="classes"):
        highd.load_unit(recording, CRITERIA, classes=("car",))


def test_dhw_as_net_gap_is_accepted(tmp_path: Path):
    tracks = write_recording(tmp_path, dhw_mode="gap")
    assert summary(highd.load_unit(tracks, CRITERIA)) == EXPECTED


def test_rows_whose_dhw_disagrees_are_invalid_samples(recording: Path):
    set_cell(recording, "dhw", "99.00", lambda r: r["id"] == "2" and 150 <= int(r["frame"]) <= 154)
    strict = summary(highd.load_unit(recording, CRITERIA))
    assert strict == (EXPECTED - {(2, 1, 1, 400)}) | {(2, 1, 1, 149), (2, 1, 155, 400)}
    lenient = summary(highd.load_unit(recording, Criteria(min_duration=4.0, require_valid=False)))
    assert lenient == EXPECTED


def test_dhw_contradicting_the_boxes_means_a_wrong_layout(recording: Path):
    # followingId read as precedingId: every "leader" is behind its follower
    edit_csv(
        recording,
        lambda header, rows: (
            [{"precedingId": "followingId", "followingId": "precedingId"}.get(h, h) for h in header],
            rows,
        ),
    )
    with pytest.raises(DataError, match=r"01_tracks\.csv: dhw contradicts .* not in the highD layout"):
        highd.load_unit(recording, CRITERIA)


def test_a_leader_in_the_other_carriageway_is_never_usable(recording: Path):
    # 8 drives toward -x; pretend its leader is 1 (toward +x) in frames 100-300
    set_cell(recording, "precedingId", "1", lambda r: r["id"] == "8" and 100 <= int(r["frame"]) <= 300)
    events = highd.load_unit(recording, Criteria(min_duration=3.0, require_valid=False))
    assert summary(events) == (EXPECTED - {(8, 7, 1, 400)}) | {(8, 7, 1, 99), (8, 7, 301, 400), (11, 12, 321, 400)}


def test_join_leader_needs_the_leader_at_that_frame():
    # vehicle 1 in frames 1-3, vehicle 2 in frames 4-6 and 8 (7 missing), vehicle 3 in frames 1-8 behind them
    frame = np.array([1, 2, 3, 4, 5, 6, 8, 1, 2, 3, 4, 5, 6, 7, 8])
    ids = np.array([1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3, 3, 3, 3, 3])
    pid = np.array([0, 0, 0, 0, 0, 0, 0, 2, 1, 1, 2, 1, 2, 2, 2])
    tracks = {"frame": frame, "id": ids, "precedingId": pid, "key": highd.row_key(ids, frame, 1, 8)}
    row, vehicle = highd.join_leader(tracks, np.array([0, 3, 7]))
    # 3 at frame 1 names 2 (not there yet), at 5 names 1 (gone), at 7 names 2 (missing frame)
    np.testing.assert_array_equal(row[7:], [-1, 1, 2, 3, -1, 5, -1, 6])
    np.testing.assert_array_equal(vehicle[7:], [-1, 0, 0, 1, -1, 1, -1, 1])
    assert (row[:7] == -1).all()


def test_unsorted_rows_give_the_same_events(recording: Path):
    expected = highd.load_unit(recording, CRITERIA)
    edit_csv(recording, lambda header, rows: (header, rows[::-1]))
    assert highd.load_unit(recording, CRITERIA) == expected


def test_workers_give_the_same_events(tmp_path: Path):
    write_recording(tmp_path, "01")
    write_recording(tmp_path, "02")
    one = load_events("highd", tmp_path, CRITERIA, workers=1, progress=False)
    two = load_events("highd", tmp_path, CRITERIA, workers=2, progress=False)
    assert len(one) == 2 * len(EXPECTED)
    assert one == two
    assert {e.recording for e in one} == {"01", "02"}


def test_discover_lists_tracks_files_only(tmp_path: Path):
    tracks = write_recording(tmp_path / "a", "01")
    write_recording(tmp_path / "b", "02")
    found = highd.discover(tmp_path)
    assert [p.name for p in found] == ["01_tracks.csv", "02_tracks.csv"]
    assert highd.discover(tracks) == [tracks]
    with pytest.raises(DataError, match="not a HighD tracks file"):
        highd.discover(tmp_path / "a" / "01_tracksMeta.csv")


def test_no_events_names_the_criteria_and_gives_a_hint(recording: Path):
    with pytest.raises(NoEventsError, match="13.6 s"):
        load_events("highd", recording.parent, Criteria(min_duration=20.0), progress=False)


# ---------------------------------------------------------------- bad input: one DataError naming file and problem


@pytest.mark.parametrize(
    ("suffix", "column"), [("_tracks.csv", "xVelocity"), ("_tracks.csv", "laneId"), ("_tracksMeta.csv", "class")]
)
def test_missing_column(recording: Path, suffix: str, column: str):
    path = recording.with_name("01" + suffix)

    def drop(header, rows):
        j = header.index(column)
        return header[:j] + header[j + 1 :], [row[:j] + row[j + 1 :] for row in rows]

    edit_csv(path, drop)
    with pytest.raises(DataError, match=rf"01{suffix}: missing column\(s\) {column}$") as info:
        highd.load_unit(recording, CRITERIA)
    assert info.value.path == path


@pytest.mark.parametrize(("column", "value"), [("x", "NaN"), ("xVelocity", ""), ("precedingId", "nan")])
def test_nan_in_a_needed_column(recording: Path, column: str, value: str):
    set_cell(recording, column, value, lambda r: r["id"] == "8" and r["frame"] == "17")
    with pytest.raises(DataError, match=rf"01_tracks\.csv: column {column} has 1 (missing or )?NaN"):
        highd.load_unit(recording, CRITERIA)


def test_truncated_mid_row(recording: Path):
    data = recording.read_bytes()
    recording.write_bytes(data[: len(data) - 40])  # the last row loses its last fields
    with pytest.raises(DataError, match=r"01_tracks\.csv: .*truncated"):
        highd.load_unit(recording, CRITERIA)


def test_truncated_at_a_line_boundary(recording: Path):
    lines = recording.read_text().splitlines(keepends=True)
    recording.write_text("".join(lines[:-50]))
    with pytest.raises(DataError, match=r"01_tracks\.csv: vehicle 13 has 350 rows .*numFrames=400.*truncated"):
        highd.load_unit(recording, CRITERIA)


def test_speeds_in_km_per_h(recording: Path):
    def to_kmh(header, rows):
        j = header.index("xVelocity")
        for row in rows:
            row[j] = fmt(float(row[j]) * 3.6)
        return header, rows

    edit_csv(recording, to_kmh)
    with pytest.raises(DataError, match=r"01_tracks\.csv: column xVelocity reaches .* km/h"):
        highd.load_unit(recording, CRITERIA)


@pytest.mark.parametrize("suffix", ["_tracksMeta.csv", "_recordingMeta.csv"])
def test_missing_meta_file(recording: Path, suffix: str):
    meta = recording.with_name("01" + suffix)
    meta.unlink()
    with pytest.raises(DataError, match=rf"01{suffix}: missing .*meta file") as info:
        highd.load_unit(recording, CRITERIA)
    assert info.value.path == meta


def test_meta_of_another_recording(recording: Path):
    set_cell(recording.with_name("01_tracksMeta.csv"), "drivingDirection", "1", lambda r: r["id"] == "2")
    with pytest.raises(DataError, match=r"01_tracksMeta\.csv: vehicle 2 moves against its drivingDirection 1"):
        highd.load_unit(recording, CRITERIA)


def test_empty_directory(tmp_path: Path):
    with pytest.raises(DataError, match="holds no HighD recordings"):
        load_events("highd", tmp_path, progress=False)
    write_recording(tmp_path).write_text("")
    with pytest.raises(DataError, match=r"01_tracks\.csv: file is empty"):
        load_events("highd", tmp_path, progress=False)


def test_design_sanity():
    # the simulated gaps are the ones the geometry gives (guards the fixture itself)
    veh = scenario()
    for (f, lead), gap in GAPS.items():
        np.testing.assert_allclose(veh[lead].p - veh[lead].length - veh[f].p, gap, atol=1e-9)
    assert min(v.v.min() for v in veh.values()) > 21.0  # km/h would read as > 75 "m/s"
    assert math.isclose(DT, 0.04)
