"""What a SUMO comparison reads and writes: SUMO's fcd and statistics XML, the labelled fcd frame, each run's
figures (:func:`summarize_run`), the text table, the Parquet and JSON/CSV files and the speed figure.

Figures in the summary, over t >= ``warmup_s``:

- time gap (:func:`editfollower.core.definitions.time_gap`: gap / v_follower where v_follower >
  :data:`~editfollower.core.definitions.MIN_SPEED_FOR_TIME_GAP`) of every driven vehicle: mean and 5th percentile;
- throughput [veh/h], the scenario kind's (:meth:`~editfollower.control.sim.sumo.scenario.Scenario.traffic_figures`):
  highway, at a virtual detector where the leader starts braking (3600 x (n - 1) / (time from the first to the
  last of the n vehicles that cross it), leader included); ring, Edie's flow over the whole ring, distance
  travelled / (ring length x time);
- string stability: the amplification of each vehicle's speed std over the vehicle ahead's (the leader first on
  the highway, the perturbed vehicle 0 first on the ring), and its maximum; below 1 the perturbation is damped.
  On the ring the wave comes round again, so these ratios tend to 1 either way; there the telling figure is
  ``speed_std_end_mps``, the vehicles' mean speed std over the last quarter of the run: near 0 once the
  perturbation has died out, large while a stop-and-go wave persists;
- safety: collisions (pairs), SUMO's emergency braking and stops, the largest deceleration, the vehicle-steps
  braking harder than the vType's comfortable deceleration (4.5 m/s^2), the smallest gap, and the Follower's
  safety-filter interventions (steps per constraint, summed over vehicles).
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from editfollower.control.sim.sumo.drive import RunPlan
from editfollower.control.sim.sumo.figures import chain_amplification, speed_matrix
from editfollower.control.sim.sumo.scenario import FOLLOWER, LEADER, Scenario
from editfollower.core.definitions import time_gap
from editfollower.core.errors import DataError
from editfollower.core.files import atomic_write

PARQUET_SCHEMA = "editfollower.sumo_fcd"
PARQUET_VERSION = 1
FCD_COLUMNS = (
    "time_s",
    "vehicle",
    "x_m",
    "y_m",
    "pos_m",
    "lane",
    "odometer_m",
    "speed_mps",
    "acceleration_mps2",
    "leader",
    "leader_speed_mps",
    "gap_m",
)
SUMMARY_TEXT_COLUMNS = {
    "mean_time_gap_s": ("time gap [s]", "{:.2f}"),
    "p5_time_gap_s": ("p5 [s]", "{:.2f}"),
    "throughput_veh_h": ("flow [veh/h]", "{:.0f}"),
    "amplification_max": ("max ampl.", "{:.2f}"),
    "speed_std_end_mps": ("end std [m/s]", "{:.2f}"),
    "min_gap_m": ("min gap [m]", "{:.1f}"),
    "collisions": ("collisions", "{:.0f}"),
    "emergency_braking": ("emerg. brakes", "{:.0f}"),
}


# -- SUMO's outputs ------------------------------------------------------------------------------------------


def read_fcd(path: str | Path, dt: float) -> pd.DataFrame:
    """SUMO's fcd XML as a frame, one row per vehicle and step (:data:`FCD_COLUMNS`).

    ``gap_m`` is SUMO's ``leaderGap``, bumper to bumper [m] (NaN without a leader within the lookahead);
    ``time_s`` is snapped to the step grid of ``dt`` [s].

    Raises:
        DataError: the file cannot be read or parsed.
    """
    path = Path(path)
    columns: dict[str, list[Any]] = {name: [] for name in FCD_COLUMNS}
    names = ("x", "y", "pos", "odometer", "speed", "acceleration", "leaderSpeed", "leaderGap")
    targets = ("x_m", "y_m", "pos_m", "odometer_m", "speed_mps", "acceleration_mps2", "leader_speed_mps", "gap_m")
    try:
        for _, element in ET.iterparse(path, events=("end",)):
            if element.tag != "timestep":
                continue
            step = round(float(element.get("time")) / dt)
            for vehicle in element:
                get = vehicle.get
                columns["time_s"].append(step)
                columns["vehicle"].append(get("id"))
                columns["lane"].append(get("lane"))
                columns["leader"].append(get("leaderID") or None)
                for name, target in zip(names, targets, strict=True):
                    columns[target].append(float(get(name, "nan")))
            element.clear()
    except (ET.ParseError, OSError, TypeError, ValueError) as error:
        raise DataError(f"SUMO fcd output cannot be read: {error}", path) from error
    frame = pd.DataFrame(columns)
    frame["time_s"] = (frame["time_s"].to_numpy(dtype=np.float64) * dt).round(9)
    no_leader = frame["leader"].isna()
    frame.loc[no_leader, ["gap_m", "leader_speed_mps"]] = np.nan
    return frame


def read_statistics(path: str | Path | None) -> dict[str, int]:
    """SUMO's safety statistics: collisions, emergency stops and emergency braking (empty if not written)."""
    if path is None or not Path(path).exists():
        return {}
    try:
        safety = ET.parse(path).getroot().find("safety")
    except ET.ParseError as error:
        raise DataError(f"SUMO statistic output cannot be read: {error}", path) from error
    if safety is None:
        return {}
    names = {"collisions": "sumo_collisions", "emergencyStops": "emergency_stops"}
    names["emergencyBraking"] = "emergency_braking"
    return {target: int(float(safety.get(name, 0))) for name, target in names.items()}


