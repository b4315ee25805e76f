"""The noise of real recordings loads: a speed a little below 0 at standstill, a one-sample spike of an estimated
acceleration. Beyond the allowances of :mod:`editfollower.data.plausibility` (a speed of -5 m/s, an estimate of
1e308 m/s^2) the file is refused. Each case ends as in tests/test_hostile.py: a clean error naming the file or a
valid store.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from editfollower.core.errors import DataError
from editfollower.core.types import Event
from editfollower.data import load_events, tfrecord, waymo_protos
from tests.test_data_ngsim import Scene, pair
from tests.test_data_ngsim import write as write_ngsim
from tests.test_data_waymo import N_FRAMES as WAYMO_FRAMES
from tests.test_data_waymo import make_frame
from tests.test_hostile import (
    CLEAN,
    FHWA_PAIR,
    HIGHD_FILES,
    VALID,
    WAYMO_NAMES,
    edit_records,
    join_csv,
    load_highd,
    load_waymo,
    put,
    row_at,
    set_label,
    settle,
    split_csv,
)


def set_speed_along(data: bytes, column: str, fraction: float, speed: float) -> bytes:
    """``data`` with the signed speed cell of ``column`` in the row at ``fraction`` set to ``speed`` [file units]
    along the direction that cell moves in (a negative ``speed``: backwards)."""
    header, rows = split_csv(data)
    cell = rows[row_at(rows, fraction)]
    j = header.index(column)
    cell[j] = repr(speed * math.copysign(1.0, float(cell[j])))
    return join_csv(header, rows)


def assert_standstill_stored_as_zero(events: list[Event], pristine: list[Event]) -> None:
    """The events of a file with one speed of standstill noise: those of the pristine file, that speed 0."""

    def speeds(found: list[Event]) -> dict[str, np.ndarray]:
        return {e.event_id: np.concatenate([e.v_follower, e.v_leader]) for e in found}

    altered, before = speeds(events), speeds(pristine)
    assert altered.keys() == before.keys()
    for key, values in altered.items():
        assert (values[values != before[key]] == 0.0).all()


@pytest.fixture(scope="module")
def ngsim_bytes(tmp_path_factory) -> bytes:
    """An NGSIM portal CSV: a leader and a follower for 20 s."""
    return write_ngsim(tmp_path_factory.mktemp("ngsim") / "a.csv", [pair(Scene())]).read_bytes()


def test_fhwa_standstill_noise_is_stored_as_zero(tmp_path):
    data = FHWA_PAIR.read_bytes()
    pristine = load_events("fhwa", put(tmp_path / "pristine", {"pair.csv": data}) / "pair.csv", progress=False)
    path = put(tmp_path, {"pair.csv": set_speed_along(data, "vFollowerReal", 0.5, -0.3)}) / "pair.csv"
    assert settle(lambda: load_events("fhwa", path, progress=False), tmp_path, "pair.csv") == VALID
    (event,) = load_events("fhwa", path, progress=False)
    assert (event.v_follower == 0.0).sum() == 1
    assert_standstill_stored_as_zero([event], pristine)


@pytest.mark.parametrize("fraction", [0.1, 0.45, 0.8])
def test_highd_standstill_noise_loads_and_backwards_is_a_corrupt_file(tmp_path, highd_files, fraction):
    pristine = load_highd(put(tmp_path / "pristine", highd_files) / "01_tracks.csv")
    files = dict(highd_files)
    files["01_tracks.csv"] = set_speed_along(highd_files["01_tracks.csv"], "xVelocity", fraction, -0.3)
    tracks = put(tmp_path / "noise", files) / "01_tracks.csv"
    assert settle(lambda: load_highd(tracks), tmp_path / "noise", *HIGHD_FILES) == VALID
    assert_standstill_stored_as_zero(load_highd(tracks), pristine)
    files["01_tracks.csv"] = set_speed_along(highd_files["01_tracks.csv"], "xVelocity", fraction, -5.0)
    tracks = put(tmp_path / "backwards", files) / "01_tracks.csv"
    with pytest.raises(DataError, match=r"01_tracks\.csv: column xVelocity has speed -5 m/s, below -1 m/s"):
        load_highd(tracks)
    assert settle(lambda: load_highd(tracks), tmp_path / "backwards", "01_tracks.csv") == CLEAN


def test_ngsim_standstill_noise_loads_and_backwards_is_a_corrupt_file(tmp_path, ngsim_bytes):
    pristine = load_events("ngsim", put(tmp_path / "pristine", {"a.csv": ngsim_bytes}) / "a.csv", progress=False)
    path = put(tmp_path / "noise", {"a.csv": set_speed_along(ngsim_bytes, "v_Vel", 0.5, -1.0)}) / "a.csv"  # ft/s
    assert settle(lambda: load_events("ngsim", path, progress=False), tmp_path / "noise", "a.csv") == VALID
    events = load_events("ngsim", path, progress=False)
    assert_standstill_stored_as_zero(events, pristine)
    assert any((e.v_follower == 0.0).any() for e in events)
    path = put(tmp_path / "backwards", {"a.csv": set_speed_along(ngsim_bytes, "v_Vel", 0.5, -16.4)}) / "a.csv"
    with pytest.raises(DataError, match=r"a\.csv: column v_Vel has speed -4\.99872 m/s, below -1 m/s"):
        load_events("ngsim", path, progress=False)
    assert settle(lambda: load_events("ngsim", path, progress=False), tmp_path / "backwards", "a.csv") == CLEAN


@pytest.mark.parametrize(("value", "outcome"), [(25.0, VALID), (1e308, CLEAN), (math.inf, CLEAN)])
def test_waymo_estimate_spike_is_an_invalid_sample_and_an_absurd_one_a_corrupt_file(tmp_path, value, outcome):
    def spike(frame):  # one frame in four: the first vehicle label's tracker acceleration
        if frame.timestamp_micros // 100_000 % 4 == 0:
            set_label("accel_x", value)(frame)

    messages = waymo_protos.messages()
    name = WAYMO_NAMES["perception"]
    segment = tmp_path / "pristine.tfrecord"
    tfrecord.write_records(segment, [make_frame(k, messages) for k in range(WAYMO_FRAMES)])
    path: Path = put(tmp_path, {name: edit_records(segment.read_bytes(), "Frame", spike, tmp_path)}) / name
    segment.unlink()
    assert settle(lambda: load_waymo("perception", path), tmp_path, name) == outcome  # nothing above 15 m/s^2 stored
