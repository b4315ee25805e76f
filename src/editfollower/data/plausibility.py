"""The one plausibility check of every loader: the physical limits of speeds, gaps, accelerations, time steps and
vehicle lengths.

A loader reads a file, turns its columns into SI units and builds events; before it returns them it passes what
it stores through :func:`check_plausible` (or :func:`check_events`, which checks every array of the events).
The limits below, and the two allowances for measurement noise, are stated once, here, and apply to every
source. The check exists so that a corrupt file is refused whole, and it must not refuse a real release for the
noise real recordings carry.

Invalid sample versus corrupt file:

- A missing, blank or NaN value is an *invalid sample*: the vehicle was not observed there. It is the loader's
  business as before: it breaks the event at that sample, or, in formats released without gaps (FHWA, highD,
  FollowNet), the loader refuses the file. This module skips NaN.
- A value beyond physics (a speed of 1e308 m/s or of -5 m/s, an acceleration of 500 m/s^2, a gap of 1e308 m,
  infinity, a time step of 0 or 10 s) is a *corrupt file*: no vehicle can have it, so the column is in another
  unit, shifted, or damaged, and its neighbours cannot be trusted either. It is never silently dropped or
  clipped: the file is refused with a :class:`~editfollower.core.errors.DataError` naming the file, the quantity, the
  offending value and the limit.

Two allowances for the noise of real recordings:

- **Standstill.** A recorded speed along the direction of travel (FHWA, NGSIM ``v_Vel``, OpenACC ``Speed``,
  highD ``xVelocity`` signed by ``drivingDirection``, FollowNet arrays) comes from GNSS Doppler, a spline through
  gaps, or differences of noisy positions, so a vehicle at standstill reads a little below 0. Down to
  :data:`STANDSTILL_TOLERANCE` below 0 a speed is a measurement of standstill and is stored as 0; further below,
  the file is corrupt (a column of another sign or shifted). Loaders pass such columns through
  :func:`speed_along_travel`, on the raw values. Waymo's velocities are vectors: their magnitude is checked, and a
  negative component along the box heading is a vehicle backing up (stored as 0 by the loader), not noise.
- **Estimated accelerations.** An acceleration a tracker estimates (Waymo's label metadata) or a loader
  differentiates from poses (the Waymo SDC's) can spike past :data:`MAX_ACCELERATION` for one sample in real
  data. Such a sample is invalid, not the file: :func:`acceleration_spikes` returns the mask the loader marks
  invalid (the event breaks there, as at a NaN, so nothing implausible is stored). Only an absurd estimate
  (beyond :data:`ABSURD_ACCELERATION`, or infinite) refuses the file. Accelerations a dataset releases as its own
  smoothed column (FHWA, highD, NGSIM) keep the strict limit of :func:`check_plausible`.

Speeds and accelerations are a vehicle's own state, so loaders check them on every value they read (whether or
not the criteria keep that sample). A gap depends on which vehicle the loader pairs as the leader, and a wrong
pairing (a tracking glitch, a leader id that points elsewhere) is an invalid sample that the criteria drop, so
gaps are checked on what the loader stores.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from editfollower.core.errors import DataError
from editfollower.core.types import Event

#: Speed range [m/s] of what a loader stores. Every loader stores the speed as a magnitude along the direction
#: of travel, so a negative value is impossible; 75 m/s (270 km/h) is above any vehicle on the roads these
#: datasets record (German motorways without a limit included). A larger value means the column is in km/h, ft/s
#: or mph, not m/s.
SPEED_RANGE = (0.0, 75.0)  # [m/s]
#: How far below 0 a recorded speed along the direction of travel may read and still be a measurement of
#: standstill [m/s]. GNSS Doppler noise is centimetres per second, a spline's undershoot or the difference of
#: decimetre-noisy positions over 0.1 s some tenths; -1 m/s (3.6 km/h backwards) leaves room for them, while a
#: column of the wrong sign or shifted by an offset reads far lower wherever the traffic moves.
STANDSTILL_TOLERANCE = 1.0  # [m/s]
#: Gap range [m]. Boxes may overlap by at most a vehicle length (a 25 m road train) in a glitch or a collision;
#: a deeper overlap puts the leader behind the follower. No source sees a leader 1 km ahead (highD covers about
#: 420 m of road, NGSIM sections 500-640 m, Waymo's sensors a few hundred metres), and at 75 m/s a 1 km gap is
#: 13 s: far past any car-following interaction, in the GPS-based sources (FHWA, OpenACC) as well.
GAP_RANGE = (-25.0, 1000.0)  # [m]
#: Largest |acceleration| [m/s^2], as recorded. Tyre-road friction caps braking at about 10 m/s^2 and no road
#: car accelerates harder; recorded accelerations are differentiated positions or speeds and carry noise on
#: top, so the limit leaves half as much again before a value counts as corrupt.
MAX_ACCELERATION = 15.0  # [m/s^2]
#: Largest |acceleration| [m/s^2] of an *estimate* (tracker output, differentiated poses) that counts as one
#: noisy sample rather than a corrupt file: ten times :data:`MAX_ACCELERATION`. That leaves room for the
#: one-sample spikes of real estimates (a pose or box that jumps a few decimetres, differentiated twice at 10 Hz);
#: beyond it no estimator's noise explains the value.
ABSURD_ACCELERATION = 10.0 * MAX_ACCELERATION  # [m/s^2]
#: Sample period range [s]. No trajectory dataset samples faster than 1 kHz; at a step above 1 s a follower at
#: motorway speed moves 30 m between samples, too coarse for car-following dynamics (the sources sample at
#: 10-25 Hz).
DT_RANGE = (1e-3, 1.0)  # [s]
#: Longest time one recording may span [s]: a day. The sources record minutes to an hour per file (a highD
#: recording about 17 min, an NGSIM period 15 min, an OpenACC or FHWA run well under an hour); a time column that
#: jumps beyond a day is corrupt, and a loader never lets such a span size what it computes.
MAX_DURATION_S = 86_400.0  # [s]
#: Vehicle length range [m] of what a store holds (NaN: unknown). Above 0, and at most twice the 25 m road train
#: the gap range allows for: a longer "vehicle" is a value in another unit or a damaged one.
LENGTH_RANGE = (0.0, 50.0)  # [m]


def check_plausible(
    path: str | Path,
    *,
    speed: np.ndarray | float | None = None,
    gap: np.ndarray | float | None = None,
    acceleration: np.ndarray | float | None = None,
    dt: np.ndarray | float | None = None,
    time: np.ndarray | None = None,
    duration: float | None = None,
    what: str = "",
    unit: str = "m/s",
) -> None:
    """Refuse a file holding a value beyond the physics of road vehicles (the limits are this module's constants).

    Args:
        path: the file the values come from, for the message.
        speed: speeds [m/s], any shape, already converted to m/s and >= 0 (magnitudes, or what
            :func:`speed_along_travel` returned); NaN is skipped.
        gap: bumper-to-bumper gaps [m], any shape; NaN is skipped.
        acceleration: accelerations [m/s^2], any shape, signed; NaN is skipped.
        dt: sample period(s) [s], a number or an array.
        time: (N,) timestamps [s] of one track, which must strictly increase.
        duration: the time one recording spans [s], at most :data:`MAX_DURATION_S`.
        what: where the values come from (a column, an event), for the message.
        unit: the unit the speed column was read in, for the message (``"ft/s"``: NGSIM).

    Raises:
        DataError: naming the file, the quantity, the most extreme offending value and the limit.
    """
    label = what or "the data"
    if speed is not None:
        _check_speed(
            path, speed, SPEED_RANGE[0], label, unit, "speeds are magnitudes, so the column is damaged or shifted"
        )
    if gap is not None:
        low, high = GAP_RANGE
        value = _most_extreme_outside(gap, low, high)
        if value is not None:
            raise DataError(
                f"{label} has gap {value:.6g} m, outside the plausible [{low:g}, {high:g}] m: a corrupt file?", path
            )
    if acceleration is not None:
        value = _most_extreme_outside(acceleration, -MAX_ACCELERATION, MAX_ACCELERATION)
        if value is not None:
            raise DataError(
                f"{label} has acceleration {value:.6g} m/s^2, beyond the plausible +-{MAX_ACCELERATION:g} m/s^2 "
                "(more than any road vehicle brakes or accelerates): a corrupt file or another unit?",
                path,
            )
    if dt is not None:
        low, high = DT_RANGE
        value = _most_extreme_outside(dt, low, high, skip_nan=False)
        if value is not None:
            raise DataError(f"{label} has time step {value:.6g} s, outside the plausible [{low:g}, {high:g}] s", path)
    if duration is not None and not (0.0 <= duration <= MAX_DURATION_S):
        raise DataError(
            f"{label} spans {duration:.6g} s, beyond the {MAX_DURATION_S:g} s (a day) the longest recording lasts: "
            "a corrupt time column?",
            path,
        )
    if time is not None:
        steps = np.diff(np.asarray(time, dtype=np.float64))
        bad = ~(steps > 0)  # NaN timestamps fail too: a track's clock has no blanks
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise DataError(
                f"{label}: time does not strictly increase: sample {i + 1} is {steps[i]:.6g} s after sample {i}", path
            )


def speed_along_travel(path: str | Path, speed: np.ndarray, *, what: str = "", unit: str = "m/s") -> np.ndarray:
    """The speeds to store from a recorded, signed speed along the direction of travel: standstill noise read as 0.

    A value down to :data:`STANDSTILL_TOLERANCE` below 0 is a measurement of standstill (GNSS Doppler, a spline,
    differenced positions) and becomes 0; a lower one, or one above the highest plausible speed, is a corrupt
    file. Checked on the raw values, so a column of the wrong sign cannot pass as a store of zeros.

    Args:
        path: the file the values come from, for the message.
        speed: recorded speeds [m/s], any shape, already converted to m/s; NaN is kept (an invalid sample).
        what: where the values come from (a column), for the message.
        unit: the unit the column was read in, for the message (``"ft/s"``: NGSIM).

    Returns:
        A float64 copy of ``speed`` of the same shape, negative values set to 0.

    Raises:
        DataError: naming the file, the column, the most extreme offending value and the limit.
    """
    values = np.array(speed, dtype=np.float64)
    reason = "more than standstill noise, so the column is damaged, shifted or of the other sign"
    _check_speed(path, values, -STANDSTILL_TOLERANCE, what or "the data", unit, reason)
    values[values < 0] = 0.0  # NaN compares False and stays
    return values


def acceleration_spikes(path: str | Path, acceleration: np.ndarray, *, what: str = "") -> np.ndarray:
    """Which samples of an *estimated* acceleration are implausible spikes, to be marked invalid by the loader.

    A tracker's estimate or a loader's derivative of poses can spike past :data:`MAX_ACCELERATION` for a sample
    in real data: that sample is invalid, the file is not. An absurd value (beyond :data:`ABSURD_ACCELERATION`,
    infinity included) no estimate explains: it refuses the file.

    Args:
        path: the file the values come from, for the message.
        acceleration: estimated accelerations [m/s^2], any shape, signed or magnitudes; NaN is skipped.
        what: where the values come from (a field), for the message.

    Returns:
        Bool mask of the shape of ``acceleration``: True where ``|acceleration| > MAX_ACCELERATION``.

    Raises:
        DataError: naming the file, the field, the most extreme absurd value and the limit.
    """
    values = np.asarray(acceleration, dtype=np.float64)
    value = _most_extreme_outside(values, -ABSURD_ACCELERATION, ABSURD_ACCELERATION)
    if value is not None:
        raise DataError(
            f"{what or 'the data'} has acceleration {value:.6g} m/s^2, beyond +-{ABSURD_ACCELERATION:g} m/s^2 "
            f"(ten times the plausible +-{MAX_ACCELERATION:g} m/s^2): more than the noise of any estimate, so the "
            "file is corrupt",
            path,
        )
    return np.abs(values) > MAX_ACCELERATION  # NaN compares False: already an invalid sample


def check_events(path: str | Path, events: Iterable[Event]) -> None:
    """:func:`check_plausible` on everything ``events`` store: gaps, speeds, accelerations and periods; and
    :func:`check_event_fields` (start times and vehicle lengths).

    Raises:
        DataError: naming the file, the first event holding an implausible value, the quantity and the limit.
    """
    events = list(events)
    check_event_fields(path, events)
    for event in events:
        check_plausible(
            path,
            speed=np.concatenate([event.v_follower, event.v_leader]),
            gap=event.gap,
            acceleration=np.concatenate([event.a_follower, event.a_leader]),
            dt=event.dt,
            what=f"event {event.event_id}",
        )


def check_event_fields(path: str | Path, events: Iterable[Event]) -> None:
    """Refuse events whose scalars no recording gives: a non-finite start time ``t0``, or a vehicle length
    (``follower_length``, ``leader_length``) that is neither NaN (unknown) nor in :data:`LENGTH_RANGE`.

    Part of :func:`check_events` (every loader's check, and the event store's on read); the event store's writer
    runs it too, so no store holds what its reader refuses.

    Raises:
        DataError: naming the file, the event, the field and its value.
    """
    low, high = LENGTH_RANGE
    for event in events:
        if not math.isfinite(event.t0):
            raise DataError(f"event {event.event_id} has start time t0 = {event.t0!r}: not a finite number of s", path)
        for name in ("follower_length", "leader_length"):
            value = getattr(event, name)
            if not math.isnan(value) and not low < value <= high:
                raise DataError(
                    f"event {event.event_id} has {name} {value:.6g} m, outside the plausible ({low:g}, {high:g}] m "
                    "(NaN for unknown)",
                    path,
                )


def _check_speed(path: str | Path, speed: np.ndarray | float, low: float, label: str, unit: str, reason: str) -> None:
    """Refuse speeds [m/s] above ``SPEED_RANGE[1]`` or below ``low``; ``reason`` says why a low one is corrupt."""
    high = SPEED_RANGE[1]
    value = _most_extreme_outside(speed, low, high)
    if value is not None and value > high:
        raise DataError(
            f"{label} reaches {value:.1f} m/s ({value * 3.6:.0f} km/h) when read as {unit}, above the highest "
            f"plausible speed of {high:g} m/s: no road vehicle drives that fast, so the column is in another "
            "unit (km/h, mph or ft/s?) or damaged",
            path,
        )
    if value is not None:
        raise DataError(f"{label} has speed {value:.6g} m/s, below {low:g} m/s: {reason}", path)


def _most_extreme_outside(values: np.ndarray | float, low: float, high: float, skip_nan: bool = True) -> float | None:
    """The largest of ``values`` above ``high``, else the smallest below ``low`` (infinities included), else None.

    NaN is skipped, or, when not ``skip_nan``, returned as the offending value.
    """
    values = np.asarray(values, dtype=np.float64).ravel()
    above, below = values > high, values < low
    if above.any():
        return float(values[above].max())
    if below.any():
        return float(values[below].min())
    if not skip_nan and np.isnan(values).any():
        return float("nan")
    return None
