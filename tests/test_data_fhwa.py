"""FHWA pairs: the bundled counts, and bad input."""

import shutil
from collections import Counter

import numpy as np
import pytest

from editfollower.bundled import bundled
from editfollower.core.errors import DataError, NoEventsError
from editfollower.data import Criteria, load_events

FHWA = bundled("fhwa").path
PAIR = FHWA / "HV" / "run-1-veh-68-pair-100.csv"  # 546 samples


@pytest.fixture(scope="module")
def events():
    return load_events("fhwa", FHWA, progress=False)


def test_default_criteria_give_61_hv_and_21_acc_events(events):
    assert Counter(e.leader_type for e in events) == {"HV": 61, "ACC": 21}
    assert len({e.group for e in events if e.leader_type == "HV"}) == 40
    assert all(e.duration >= 15.0 and e.dt == 0.1 for e in events)
    assert all((e.gap > 0).all() for e in events)


def test_units_and_values_follow_the_file(events):
    event = next(e for e in events if e.event_id.startswith("fhwa/run-1-veh-68-pair-100/"))
    assert event.n_samples == 546 and event.recording == "run-1"
    assert (event.follower_id, event.leader_id) == ("68", "63")
    import pandas as pd

    raw = pd.read_csv(PAIR)
    np.testing.assert_array_equal(event.gap, raw["spacing"].to_numpy())
    np.testing.assert_array_equal(event.v_leader, raw["vLeaderReal"].to_numpy())
    # speed_difference is follower - leader in the source; our dv is leader - follower
    np.testing.assert_allclose(event.dv, -raw["speed_difference"].to_numpy(), atol=1e-9)


def test_criteria_are_parameters():
    shorter = load_events("fhwa", FHWA, Criteria(min_duration=10.0), progress=False)
    assert len(shorter) > 82
    far = load_events("fhwa", FHWA, Criteria(min_gap=40.0), progress=False)
    assert all((e.gap > 40).all() for e in far)


def _copy(tmp_path, edit):
    text = PAIR.read_text()
    target = tmp_path / "HV" / PAIR.name
    target.parent.mkdir()
    target.write_text(edit(text))
    return target


def test_missing_column_names_file_and_column(tmp_path):
    target = _copy(tmp_path, lambda t: t.replace("vFollowerReal,", "vFollower,", 1))
    with pytest.raises(DataError, match=r"run-1-veh-68-pair-100\.csv: missing column\(s\) vFollowerReal"):
        load_events("fhwa", target, progress=False)


def test_nan_is_refused(tmp_path):
    lines = PAIR.read_text().splitlines()
    cells = lines[10].split(",")
    cells[3] = "nan"  # vLeaderReal
    lines[10] = ",".join(cells)
    target = _copy(tmp_path, lambda t: "\n".join(lines) + "\n")
    with pytest.raises(DataError, match="vLeaderReal has 1 NaN"):
        load_events("fhwa", target, progress=False)


def test_truncated_file_is_refused(tmp_path):
    target = _copy(tmp_path, lambda t: t[: len(t) // 2 + 7])
    with pytest.raises(DataError, match="pair-100.csv: cannot read as CSV"):
        load_events("fhwa", target, progress=False)


def test_speeds_in_kmh_are_refused(tmp_path):
    import pandas as pd

    raw = pd.read_csv(PAIR)
    raw["vFollowerReal"] *= 3.6
    target = tmp_path / "pair.csv"
    raw.to_csv(target, index=False)
    with pytest.raises(DataError, match="vFollowerReal reaches .* km/h"):
        load_events("fhwa", target, progress=False)


def test_empty_directory_and_no_events(tmp_path):
    with pytest.raises(DataError, match="directory holds no FHWA pair CSV files"):
        load_events("fhwa", tmp_path, progress=False)
    short = tmp_path / "short"
    short.mkdir()
    shutil.copy(FHWA / "HV" / "run-1-veh-16-pair-18.csv", short)  # 9.2 s
    with pytest.raises(
        NoEventsError, match=r"no car-following event satisfies the criteria \(constant leader, >= 15 s"
    ):
        load_events("fhwa", short, progress=False)


def test_unknown_source_and_option():
    with pytest.raises(DataError, match="unknown source 'nope'; known sources: fhwa"):
        load_events("nope", FHWA)
    with pytest.raises(DataError, match="unknown option"):
        load_events("fhwa", FHWA, progress=False, colour="red")
