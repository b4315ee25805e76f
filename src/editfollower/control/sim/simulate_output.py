"""What ``editfollower simulate`` writes: the trajectories (Parquet), the figures (PNG) and a summary (JSON).

:func:`simulate_command` (the verb) loads a checkpoint, runs :func:`~editfollower.control.sim.simulate.simulate` and
writes every output into one directory; :func:`write_trajectories`, :func:`summarize` and the ``plot_*``
functions each write or describe one :class:`~editfollower.control.sim.simulate.SimResult`. Every file is written
atomically (:func:`~editfollower.core.files.atomic_write`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from editfollower.control.follower import Follower
from editfollower.control.safety import SafetyConfig
from editfollower.control.sim.profiles import LeadProfile, parse_lead
from editfollower.control.sim.simulate import WARMUP_S, SimResult, check_fleet, simulate, string_stability
from editfollower.core.discourtesy import UNITS
from editfollower.core.errors import EditFollowerError
from editfollower.core.files import atomic_write, check_output
from editfollower.core.types import Event
from editfollower.models.checkpoint import load_checkpoint

#: The ``schema`` and ``version`` of the trajectories file's ``editfollower`` metadata.
PARQUET_SCHEMA = "editfollower.simulation"
PARQUET_VERSION = 1


# -- figures ------------------------------------------------------------------------------------------------


def _psi_text(result: SimResult, vehicle: int) -> str:
    """``ψ ×1.5 (ψ_headway = 0.75 1/s)``, or the model name for a baseline."""
    factor, psi = result.psi_factor[vehicle], result.psi[vehicle]
    if math.isnan(factor) or result.metric is None:
        return result.model
    unit = UNITS.get(result.metric, "-")
    return f"ψ ×{factor:g} (ψ_{result.metric} = {psi:.3g}{'' if unit == '-' else ' ' + unit})"


def _label(result: SimResult, vehicle: int) -> str:
    """Legend text of one vehicle: its psi factor and psi (or the model name for a baseline)."""
    text = _psi_text(result, vehicle)
    if result.platoon_size > 1:
        text += f", vehicle {result.position[vehicle] + 1}"
    return text + (" — collided" if result.collided[vehicle, -1] else "")


def plot_trajectories(result: SimResult, path: str | Path, vehicles: Sequence[int] | None = None) -> Path:
    """Speed, gap, time gap and acceleration against time, one line per vehicle (PNG, written atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    chosen = list(range(result.n_vehicles)) if vehicles is None else list(vehicles)
    t = result.time_s
    colors = plt.cm.viridis(np.linspace(0.0, 0.9, max(len(chosen), 1)))
    fig, axes = plt.subplots(4, 1, figsize=(13, 11), sharex=True)
    if result.platoon_size == 1:
        axes[0].plot(t, result.profile.speed, color="black", linestyle="--", linewidth=1.5, label="lead vehicle")
    time_gaps = result.time_gap
    for color, i in zip(colors, chosen, strict=False):
        label = _label(result, i)
        axes[0].plot(t, result.speed[i], color=color, label=label)
        axes[1].plot(t, result.gap[i], color=color)
        axes[2].plot(t, time_gaps[i], color=color)
        axes[3].plot(t, result.acceleration[i], color=color)
        hit = np.flatnonzero(result.collided[i])
        if hit.size and np.isfinite(result.gap[i, hit[0]]):
            axes[1].plot(t[hit[0]], result.gap[i, hit[0]], "x", color="red", markersize=10)
    axes[1].axhline(0.0, color="red", linewidth=0.8)
    finite = time_gaps[chosen][np.isfinite(time_gaps[chosen])]
    if finite.size:
        axes[2].set_ylim(0.0, min(float(np.percentile(finite, 99)) * 1.15 + 0.1, 10.0))
    if result.safety is not None:
        axes[3].axhline(-result.safety.max_braking, color="gray", linestyle=":", label="filter limits")
        axes[3].axhline(result.safety.max_acceleration, color="gray", linestyle=":")
        axes[3].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0.0)
    for ax, ylabel in zip(axes, ("speed [m/s]", "gap [m]", "time gap [s]", "acceleration [m/s²]"), strict=True):
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    axes[0].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0.0)
    fig.suptitle(_title(result), fontsize=12)
    fig.tight_layout()
    return _save(fig, path)


def _title(result: SimResult) -> str:
    filter_text = "safety filter on" if result.safety is not None else "safety filter OFF"
    layout = f"platoons of {result.platoon_size}" if result.platoon_size > 1 else "followers"
    crashes = int(result.collisions.sum())
    early = int(result.collided[:, 0].sum())
    warmup = f" ({early} during the warm-up)" if early else ""
    return f"{result.model} {layout} behind: {result.profile.name}\n{filter_text}; collisions: {crashes}{warmup}"