def controller_name(plan: RunPlan, follower_name: str) -> str:
    """The run's controller of its driven vehicles: the model's name or ``SUMO IDM`` / ``SUMO ACC``."""
    kinds = set(plan.kinds.values()) - {LEADER}
    return follower_name if FOLLOWER in kinds else f"SUMO {kinds.pop()}"


def label_fcd(frame: pd.DataFrame, scenario: Scenario, plan: RunPlan, follower_name: str) -> pd.DataFrame:
    """Add the run, each vehicle's controller, chain position, psi factor and time gap [s] to an fcd frame
    (in place; returned)."""
    position = {v.vehicle_id: v.position for v in scenario.vehicles()}
    names = {LEADER: LEADER, FOLLOWER: follower_name, "IDM": "SUMO IDM", "ACC": "SUMO ACC"}
    controller = {vehicle: names[kind] for vehicle, kind in plan.kinds.items()}
    frame.insert(0, "run", plan.name)
    frame.insert(2, "controller", frame["vehicle"].map(controller))
    frame.insert(3, "position", frame["vehicle"].map(position).astype(np.int64))
    is_follower = frame["vehicle"].map(plan.kinds) == FOLLOWER
    frame.insert(4, "psi_factor", np.where(is_follower, plan.psi_factor, np.nan))
    frame["time_gap_s"] = time_gap(frame["gap_m"].to_numpy(), frame["speed_mps"].to_numpy())
    return frame


# -- figures of merit ----------------------------------------------------------------------------------------


