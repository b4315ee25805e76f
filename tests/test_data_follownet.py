"""FollowNet / TransFollower arrays: both layouts, the criteria, and every validation failure."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from editfollower.core.errors import DataError
from editfollower.data import load_events
from editfollower.data.common import Criteria
from editfollower.data.follownet import discover, load_unit


def event(n: int, gap: float = 20.0, v_follower: float = 15.0, v_leader: float = 16.0) -> np.ndarray:
    """(n, 4) [spacing, follower speed, leader - follower, leader speed], the leader pulling away."""
    t = np.arange(n)
    spacing = gap + 0.1 * (v_leader - v_follower) * t
    vf = np.full(n, v_follower) + 0.01 * np.sin(t / 10)
    vl = np.full(n, v_leader)
    return np.stack([spacing, vf, vl - vf, vl], axis=1)


def save_objects(path: Path, entries: list[np.ndarray]) -> Path:
    array = np.empty(len(entries), dtype=object)
    for k, entry in enumerate(entries):
        array[k] = entry
    np.save(path, array, allow_pickle=True)
    return path


def test_object_array_entries_are_events_and_recordings(tmp_path):
    broken = event(300)
    broken[150, 0] = -0.5  # overlapping boxes at one sample
    path = save_objects(tmp_path / "train_SH.npy", [event(200), event(100), broken])
    events = load_unit(path, Criteria())
    assert [e.event_id for e in events] == ["follownet/train_SH/0/follower-leader/0",
                                            "follownet/train_SH/2/follower-leader/0"]  # fmt: skip
    first, second = events
    assert (first.recording, first.follower_id, first.leader_id) == ("train_SH/0", "follower", "leader")
    assert first.dt == 0.1 and first.n_samples == 200 and second.n_samples == 150  # 151..299 is 149 samples
    expected = event(200)
    np.testing.assert_allclose(first.gap, expected[:, 0])
    np.testing.assert_allclose(first.v_follower, expected[:, 1])
    np.testing.assert_allclose(first.v_leader, 16.0)
    np.testing.assert_allclose(first.dv, expected[:, 2])
    assert np.isnan(first.a_follower).all() and first.group != second.group


def test_dt_option_changes_which_entries_are_long_enough(tmp_path):
    path = save_objects(tmp_path / "a.npy", [event(200), event(100)])
    events = load_unit(path, Criteria(), dt=0.2)  # 100 samples at 5 Hz last 20 s
    assert [(e.recording, e.duration) for e in events] == [("a/0", pytest.approx(40.0)), ("a/1", pytest.approx(20.0))]
    with pytest.raises(DataError, match="dt must be"):
        load_unit(path, Criteria(), dt=0.0)


def test_highd_stacked_array_at_25_hz(tmp_path):
    stacked = np.stack([event(375).T, event(375, gap=50.0, v_follower=25.0, v_leader=24.0).T])  # (2, 4, 375)
    path = tmp_path / "highd.npy"
    np.save(path, stacked.astype(np.float32))
    events = load_unit(path, Criteria())
    assert [e.event_id for e in events] == [
        "follownet/highd/0/follower-leader/0",
        "follownet/highd/1/follower-leader/0",
    ]
    assert all(e.dt == 0.04 and e.n_samples == 375 and e.duration == pytest.approx(15.0) for e in events)
    np.testing.assert_allclose(events[1].gap, stacked[1, 0], rtol=1e-6)
    np.testing.assert_allclose(events[1].v_leader, 24.0)
    assert load_unit(path, Criteria(min_duration=15.1)) == []
    assert len(load_unit(path, Criteria(), dt=0.1)) == 2  # 37.5 s at 10 Hz


@pytest.mark.parametrize(
    ("array", "message"),
    [
        (np.zeros((300, 4)), "expected an object array of \\(T, 4\\) events or an \\(N, 4, T\\)"),
        (np.zeros((2, 5, 375)), "must be \\(N, 4, T\\)"),
        (np.zeros((2, 3, 4, 5)), "ndim 4"),
        (np.zeros((0, 4, 375)), "holds no events"),
    ],
    ids=["2-D", "wrong-state-axis", "4-D", "empty"],
)
def test_wrong_shapes_are_refused(tmp_path, array, message):
    path = tmp_path / "a.npy"
    np.save(path, array)
    with pytest.raises(DataError, match=message) as info:
        load_unit(path, Criteria())
    assert info.value.path == path


def test_wrong_entries_are_refused(tmp_path):
    with pytest.raises(DataError, match="entry 1 has 5 columns, expected 4"):
        load_unit(save_objects(tmp_path / "a.npy", [event(200), np.zeros((200, 5))]), Criteria())
    with pytest.raises(DataError, match=r"entry 0 has shape \(200,\)"):
        load_unit(save_objects(tmp_path / "b.npy", [np.zeros(200)]), Criteria())
    with pytest.raises(DataError, match="entry 0 is not a numeric array"):
        load_unit(save_objects(tmp_path / "c.npy", [{"gap": 1}]), Criteria())
    objects2d = np.empty((2, 2), dtype=object)
    np.save(tmp_path / "d.npy", objects2d, allow_pickle=True)
    with pytest.raises(DataError, match="must be 1-D"):
        load_unit(tmp_path / "d.npy", Criteria())


def test_inconsistent_relative_speed_is_refused(tmp_path):
    bad = event(200)
    bad[50:, 2] += 0.5
    with pytest.raises(DataError, match="entry 1, sample 50: off by up to 0.500"):
        load_unit(save_objects(tmp_path / "a.npy", [event(200), bad]), Criteria())
    flipped = event(200)
    flipped[:, 2] *= -1
    with pytest.raises(DataError, match="follower - leader throughout"):
        load_unit(save_objects(tmp_path / "b.npy", [flipped]), Criteria())
    swapped = event(200)[:, [0, 3, 2, 1]]  # leader and follower speed columns swapped
    with pytest.raises(DataError, match="column order"):
        load_unit(save_objects(tmp_path / "c.npy", [swapped]), Criteria())
    assert len(load_unit(save_objects(tmp_path / "d.npy", [bad]), Criteria(), dv_tolerance=0.6)) == 1


def test_nan_negative_and_implausible_speeds_are_refused(tmp_path):
    nan = event(200)
    nan[5, 0] = np.nan
    with pytest.raises(DataError, match="spacing has 1 NaN or infinite value\\(s\\), first at entry 0, sample 5"):
        load_unit(save_objects(tmp_path / "a.npy", [nan]), Criteria())
    negative = event(200, v_follower=0.2, v_leader=0.0)
    negative[:, 1] -= 5.5  # -5.3 m/s: backwards, not standstill noise
    negative[:, 2] = negative[:, 3] - negative[:, 1]
    with pytest.raises(DataError, match=r"b\.npy: follower speed has speed -5\.31 m/s, below -1 m/s"):
        load_unit(save_objects(tmp_path / "b.npy", [negative]), Criteria())
    kmh = event(200)
    kmh[:, 1:] *= 3.6 * 2  # 108-115 "m/s": km/h
    with pytest.raises(DataError, match="follower speed reaches"):
        load_unit(save_objects(tmp_path / "c.npy", [kmh]), Criteria())


def test_speeds_a_little_below_zero_are_standstill_stored_as_zero(tmp_path):
    rows = event(200, v_follower=0.2, v_leader=0.0)
    rows[:, 1] -= 0.5  # -0.31 to -0.29 m/s: a follower at standstill, measured with noise
    rows[:, 2] = rows[:, 3] - rows[:, 1]  # the relative speed as released, of the speeds as released
    (only,) = load_unit(save_objects(tmp_path / "a.npy", [rows]), Criteria())
    np.testing.assert_array_equal(only.v_follower, np.zeros(200))
    np.testing.assert_array_equal(only.v_leader, rows[:, 3])
    np.testing.assert_array_equal(only.gap, rows[:, 0])


def test_object_arrays_of_lists_and_scalars_load_without_a_flag(tmp_path):
    rows = event(200)
    path = save_objects(tmp_path / "a.npy", [rows, rows.tolist(), [[np.float64(x) for x in r] for r in rows[:160]]])
    events = load_unit(path, Criteria())
    assert [e.n_samples for e in events] == [200, 200, 160]
    np.testing.assert_array_equal(events[1].gap, rows[:, 0])


def test_crafted_pickle_is_refused_without_running_code(tmp_path):
    marker = tmp_path / "ran"
    array = np.empty(1, dtype=object)
    array[0] = RunsCode(marker)
    path = tmp_path / "a.npy"
    np.save(path, array, allow_pickle=True)
    with pytest.raises(DataError, match=r"a\.npy: refused: the object array's pickle asks for builtins\.exec"):
        load_unit(path, Criteria())
    assert not marker.exists()
    np.load(path, allow_pickle=True)  # the file is live: NumPy's own loader runs it
    assert marker.exists()


def test_truncated_numeric_array_is_refused_before_reading(tmp_path):
    path = tmp_path / "a.npy"
    np.save(path, np.stack([event(375).T] * 3))
    path.write_bytes(path.read_bytes()[:-8])
    with pytest.raises(DataError, match=r"truncated: 35992 data bytes, the header needs 36000"):
        load_unit(path, Criteria())


class RunsCode:
    """An object whose pickle runs code that creates ``marker`` (a crafted release)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return exec, (f"open({str(self.marker)!r}, 'w').close()",)


def test_truncated_and_foreign_files_are_refused(tmp_path):
    path = tmp_path / "a.npy"
    np.save(path, np.stack([event(375).T] * 3))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match="cannot read as a .npy array"):
        load_unit(path, Criteria())
    path = save_objects(tmp_path / "b.npy", [event(200), event(200)])
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 100])
    with pytest.raises(DataError, match="cannot read as a .npy array"):
        load_unit(path, Criteria())
    (tmp_path / "c.npy").write_text("spacing,speed\n1,2\n")
    with pytest.raises(DataError, match="cannot read"):
        load_unit(tmp_path / "c.npy", Criteria())


def test_discover_and_empty_directory(tmp_path):
    with pytest.raises(DataError, match="holds no FollowNet"):
        discover(tmp_path)
    save_objects(tmp_path / "test.npy", [event(200)])
    save_objects(tmp_path / "train.npy", [event(200), event(160)])
    events = load_events("follownet", tmp_path, progress=False)
    assert [e.recording for e in events] == ["test/0", "train/0", "train/1"]