def plot_string_stability(result: SimResult, path: str | Path, measure: str = "std") -> Path:
    """Amplification of speed oscillation against platoon position, one line per psi factor (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ratios = string_stability(result, measure)
    g, p = ratios.shape
    colors = plt.cm.viridis(np.linspace(0.0, 0.9, g))
    fig, ax = plt.subplots(figsize=(8, 5))
    positions = np.arange(1, p + 1)
    for i in range(g):
        vehicle = i * p
        label = _psi_text(result, vehicle)
        ax.plot(positions, ratios[i], marker="o", color=colors[i], label=label)
    ax.axhline(1.0, color="black", linestyle="--", linewidth=1, label="no amplification")
    what = "std of speed" if measure == "std" else "max |v - mean v|"
    ax.set_xlabel("position in platoon (1 = behind the lead vehicle)")
    ax.set_ylabel(f"amplification: {what} of vehicle i / vehicle i-1 [-]")
    ax.set_xticks(positions)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(
        f"String stability of {result.model} behind {result.profile.name}\n"
        "(above 1: oscillations grow; the run's first quarter left out)"
    )
    fig.tight_layout()
    return _save(fig, path)


def plot_platoon_speeds(result: SimResult, path: str | Path) -> Path:
    """Speed against time of every platoon vehicle, one panel per psi factor (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g, p = int(result.group.max()) + 1, result.platoon_size
    fig, axes = plt.subplots(g, 1, figsize=(12, 2.6 * g + 1), sharex=True, squeeze=False)
    colors = plt.cm.plasma(np.linspace(0.0, 0.85, p))
    t = result.time_s
    for i, ax in enumerate(axes[:, 0]):
        ax.plot(t, result.profile.speed, color="black", linestyle="--", linewidth=1.2, label="lead")
        for j in range(p):
            ax.plot(t, result.speed[i * p + j], color=colors[j], linewidth=1, label=f"vehicle {j + 1}")
        factor = result.psi_factor[i * p]
        ax.set_title(result.model if math.isnan(factor) else f"ψ ×{factor:g}", fontsize=10)
        ax.set_ylabel("speed [m/s]")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(f"{result.model} platoons of {p} behind: {result.profile.name}", fontsize=12)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig: Any, path: str | Path) -> Path:
    import matplotlib.pyplot as plt

    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"), suffix=".png")
    finally:
        plt.close(fig)


# -- outputs ------------------------------------------------------------------------------------------------


def write_trajectories(result: SimResult, path: str | Path, extra: dict[str, Any] | None = None) -> Path:
    """The trajectories as Parquet (one row per vehicle x time), with the run's settings in the file metadata."""
    meta = {
        "schema": PARQUET_SCHEMA,
        "version": PARQUET_VERSION,
        "model": result.model,
        "profile": result.profile.name,
        "dt": result.dt,
        "safety": None if result.safety is None else asdict(result.safety),
        **(extra or {}),
    }
    table = pa.Table.from_pandas(result.to_frame(), preserve_index=False)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), b"editfollower": json.dumps(meta)})
    return atomic_write(path, lambda tmp: pq.write_table(table, tmp), suffix=".parquet")


def summarize(result: SimResult) -> dict[str, Any]:
    """Per-vehicle figures of a run (JSON-friendly): collisions, gaps, time gaps (samples faster than
    :data:`~editfollower.core.definitions.MIN_SPEED_FOR_TIME_GAP`), accelerations, interventions."""
    time_gaps = result.time_gap
    vehicles = []
    for i in range(result.n_vehicles):
        tg = time_gaps[i][np.isfinite(time_gaps[i])]
        accel = result.acceleration[i][np.isfinite(result.acceleration[i])]
        vehicles.append(
            {
                "vehicle": i,
                "group": int(result.group[i]),
                "position": int(result.position[i]),
                "psi": _num(result.psi[i]),
                "psi_factor": _num(result.psi_factor[i]),
                "collided": bool(result.collided[i, -1]),
                "collided_in_warmup": bool(result.collided[i, 0]),
                "min_gap_m": _num(np.nanmin(result.gap[i])) if np.isfinite(result.gap[i]).any() else None,
                "mean_time_gap_s": _num(tg.mean()) if tg.size else None,
                "min_time_gap_s": _num(tg.min()) if tg.size else None,
                "min_acceleration_mps2": _num(accel.min()) if accel.size else None,
                "max_acceleration_mps2": _num(accel.max()) if accel.size else None,
                "interventions": {k: int(v[i]) for k, v in result.interventions.items()},
                "warmup_drift_m": _num(result.warmup_drift[i]),
            }
        )
    summary: dict[str, Any] = {
        "model": result.model,
        "profile": result.profile.name,
        "dt_s": result.dt,
        "steps": int(result.gap.shape[1]),
        "safety_filter": None if result.safety is None else asdict(result.safety),
        "vehicles_n": result.n_vehicles,
        "collisions": int(result.collisions.sum()),
        "vehicles": vehicles,
    }
    if result.platoon_size > 1:
        summary["string_stability_std"] = [[_num(x) for x in row] for row in string_stability(result, "std")]
        summary["string_stability_max_dev"] = [[_num(x) for x in row] for row in string_stability(result, "max_dev")]
    return summary


def _num(x: float) -> float | None:
    x = float(x)
    return None if math.isnan(x) else x