def summarize_run(frame: pd.DataFrame, scenario: Scenario) -> dict[str, Any]:
    """Figures of one run's fcd rows (see the module docstring), over t >= warmup_s.

    ``frame``: the run's rows of :func:`label_fcd` (with ``controller``, ``position`` and ``time_gap_s``).
    """
    s = scenario
    recorded = s.recorded(frame)
    following = recorded[recorded["controller"] != LEADER]
    gaps_s = following["time_gap_s"].dropna().to_numpy()
    speeds = speed_matrix(recorded)
    amplification = chain_amplification(speeds)
    first = min(s.driven_positions())  # the scripted leader is not part of the oscillation figures
    out: dict[str, Any] = {
        "mean_time_gap_s": float(gaps_s.mean()) if len(gaps_s) else math.nan,
        "p5_time_gap_s": float(np.percentile(gaps_s, 5)) if len(gaps_s) else math.nan,
        "min_gap_m": float(following["gap_m"].min()),
        "mean_speed_mps": float(following["speed_mps"].mean()),
        "min_speed_mps": float(following["speed_mps"].min()),
        "speed_std_mps": float(np.nanmean(np.nanstd(speeds[first:], axis=1))),
        "max_decel_mps2": float(max(0.0, -following["acceleration_mps2"].min())),
        "hard_braking_steps": int((following["acceleration_mps2"] < -s.vtype.decel).sum()),
        "speed_std_end_mps": float(np.nanmean(np.nanstd(speeds[first:, -max(2, speeds.shape[1] // 4) :], axis=1))),
        "amplification_max": float(np.nanmax(amplification)) if np.isfinite(amplification).any() else math.nan,
        "amplification": [None if not math.isfinite(x) else float(x) for x in amplification],
    }
    out.update(s.traffic_figures(frame, speeds))
    return out


def format_summary(summary: pd.DataFrame) -> str:
    """A plain-text table of the summary's main figures, one line per run (for the command line)."""
    columns = [c for c in SUMMARY_TEXT_COLUMNS if c in summary.columns]
    header = ["run"] + [SUMMARY_TEXT_COLUMNS[c][0] for c in columns]
    lines = [header]
    for _, row in summary.iterrows():
        cells = [str(row["run"])]
        for c in columns:
            value = row[c]
            ok = value is not None and not (isinstance(value, float) and math.isnan(value))
            cells.append(SUMMARY_TEXT_COLUMNS[c][1].format(value) if ok else "-")
        lines.append(cells)
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    return "\n".join(
        "  ".join(
            cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(line, widths, strict=True))
        )
        for line in lines
    )


# -- files ---------------------------------------------------------------------------------------------------


def write_fcd(fcd: pd.DataFrame, path: str | Path, meta: dict[str, Any]) -> Path:
    """Write the fcd frame as Parquet (atomically) with the run's description in the file's metadata."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(fcd, preserve_index=False)
    extra = {b"schema": PARQUET_SCHEMA.encode(), b"version": str(PARQUET_VERSION).encode()}
    extra[b"editfollower"] = json.dumps(meta, default=json_value).encode()
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), **extra})
    return atomic_write(path, lambda tmp: pq.write_table(table, tmp), suffix=".parquet")


def write_summary(summary: pd.DataFrame, collisions: pd.DataFrame, out: Path, meta: dict[str, Any]) -> dict[str, Path]:
    """``summary.json`` (the description, every run's figures, the collisions) and ``summary.csv`` (one row per
    run, the per-vehicle amplification left out)."""
    records = [{k: json_value(v) for k, v in row.items()} for row in summary.to_dict(orient="records")]
    text = json.dumps(
        {**meta, "runs": records, "collisions": collisions.to_dict(orient="records")},
        indent=2,
        default=json_value,
    )
    paths = {"summary_json": atomic_write(out / "summary.json", lambda tmp: tmp.write_text(text), suffix=".json")}
    flat = summary.drop(columns=["amplification"], errors="ignore")
    paths["summary_csv"] = atomic_write(out / "summary.csv", lambda tmp: flat.to_csv(tmp, index=False), ".csv")
    return paths


def json_value(value: Any) -> Any:
    """A JSON-ready value: numpy scalars as Python numbers, NaN and infinities as None (null), paths as text."""
    if isinstance(value, (list, tuple)):
        return [json_value(v) for v in value]
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return None if not math.isfinite(float(value)) else float(value)
    if isinstance(value, Path):
        return str(value)
    return value


def plot_speeds(fcd: pd.DataFrame, summary: pd.DataFrame, scenario: Scenario, path: str | Path) -> Path:
    """Speed vs time of every vehicle, one panel per run side by side (same axes), written as a PNG."""
    import matplotlib

    matplotlib.use("Agg")  # files only, never a window; imported here, where a figure is asked for
    import matplotlib.pyplot as plt

    runs = list(summary["run"])
    fig, axes = plt.subplots(1, len(runs), figsize=(4.2 * len(runs), 4.2), sharey=True, squeeze=False)
    colors = plt.get_cmap("viridis")
    n = int(fcd["position"].max()) + 1
    first = min(scenario.driven_positions())
    braking = scenario.braking()
    perturbed = braking.position if braking is not None else None
    for ax, (_, row) in zip(axes[0], summary.iterrows(), strict=True):
        frame = fcd[fcd["run"] == row["run"]]
        for position, rows in frame.groupby("position"):
            is_leader = rows["controller"].iloc[0] == LEADER
            label = _legend_label(int(position), n, first, perturbed, is_leader)
            style = (
                {"color": "black", "lw": 1.6, "ls": "--"} if is_leader else {"color": colors(position / n), "lw": 0.9}
            )
            ax.plot(rows["time_s"], rows["speed_mps"], label=label, **style)
        ax.axvspan(scenario.warmup_s, scenario.perturbation_end_s, color="0.85", zorder=0, label="perturbation")
        ax.set_title(
            f"{row['run']}\n{scenario.wave_title.format_map(row)}, "
            f"time gap {row['mean_time_gap_s']:.2f} s\n{row['throughput_veh_h']:.0f} veh/h, "
            f"{int(row['collisions'])} collisions",
            fontsize=9,
        )
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("speed [m/s]")
    axes[0][0].legend(fontsize=7, loc="lower left")
    title = f"SUMO {scenario.name}: speed of every vehicle per controller ({scenario.description()})"
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()

    def write(tmp: Path) -> None:
        fig.savefig(tmp, dpi=110, format="png")

    try:
        return atomic_write(path, write, suffix=".png")
    finally:
        plt.close(fig)


def _legend_label(position: int, n: int, first: int, perturbed: int | None, is_leader: bool) -> str | None:
    """A legend entry for the leader and for the first, middle and last driven vehicle only (the colour runs
    along): ``n`` vehicles, ``first`` the first driven position, ``perturbed`` the braking one's (or None)."""
    if is_leader:
        return "leader (scripted)"
    if position in (first, (first + n - 1) // 2, n - 1):
        return f"vehicle {position}" + (" (perturbed)" if position == perturbed else "")
    return None
