"""Traffic figures of SUMO's floating-car data, for any scenario: the (vehicle, time) matrices, the oscillation's
amplification along the chain, and the two flow measures (a point detector, Edie's flow over a closed road).

Frames here are one run's fcd rows with at least ``time_s``, ``vehicle``, ``position`` (chain position, 0 in
front) and the column asked for.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from editfollower.control.sim.simulate import amplification


def speed_matrix(frame: pd.DataFrame, column: str = "speed_mps") -> np.ndarray:
    """(P, T) ``column`` of one run, rows by chain position, columns by time (NaN where a vehicle is absent)."""
    return frame.pivot_table(index="position", columns="time_s", values=column, dropna=False).to_numpy()


def chain_amplification(speeds: np.ndarray) -> np.ndarray:
    """(P - 1,) std of each row's speed [m/s] over the row ahead's, rows of ``speeds`` (P, T) in chain order; NaN
    where the one ahead is constant (within 1e-9 m/s)."""
    return amplification(speeds, "std")


def detector_flow(frame: pd.DataFrame, position_m: float) -> tuple[float, int]:
    """Flow [veh/h] at a point ``position_m`` [m] of a straight road and how many vehicles crossed it:
    3600 (n - 1) / (last - first crossing time), crossing times interpolated between steps; NaN below two
    vehicles. ``frame`` needs ``vehicle``, ``time_s`` and ``pos_m``."""
    times = []
    for _, rows in frame.groupby("vehicle"):
        pos, t = rows["pos_m"].to_numpy(), rows["time_s"].to_numpy()
        after = np.flatnonzero(pos >= position_m)
        if len(after) == 0 or after[0] == 0:
            continue  # never reached it, or started beyond it
        i = after[0]
        times.append(t[i - 1] + (position_m - pos[i - 1]) / max(pos[i] - pos[i - 1], 1e-9) * (t[i] - t[i - 1]))
    if len(times) < 2:
        return math.nan, len(times)
    times.sort()
    return 3600.0 * (len(times) - 1) / max(times[-1] - times[0], 1e-9), len(times)


def edie_flow(frame: pd.DataFrame, road_length_m: float) -> float:
    """Edie's flow [veh/h] over a closed road of ``road_length_m`` [m]: the distance all vehicles travelled
    (``odometer_m``) over road length x the frame's time span."""
    odometer = speed_matrix(frame, "odometer_m")
    span = (frame["time_s"].max() - frame["time_s"].min()) or math.nan
    distance = np.nansum(odometer[:, -1] - odometer[:, 0])
    return float(3600.0 * distance / (road_length_m * span))