def format_summary(summary: dict[str, Any]) -> str:
    """A few lines for the terminal."""
    lines = [
        f"{summary['model']} behind {summary['profile']}: {summary['vehicles_n']} vehicles, "
        f"{summary['steps']} steps of {summary['dt_s']:g} s, collisions: {summary['collisions']}",
    ]
    for v in summary["vehicles"]:
        factor = "baseline" if v["psi_factor"] is None else f"psi x{v['psi_factor']:g}"
        tg = "n/a" if v["mean_time_gap_s"] is None else f"{v['mean_time_gap_s']:.2f} s"
        gap = "n/a" if v["min_gap_m"] is None else f"{v['min_gap_m']:.2f} m"
        acc = "n/a" if v["min_acceleration_mps2"] is None else f"{v['min_acceleration_mps2']:.2f} m/s^2"
        hits = sum(v["interventions"].values())
        lines.append(
            f"  vehicle {v['vehicle']} ({factor}, position {v['position'] + 1}): min gap {gap}, "
            f"mean time gap {tg}, min accel {acc}, filter steps {hits}{', COLLIDED' if v['collided'] else ''}"
        )
    if "string_stability_std" in summary:
        for i, row in enumerate(summary["string_stability_std"]):
            text = ", ".join("nan" if x is None else f"{x:.2f}" for x in row)
            lines.append(f"  string stability (std ratio), group {i}: {text}")
    return "\n".join(lines)


def simulate_command(
    checkpoint: str | Path,
    lead: str | LeadProfile,
    psi_factors: Sequence[float] | None,
    out: str | Path,
    *,
    platoon: int = 1,
    safety: bool | SafetyConfig = True,
    warmup_s: float = WARMUP_S,
    read_events: Callable[[str], Sequence[Event]] | None = None,
    progress: bool = True,
) -> dict[str, Path]:
    """Simulate a checkpoint behind a lead profile and write every output into ``out``.

    Args:
        checkpoint: model checkpoint (.pt).
        lead: a profile spec (see :func:`~editfollower.control.sim.profiles.parse_lead`, e.g. ``emergency_brake``,
            ``sine:amplitude=5``, ``event:events.parquet#ID``) or a
            :class:`~editfollower.control.sim.profiles.LeadProfile`.
        psi_factors: psi factors of the training median, one group each (None for a baseline model, or for
            an Edit_ model at its median).
        out: output directory.
        platoon: vehicles per group (1: independent followers; > 1: platoons plus string-stability figures).
        safety: True (default filter), False (off), or a :class:`~editfollower.control.safety.SafetyConfig`.
        warmup_s: warm-up behind a steady leader [s].
        read_events: how ``event:STORE`` reads a store (default: the Parquet event store); the CLI may pass one
            that also understands ``bundled``.
        progress: a progress bar on long runs (see :func:`~editfollower.control.sim.simulate.simulate`).

    Returns:
        name -> path: ``trajectories`` (.parquet), ``figure`` (.png), ``summary`` (.json), and for platoons
        ``string_stability`` and ``platoon_speed`` (.png).

    Raises:
        EditFollowerError: too many vehicles (:func:`~editfollower.control.sim.simulate.check_fleet`, before the
        checkpoint is read), an output folder that cannot be written (:func:`~editfollower.core.files.check_output`,
        as early), a bad checkpoint, lead spec or psi factor.
    """
    check_fleet(1 if psi_factors is None else len(psi_factors), platoon)
    out = check_output(out, "dir")  # before the checkpoint is read or anything simulated
    ck = load_checkpoint(checkpoint)
    config = SafetyConfig() if safety is True else None if safety is False else safety
    follower = Follower.load(ck, safety=config)
    if psi_factors is not None and not ck.config.conditioned:
        raise EditFollowerError(
            f"{ck.config.display_name} is a baseline without a discourtesy knob: simulate it without psi factors"
        )
    profile = lead if isinstance(lead, LeadProfile) else parse_lead(lead, follower.dt, read_events)
    result = simulate(
        follower, profile, factors=psi_factors, platoon_size=platoon, warmup_s=warmup_s, progress=progress
    )
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(result)
    summary["checkpoint"] = str(checkpoint)
    if ck.config.metric:
        summary["psi_metric"] = ck.config.metric
        summary["psi_unit"] = UNITS[ck.config.metric]
        summary["psi_median"] = follower.psi_median
    paths = {
        "trajectories": write_trajectories(result, out / "trajectories.parquet", {"checkpoint": str(checkpoint)}),
    }
    if result.platoon_size > 1:
        last = [i for i in range(result.n_vehicles) if result.position[i] == result.platoon_size - 1]
        paths["figure"] = plot_trajectories(result, out / "trajectories.png", vehicles=last)
        paths["string_stability"] = plot_string_stability(result, out / "string_stability.png")
        paths["platoon_speed"] = plot_platoon_speeds(result, out / "platoon_speed.png")
    else:
        paths["figure"] = plot_trajectories(result, out / "trajectories.png")
    text = json.dumps(summary, indent=2)
    paths["summary"] = atomic_write(out / "summary.json", lambda tmp: tmp.write_text(text), suffix=".json")
    return paths
