"""What a :class:`~editfollower.control.follower.Follower` accepts as an observation, and the checks that refuse the
rest.

An observation is a gap [m] and two speeds [m/s], scalars or (N,) arrays, or a recorded history (H, 4) or
(N, H, 4) in :class:`~editfollower.core.types.Feature` order. NaN, infinite, negative and physically implausible
values (a speed above :data:`MAX_SPEED`, a gap above :data:`MAX_GAP`), what is not a number, empty arrays and shapes
that do not fit raise :class:`ObservationError` (a ``ValueError`` and an
:class:`~editfollower.core.errors.EditFollowerError`), naming the vehicle and the value, before anything reaches
the model, its rolling history or the safety filter.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np

from editfollower.core.errors import DataError
from editfollower.core.types import N_STATE_FEATURES, Feature

#: Largest speed [m/s] an observation may hold: 360 km/h, above any road vehicle (and above the loaders' 75 m/s
#: plausibility limit of recorded data, so that no simulated or driven state near it is refused).
MAX_SPEED = 100.0
#: Largest gap [m] an observation may hold: past any sensor's range and any car-following interaction.
MAX_GAP = 1e4
#: quantity -> (the largest value an observation may hold, its unit)
LIMITS = {"gap": (MAX_GAP, "m"), "v_follower": (MAX_SPEED, "m/s"), "v_leader": (MAX_SPEED, "m/s")}


class ObservationError(DataError):
    """An observation the controller cannot act on: NaN, infinite, negative, above :data:`MAX_SPEED` or
    :data:`MAX_GAP`, not a number, or of the wrong shape."""


def as_vector(name: str, value: Any) -> np.ndarray:
    """A scalar or (N,) array as a float64 (N,) or () array; refuses other shapes and what is not a number."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):  # text, objects, an int beyond the float64 range
        raise ObservationError(f"{name} must be a number or an array of numbers, got {value!r:.80}") from None
    if array.ndim > 1:
        raise ObservationError(f"{name} must be a scalar or an array of shape (N,), got shape {array.shape}")
    return array


def check_values(name: str, array: np.ndarray, limit: float, unit: str) -> None:
    """Refuse NaN, infinite, negative values and values above ``limit`` [unit], naming the first offending
    vehicle (the (N,) or (N, H) ``array`` holds the observations of quantity ``name``)."""
    bad = ~np.isfinite(array) | (array < 0) | (array > limit)
    if bad.any():
        flat = int(np.flatnonzero(bad.reshape(-1))[0])
        i, value = flat // (array.shape[1] if array.ndim == 2 else 1), float(array.reshape(-1)[flat])
        if math.isfinite(value) and value > limit:
            raise ObservationError(
                f"{name} of vehicle {i} is {value:g} {unit}, above the {limit:g} {unit} the follower accepts "
                "(physically implausible: a unit error or a corrupt value)"
            )
        what = "NaN" if math.isnan(value) else "infinite" if math.isinf(value) else "negative"
        raise ObservationError(f"{name} of vehicle {i} is {what} ({value}); the follower needs finite values >= 0")


def checked_history(history: Any, h: int) -> np.ndarray:
    """A recorded history (H', 4) or (N, H', 4) as (N, H, 4) float64 (see :meth:`Follower.reset`), its values
    checked as :meth:`Follower.step` checks observations."""
    try:
        array = np.asarray(history, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise ObservationError("history must be an array of numbers, (H, 4) or (N, H, 4)") from None
    if array.ndim == 2:
        array = array[None]
    if array.ndim != 3 or array.shape[2] != N_STATE_FEATURES or array.shape[1] < 1 or array.shape[0] < 1:
        raise ObservationError(f"history must be (H, 4) or (N, H, 4), got shape {np.shape(history)}")
    for name, column in (("gap", Feature.GAP), ("v_leader", Feature.V_LEADER), ("v_follower", Feature.V_FOLLOWER)):
        check_values(f"history {name}", array[:, :, column], *LIMITS[name])
    if not (np.abs(array[:, :, Feature.DV]) <= MAX_SPEED).all():  # NaN fails too
        raise ObservationError(f"history dv must be finite and within +-{MAX_SPEED:g} m/s")
    if array.shape[1] < h:
        array = np.concatenate([np.repeat(array[:, :1], h - array.shape[1], axis=1), array], axis=1)
    return array[:, -h:]


def renamed_speeds(v_follower: Any, v_leader: Any, v_ego: Any, v_lead: Any) -> tuple[Any, Any]:
    """(v_follower, v_leader) of a :meth:`Follower.step` call that may use the former keywords ``v_ego`` and
    ``v_lead`` (with a ``DeprecationWarning``); a speed given twice or not at all is a ``TypeError``."""
    if v_ego is not None:
        if v_follower is not None:
            raise TypeError("Follower.step() got both 'v_follower' and its former name 'v_ego'")
        warnings.warn("Follower.step(v_ego=...) is deprecated, use v_follower=...", DeprecationWarning, stacklevel=3)
        v_follower = v_ego
    if v_lead is not None:
        if v_leader is not None:
            raise TypeError("Follower.step() got both 'v_leader' and its former name 'v_lead'")
        warnings.warn("Follower.step(v_lead=...) is deprecated, use v_leader=...", DeprecationWarning, stacklevel=3)
        v_leader = v_lead
    if v_follower is None or v_leader is None:
        raise TypeError("Follower.step() needs gap, v_follower and v_leader")
    return v_follower, v_leader
