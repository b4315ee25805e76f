"""Dataset summary: counts by source, duration and speed histograms, psi distributions, label informativeness.

Used by ``editfollower info`` and the main pipeline; returns tables (pandas) and writes one PNG figure.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from editfollower.core.discourtesy import METRICS, NOISE_REFERENCE, UNITS
from editfollower.core.files import atomic_write
from editfollower.core.stats import spearman
from editfollower.core.types import Event
from editfollower.data.labels import label_events
from editfollower.data.split import SPLITS, assign_splits
from editfollower.data.windows import HISTORY_S, HORIZON_S, HZ

PERCENTILES = (5, 25, 50, 75, 95)


@dataclass(frozen=True)
class Summary:
    """Tables describing an event set.

    Attributes:
        by_source: events, groups, recordings, hours and median duration per (source, leader type).
        splits: events and groups per split (seeded, grouped).
        psi: percentiles of psi per metric (raw units) and split-half reliability of the label.
        labels: psi per event and metric.
        durations: (N,) event durations [s].
        speeds: (S,) every follower speed sample [m/s].
    """

    by_source: pd.DataFrame
    splits: pd.DataFrame
    psi: pd.DataFrame
    labels: pd.DataFrame
    durations: np.ndarray
    speeds: np.ndarray


def split_half_reliability(events: Sequence[Event], metric: str, hz: float = HZ) -> float:
    """Spearman correlation across events of psi on the first and on the second half of the horizon.

    A label that describes the driver rather than noise ranks events the same way on both halves; pure noise
    gives about 0.
    """
    half = HORIZON_S / 2
    first = label_events(events, [metric], hz=hz, history_s=HISTORY_S, horizon_s=half)[f"psi_{metric}"]
    second = label_events(events, [metric], hz=hz, history_s=HISTORY_S + half, horizon_s=half)[f"psi_{metric}"]
    return spearman(first.to_numpy(), second.to_numpy())


def summarize(events: Sequence[Event], seed: int = 0, hz: float = HZ) -> Summary:
    """Every table of the summary of ``events``; splits use ``seed``."""
    frame = pd.DataFrame(
        {
            "source": [e.source for e in events],
            "leader_type": [e.leader_type or "-" for e in events],
            "recording": [f"{e.source}/{e.recording}" for e in events],
            "group": ["/".join(e.group) for e in events],
            "duration_s": [e.duration for e in events],
            "split": assign_splits(events, seed),
        }
    )
    by_source = frame.groupby(["source", "leader_type"]).agg(
        events=("group", "size"),
        groups=("group", "nunique"),
        recordings=("recording", "nunique"),
        hours=("duration_s", lambda d: d.sum() / 3600),
        median_duration_s=("duration_s", "median"),
    )
    by_source.loc[("all", ""), :] = [
        len(frame),
        frame["group"].nunique(),
        frame["recording"].nunique(),
        frame["duration_s"].sum() / 3600,
        frame["duration_s"].median(),
    ]
    splits = frame.groupby("split").agg(events=("group", "size"), groups=("group", "nunique")).reindex(SPLITS)
    splits = splits.fillna(0).astype(int)
    splits["share_of_events"] = splits["events"] / max(len(frame), 1)

    labels = label_events(events, METRICS, hz=hz)
    rows = []
    for metric in METRICS:
        values = labels[f"psi_{metric}"].to_numpy()
        row = {"metric": metric, "unit": UNITS[metric], "n": int(np.isfinite(values).sum())}
        row.update({f"p{p}": float(np.nanpercentile(values, p)) for p in PERCENTILES})
        row["split_half_spearman"] = split_half_reliability(events, metric, hz)
        row["noise_value"] = NOISE_REFERENCE if metric in ("acceleration", "jerk") else float("nan")
        rows.append(row)
    psi = pd.DataFrame(rows).set_index("metric")
    return Summary(
        by_source=by_source,
        splits=splits,
        psi=psi,
        labels=labels,
        durations=frame["duration_s"].to_numpy(),
        speeds=np.concatenate([e.v_follower for e in events]) if events else np.zeros(0),
    )


def format_summary(summary: Summary, title: str = "") -> str:
    """The summary as plain text tables, for the terminal."""
    with pd.option_context("display.width", 160, "display.max_columns", 20, "display.float_format", "{:.4g}".format):
        parts = [title] if title else []
        parts += ["Events by source", summary.by_source.to_string()]
        parts += ["", "Split (seeded, grouped by recording and follower)", summary.splits.to_string()]
        parts += ["", "Duration [s]", _text_histogram(summary.durations, "s")]
        parts += ["", "Follower speed [m/s], all samples", _text_histogram(summary.speeds, "m/s")]
        parts += [
            "",
            f"Discourtesy psi over each event's first {HORIZON_S:g} s horizon (raw units; split_half_spearman: "
            "rank agreement of psi on the two halves of the horizon, ~0 for a label that is noise; noise_value: "
            "what Gaussian noise gives)",
            summary.psi.to_string(),
        ]
    return "\n".join(parts)


def _text_histogram(values: np.ndarray, unit: str, bins: int = 8, width: int = 40) -> str:
    if len(values) == 0:
        return "  (none)"
    counts, edges = np.histogram(values, bins=bins)
    top = max(counts.max(), 1)
    lines = []
    for count, lo, hi in zip(counts, edges[:-1], edges[1:], strict=True):
        bar = "#" * round(width * count / top)
        lines.append(f"  {lo:8.1f} - {hi:8.1f} {unit:>3} | {bar} {count}")
    return "\n".join(lines)


def plot_summary(summary: Summary, path: str | Path, title: str = "") -> Path:
    """Write the summary figure (durations, speeds, psi histograms per metric) to ``path`` (PNG or SVG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(13, 7.5), constrained_layout=True)
    ax = axes[0, 0]
    ax.hist(summary.durations, bins=20, color="tab:gray", edgecolor="white")
    ax.set(xlabel="event duration [s]", ylabel="events", title="Event durations")
    ax = axes[0, 1]
    ax.hist(summary.speeds, bins=40, color="tab:blue", edgecolor="white")
    ax.set(xlabel="follower speed [m/s]", ylabel="samples", title="Follower speed, all samples")
    colors = {"speed": "tab:green", "acceleration": "tab:orange", "jerk": "tab:red", "headway": "tab:purple"}
    for ax, metric in zip([axes[0, 2], axes[1, 0], axes[1, 1], axes[1, 2]], METRICS, strict=True):
        values = summary.labels[f"psi_{metric}"].dropna().to_numpy()
        ax.hist(values, bins=20, color=colors[metric], edgecolor="white", label="events")
        if metric in ("acceleration", "jerk"):
            ax.axvline(NOISE_REFERENCE, color="black", ls="--", label=f"Gaussian noise ({NOISE_REFERENCE:.3f})")
        reliability = summary.psi.loc[metric, "split_half_spearman"]
        unit = UNITS[metric]
        ax.set(
            xlabel=f"{metric}-based psi [{unit}]",
            ylabel="events",
            title=f"{metric.capitalize()}-based psi (split-half \u03c1 = {reliability:.2f})",
        )
        ax.legend(fontsize=8)
    fig.suptitle(title or f"Car-following events: {len(summary.durations)} events")
    path = Path(path)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format=path.suffix.lstrip(".") or "png"), path.suffix)
    plt.close(fig)
    return path
