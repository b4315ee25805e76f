"""The shared plausibility check: each limit, where it starts, what the message names, and what it lets through."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from editfollower.core.errors import DataError
from editfollower.core.types import Event
from editfollower.data.plausibility import (
    ABSURD_ACCELERATION,
    DT_RANGE,
    GAP_RANGE,
    MAX_ACCELERATION,
    SPEED_RANGE,
    STANDSTILL_TOLERANCE,
    acceleration_spikes,
    check_events,
    check_plausible,
    speed_along_travel,
)
from tests.helpers import make_event


@pytest.mark.parametrize(
    ("quantity", "inside", "outside"),
    [
        ("speed", SPEED_RANGE, (-1e-9, SPEED_RANGE[1] + 1e-9)),
        ("gap", GAP_RANGE, (GAP_RANGE[0] - 1e-9, GAP_RANGE[1] + 1e-9)),
        ("acceleration", (-MAX_ACCELERATION, MAX_ACCELERATION), (-MAX_ACCELERATION - 1e-9, MAX_ACCELERATION + 1e-9)),
        ("dt", DT_RANGE, (DT_RANGE[0] * (1 - 1e-9), DT_RANGE[1] + 1e-9)),
    ],
)
def test_each_limit_is_inclusive_and_refuses_beyond(quantity, inside, outside):
    check_plausible("f.csv", **{quantity: np.array(inside)})
    for value in (*outside, math.inf, -math.inf, 1e308):
        with pytest.raises(DataError, match=r"^f\.csv: ") as info:
            check_plausible("f.csv", **{quantity: np.array([*inside, value])})
        assert info.value.path.name == "f.csv"


def test_nan_is_an_invalid_sample_not_a_corrupt_file():
    nan = np.array([np.nan, 10.0])
    check_plausible("f.csv", speed=nan, gap=nan, acceleration=nan)
    with pytest.raises(DataError, match="time step nan s"):
        check_plausible("f.csv", dt=math.nan)  # a sample period is never missing


def test_messages_name_the_column_quantity_value_and_limit():
    with pytest.raises(DataError, match=r"a\.csv: column v reaches 100\.0 m/s \(360 km/h\) when read as ft/s, above "):
        check_plausible("a.csv", speed=[10.0, 100.0, 80.0], what="column v", unit="ft/s")  # the largest is named
    with pytest.raises(DataError, match=r"column v has speed -2 m/s, below 0 m/s"):
        check_plausible("a.csv", speed=[10.0, -1.0, -2.0], what="column v")
    with pytest.raises(DataError, match=r"gap 1e\+308 m, outside the plausible \[-25, 1000\] m"):
        check_plausible("a.csv", gap=[1e308])
    with pytest.raises(DataError, match=r"acceleration -500 m/s\^2, beyond the plausible \+-15 m/s\^2"):
        check_plausible("a.csv", acceleration=[-500.0])
    with pytest.raises(DataError, match=r"time step 0 s, outside the plausible \[0\.001, 1\] s"):
        check_plausible("a.csv", dt=0.0)


def test_time_must_strictly_increase():
    check_plausible("a.csv", time=[0.0, 0.1, 0.3])
    for time in ([0.0, 0.1, 0.1], [0.0, 0.2, 0.1], [0.0, math.nan, 0.2]):
        with pytest.raises(DataError, match="time does not strictly increase: sample"):
            check_plausible("a.csv", time=time)


def test_check_events_names_the_event_and_covers_every_stored_array():
    good = make_event("test/rec/1-2/0")
    check_events("a.csv", [good])
    for name, value in (("gap", 2000.0), ("v_follower", -1.0), ("v_leader", 80.0), ("a_leader", 50.0)):
        values = np.array(getattr(good, name))
        values[7] = value
        bad = Event(**{**vars(good), name: values})
        with pytest.raises(DataError, match=r"a\.csv: event test/rec/1-2/0 "):
            check_events("a.csv", [good, bad])
    with pytest.raises(DataError, match="time step 2 s"):
        check_events("a.csv", [Event(**{**vars(good), "dt": 2.0})])


def test_speed_along_travel_reads_standstill_noise_as_zero_and_refuses_beyond():
    recorded = np.array([12.0, 0.0, -0.3, -STANDSTILL_TOLERANCE, np.nan, SPEED_RANGE[1]])
    stored = speed_along_travel("f.csv", recorded, what="column v")
    np.testing.assert_array_equal(stored, [12.0, 0.0, 0.0, 0.0, np.nan, SPEED_RANGE[1]])
    assert recorded[2] == -0.3  # the input is not modified
    check_plausible("f.csv", speed=stored)  # what it returns is a valid store
    for value in (-STANDSTILL_TOLERANCE - 1e-9, -5.0, -math.inf):
        with pytest.raises(
            DataError, match=rf"^f\.csv: column v has speed {re.escape(f'{value:.6g}')} m/s, below -1 m/s: more"
        ):
            speed_along_travel("f.csv", np.array([3.0, value, -0.3]), what="column v")
    for value in (SPEED_RANGE[1] + 1e-9, 1e308, math.inf):
        with pytest.raises(DataError, match=r"^f\.csv: column v reaches .* when read as ft/s"):
            speed_along_travel("f.csv", np.array([3.0, value]), what="column v", unit="ft/s")


def test_acceleration_spikes_are_invalid_samples_and_absurd_values_a_corrupt_file():
    estimate = np.array([1.0, -MAX_ACCELERATION, 25.0, np.nan, -ABSURD_ACCELERATION, MAX_ACCELERATION + 1e-9])
    spikes = acceleration_spikes("f.csv", estimate, what="accel")
    np.testing.assert_array_equal(spikes, [False, False, True, False, True, True])
    assert acceleration_spikes("f.csv", np.zeros((2, 3))).shape == (2, 3)
    for value in (ABSURD_ACCELERATION + 1e-9, -500.0, 1e308, math.inf, -math.inf):
        with pytest.raises(
            DataError, match=rf"^f\.csv: accel has acceleration {re.escape(f'{value:.6g}')} m/s\^2, beyond \+-150"
        ):
            acceleration_spikes("f.csv", np.array([1.0, value, 25.0]), what="accel")
