"""NGSIM loader: events from small CSVs in both releases' layouts, with known gaps and speeds."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from editfollower.core.errors import DataError, NoEventsError
from editfollower.data import load_events
from editfollower.data.common import Criteria
from editfollower.data.ngsim import discover, load_unit

FT = 0.3048
BASE_MS = 1113433135300  # a Global_Time of the I-80 release, minus 100 ms per frame
ORIGINAL = [
    "Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y", "Global_X", "Global_Y",
    "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID", "Preceding", "Following", "Space_Headway",
    "Time_Headway",
]  # fmt: skip
PORTAL = [
    "Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y", "Global_X", "Global_Y",
    "v_length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID", "O_Zone", "D_Zone", "Int_ID", "Section_ID",
    "Direction", "Movement", "Preceding", "Following", "Space_Headway", "Time_Headway", "Location",
]  # fmt: skip


class Scene:
    """Vehicles of one recording, written as NGSIM rows (feet, ft/s)."""

    def __init__(self, location: str = "us-101", base_ms: int = BASE_MS) -> None:
        self.location = location
        self.base_ms = base_ms
        self.tracks: dict[int, dict[int, dict]] = {}

    def drive(
        self,
        vid: int,
        frames: range | list[int],
        y0: float,
        speed: float,
        *,
        lane: int = 2,
        preceding: int | dict[int, int] = 0,
        length: float = 15.0,
        cls: int = 2,
        acc: float = 0.0,
    ) -> Scene:
        """Vehicle ``vid`` at ``y0 + speed * 0.1 * (frame - frames[0])`` ft; ``preceding`` may vary by frame."""
        frames = list(frames)
        track = self.tracks.setdefault(vid, {})
        for f in frames:
            lead = preceding.get(f, 0) if isinstance(preceding, dict) else preceding
            track[f] = dict(y=y0 + speed * 0.1 * (f - frames[0]), v=speed, a=acc, lane=lane, prec=lead, L=length,
                            cls=cls)  # fmt: skip
        return self

    def rows(self, columns: list[str]) -> list[dict]:
        out = []
        for vid, track in self.tracks.items():
            for f, s in sorted(track.items()):
                lead = self.tracks.get(s["prec"], {}).get(f)
                headway = abs(lead["y"] - s["y"]) if lead else 0.0
                row = {
                    "Vehicle_ID": vid, "Frame_ID": f, "Total_Frames": len(track), "Global_Time": self.base_ms + 100 * f,
                    "Local_X": 6.0 + 12 * (s["lane"] - 1), "Local_Y": round(s["y"], 3), "Global_X": 6042000.0,
                    "Global_Y": 2133000.0 + s["y"], "v_Length": s["L"], "v_length": s["L"], "v_Width": 6.0,
                    "v_Class": s["cls"], "v_Vel": s["v"], "v_Acc": s["a"], "Lane_ID": s["lane"],
                    "O_Zone": "", "D_Zone": "", "Int_ID": "", "Section_ID": "", "Direction": 2, "Movement": 1,
                    "Preceding": s["prec"], "Following": 0, "Space_Headway": round(headway, 2),
                    "Time_Headway": round(headway / s["v"], 2) if s["v"] > 0 else 9999.99, "Location": self.location,
                }  # fmt: skip
                out.append({c: row[c] for c in columns})
        return out


def write(path: Path, scenes: list[Scene], columns: list[str] = PORTAL, edit=None) -> Path:
    """Write ``scenes`` as one CSV; ``edit(rows)`` may change the rows first."""
    rows = [row for scene in scenes for row in scene.rows(columns)]
    if edit is not None:
        rows = edit(rows)
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    return path


def pair(scene: Scene, frames=range(100, 300), follower: int = 2, leader: int = 1, **kw) -> Scene:
    """Leader at 200 ft, follower at 150 ft, both at 50 ft/s: front-to-front 50 ft, gap 35 ft."""
    scene.drive(leader, frames, 200.0, 50.0, length=15.0)
    return scene.drive(follower, frames, 150.0, 50.0, preceding=leader, length=14.0, **kw)


@pytest.mark.parametrize("columns", [ORIGINAL, PORTAL], ids=["original-release", "data-portal"])
def test_one_pair_in_both_column_layouts(tmp_path, columns):
    path = write(tmp_path / "trajectories-0750am-0805am.csv", [pair(Scene())], columns)
    events = load_unit(path, Criteria())
    assert len(events) == 1
    e = events[0]
    recording = "trajectories-0750am-0805am" + ("/us-101" if columns is PORTAL else "")
    assert e.recording == recording
    assert e.event_id == f"ngsim/{recording}/2-1/100"
    assert (e.follower_id, e.leader_id, e.source) == ("2", "1", "ngsim")
    assert e.n_samples == 200 and e.dt == 0.1 and e.t0 == pytest.approx(10.0)
    np.testing.assert_allclose(e.gap, 35 * FT)  # 50 ft front to front minus the leader's 15 ft
    np.testing.assert_allclose(e.v_follower, 50 * FT)
    np.testing.assert_allclose(e.v_leader, 50 * FT)
    np.testing.assert_allclose(e.a_follower, 0.0)
    assert e.follower_length == pytest.approx(14 * FT) and e.leader_length == pytest.approx(15 * FT)
    assert (e.follower_class, e.leader_class) == ("Car", "Car")


def test_gap_uses_leader_row_speed_and_acceleration(tmp_path):
    scene = Scene()
    scene.drive(1, range(0, 200), 300.0, 60.0, length=40.0, cls=3, acc=2.0)
    scene.drive(2, range(0, 200), 200.0, 50.0, preceding=1, acc=-1.0)
    (e,) = load_unit(write(tmp_path / "a.csv", [scene]), Criteria())
    t = np.arange(200) * 0.1
    np.testing.assert_allclose(e.gap, (100 + 10 * t - 40) * FT, atol=1e-3 * FT)  # leader pulls away at 10 ft/s
    np.testing.assert_allclose(e.v_leader, 60 * FT)
    np.testing.assert_allclose(e.a_leader, 2 * FT)
    np.testing.assert_allclose(e.a_follower, -1 * FT)
    assert e.leader_class == "Truck" and e.leader_length == pytest.approx(40 * FT)


def test_lane_change_breaks_the_event_unless_lanes_are_ignored(tmp_path):
    scene = Scene()
    scene.drive(1, range(100, 380), 200.0, 50.0)
    scene.drive(2, range(100, 280), 150.0, 50.0, preceding=1, lane=2)
    scene.drive(2, range(280, 380), 150.0 + 5.0 * 180, 50.0, preceding=1, lane=3)
    path = write(tmp_path / "a.csv", [scene])
    (e,) = load_unit(path, Criteria())
    assert e.n_samples == 180 and e.event_id.endswith("/2-1/100")  # the 100 samples after the change are too few
    (whole,) = load_unit(path, Criteria(same_lane=False))
    assert whole.n_samples == 280


def test_leader_change_starts_a_new_event(tmp_path):
    scene = Scene()
    scene.drive(1, range(100, 280), 200.0, 50.0)
    scene.drive(3, range(280, 480), 200.0 + 5.0 * 180 - 10.0, 50.0, length=20.0)  # cut in 10 ft closer
    scene.drive(2, range(100, 480), 150.0, 50.0, preceding={f: 1 if f < 280 else 3 for f in range(100, 480)})
    events = load_unit(write(tmp_path / "a.csv", [scene]), Criteria())
    assert [(e.leader_id, e.n_samples, e.event_id.split("/")[-1]) for e in events] == [("1", 180, "100"),
                                                                                    ("3", 200, "280")]  # fmt: skip
    np.testing.assert_allclose(events[0].gap, 35 * FT)
    np.testing.assert_allclose(events[1].gap, (40 - 20) * FT, atol=1e-3)


def test_missing_follower_frame_splits_and_short_parts_are_dropped(tmp_path):
    scene = pair(Scene(), frames=range(100, 401))
    del scene.tracks[2][250]
    events = load_unit(write(tmp_path / "a.csv", [scene]), Criteria())
    assert [(e.event_id.split("/")[-1], e.n_samples) for e in events] == [("100", 150), ("251", 150)]
    del scene.tracks[2][252]  # now 251 alone and 253..400 (148 samples): too short
    events = load_unit(write(tmp_path / "b.csv", [scene]), Criteria())
    assert [e.n_samples for e in events] == [150]


def test_missing_leader_row_is_an_invalid_sample(tmp_path):
    scene = pair(Scene(), frames=range(0, 400))
    del scene.tracks[1][200]  # the follower still names vehicle 1, but it has no row at frame 200
    events = load_unit(write(tmp_path / "a.csv", [scene]), Criteria())
    assert [(e.t0, e.n_samples) for e in events] == [(0.0, 200), (pytest.approx(20.1), 199)]


def test_too_short_event_gives_no_event_and_load_events_says_so(tmp_path):
    path = write(tmp_path / "short.csv", [pair(Scene(), frames=range(0, 149))])
    assert load_unit(path, Criteria()) == []
    with pytest.raises(NoEventsError, match="no car-following event"):
        load_events("ngsim", path, progress=False)
    (e,) = load_unit(write(tmp_path / "exact.csv", [pair(Scene(), frames=range(0, 150))]), Criteria())
    assert e.duration == pytest.approx(15.0)


def test_gap_criterion_breaks_runs(tmp_path):
    scene = Scene()
    scene.drive(1, range(0, 400), 200.0, 50.0)
    # Follower at 150 ft and 50 ft/s, but closing in: 1 ft per frame after frame 200 until it overlaps.
    scene.drive(2, range(0, 200), 150.0, 50.0, preceding=1)
    scene.drive(2, range(200, 400), 150.0 + 5.0 * 200, 60.0, preceding=1)
    events = load_unit(write(tmp_path / "a.csv", [scene]), Criteria(min_gap=2.0))
    # Gap 35 ft - 1 ft per frame from frame 200: above 2 m (6.56 ft) up to frame 228 inclusive.
    assert [(e.t0, e.n_samples) for e in events] == [(0.0, 229)]
    assert events[0].gap.min() > 2.0


def test_two_locations_keep_their_own_vehicle_ids(tmp_path):
    us101 = pair(Scene("us-101"))
    i80 = Scene("i-80")
    i80.drive(1, range(100, 300), 500.0, 40.0, length=16.0)
    i80.drive(2, range(100, 300), 420.0, 40.0, preceding=1)
    path = write(tmp_path / "NGSIM_Vehicle_Trajectories.csv", [us101, i80])
    events = {e.recording: e for e in load_unit(path, Criteria())}
    assert sorted(events) == ["NGSIM_Vehicle_Trajectories/i-80", "NGSIM_Vehicle_Trajectories/us-101"]
    np.testing.assert_allclose(events["NGSIM_Vehicle_Trajectories/us-101"].gap, 35 * FT)
    np.testing.assert_allclose(events["NGSIM_Vehicle_Trajectories/i-80"].gap, (80 - 16) * FT)
    np.testing.assert_allclose(events["NGSIM_Vehicle_Trajectories/i-80"].v_follower, 40 * FT)
    assert len({e.event_id for e in events.values()}) == 2


def test_repeated_rows_are_dropped_and_reused_ids_split_into_periods(tmp_path):
    first = pair(Scene("i-80", base_ms=BASE_MS))
    later = Scene("i-80", base_ms=BASE_MS + 3_600_000)  # one hour later, vehicles and frames numbered again
    later.drive(1, range(100, 300), 200.0, 30.0)
    later.drive(2, range(100, 300), 170.0, 30.0, preceding=1)
    path = write(tmp_path / "combined.csv", [first, later], edit=lambda rows: rows + rows[:50])
    events = load_unit(path, Criteria())
    assert [e.n_samples for e in events] == [200, 200]
    assert len({e.recording for e in events}) == 2
    assert all(e.recording.startswith("combined/i-80/2005") for e in events)
    gaps = sorted(float(e.gap[0]) for e in events)
    assert gaps == pytest.approx([15 * FT, 35 * FT])


def test_opposite_direction_vehicles_have_positive_gaps(tmp_path):
    scene = Scene("peachtree")
    scene.drive(1, range(0, 200), 800.0, -30.0)  # Local_Y decreases along the track: southbound
    scene.drive(2, range(0, 200), 850.0, -30.0, preceding=1)
    path = write(tmp_path / "peachtree.csv", [scene], edit=lambda rows: [{**r, "v_Vel": 30.0} for r in rows])
    (e,) = load_unit(path, Criteria())
    np.testing.assert_allclose(e.gap, 35 * FT)
    np.testing.assert_allclose(e.v_follower, 30 * FT)


def test_space_headway_cross_check(tmp_path):
    def corrupt(rows):
        for r in rows:
            if r["Vehicle_ID"] == 2 and r["Frame_ID"] in (180, 181):
                r["Space_Headway"] = 80.0  # 30 ft off
        return rows

    path = write(tmp_path / "a.csv", [pair(Scene(), frames=range(0, 400))], edit=corrupt)
    assert [e.n_samples for e in load_unit(path, Criteria())] == [180, 218]
    assert [e.n_samples for e in load_unit(path, Criteria(require_valid=False))] == [400]
    assert [e.n_samples for e in load_unit(path, Criteria(), headway_tolerance=None)] == [400]
    assert [e.n_samples for e in load_unit(path, Criteria(), headway_tolerance=10.0)] == [400]


def test_space_headway_that_never_agrees_is_refused(tmp_path):
    edit = lambda rows: [{**r, "Space_Headway": r["Space_Headway"] * 2} for r in rows]  # noqa: E731
    path = write(tmp_path / "a.csv", [pair(Scene())], edit=edit)
    with pytest.raises(DataError, match="Space_Headway"):
        load_unit(path, Criteria())
    assert len(load_unit(path, Criteria(), headway_tolerance=None)) == 1


def test_file_in_metres_is_refused_unless_declared(tmp_path):
    def to_metres(rows):
        for r in rows:
            for k in ("Local_Y", "v_length", "v_Vel", "v_Acc", "Space_Headway"):
                r[k] = r[k] * FT
        return rows

    path = write(tmp_path / "metric.csv", [pair(Scene())], edit=to_metres)
    with pytest.raises(DataError, match="metres") as info:
        load_unit(path, Criteria())
    assert info.value.path == path
    (e,) = load_unit(path, Criteria(), units="m")
    np.testing.assert_allclose(e.gap, 35 * FT, atol=1e-3)
    np.testing.assert_allclose(e.v_follower, 50 * FT)
    with pytest.raises(DataError, match="feet"):
        load_unit(write(tmp_path / "feet.csv", [pair(Scene())]), Criteria(), units="m")


def test_implausible_speed_unit_is_refused(tmp_path):
    scene = Scene()
    scene.drive(1, range(0, 200), 200.0, 300.0)  # 300 "ft/s" = 91 m/s = 329 km/h
    scene.drive(2, range(0, 200), 150.0, 300.0, preceding=1)
    with pytest.raises(DataError, match="v_Vel reaches 91.4 m/s"):
        load_unit(write(tmp_path / "a.csv", [scene]), Criteria())


def test_speed_in_other_unit_than_positions_is_refused(tmp_path):
    edit = lambda rows: [{**r, "v_Vel": r["v_Vel"] * FT} for r in rows]  # noqa: E731  m/s next to feet
    with pytest.raises(DataError, match="different units"):
        load_unit(write(tmp_path / "a.csv", [pair(Scene())], edit=edit), Criteria())


def test_missing_column_is_refused(tmp_path):
    columns = [c for c in PORTAL if c != "v_Vel"]
    with pytest.raises(DataError, match="missing column.*v_Vel") as info:
        load_unit(write(tmp_path / "a.csv", [pair(Scene())], columns), Criteria())
    assert info.value.path == tmp_path / "a.csv"


def test_nan_is_refused(tmp_path):
    def blank(rows):
        rows[7]["v_Vel"] = ""
        return rows

    with pytest.raises(DataError, match="v_Vel has 1 NaN"):
        load_unit(write(tmp_path / "a.csv", [pair(Scene())], edit=blank), Criteria())


def test_truncated_and_empty_files_are_refused(tmp_path):
    path = write(tmp_path / "a.csv", [pair(Scene())])
    text = path.read_text()
    path.write_text(text[: len(text) - 40])  # cut inside the last row
    with pytest.raises(DataError, match="cannot read"):
        load_unit(path, Criteria())
    path.write_text(",".join(PORTAL) + "\n")
    with pytest.raises(DataError, match="no data rows"):
        load_unit(path, Criteria())
    path.write_text("")
    with pytest.raises(DataError, match="empty"):
        load_unit(path, Criteria())


def test_discover_and_empty_directory(tmp_path):
    with pytest.raises(DataError, match="holds no NGSIM"):
        discover(tmp_path)
    write(tmp_path / "b.csv", [pair(Scene())])
    write(tmp_path / "a.csv", [pair(Scene("i-80"))])
    assert [p.name for p in discover(tmp_path)] == ["a.csv", "b.csv"]
    events = load_events("ngsim", tmp_path, progress=False)
    assert [e.recording for e in events] == ["a/i-80", "b/us-101"]
