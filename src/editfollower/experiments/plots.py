"""Figure helpers (matplotlib, Agg backend) shared by the experiment reports.

Every function takes plain NumPy data in small frozen dataclasses, draws one figure and writes it as PNG and SVG
with :func:`save_figure`, atomically. Also a small Gaussian kernel density estimate (:func:`gaussian_kde`, Scott's
bandwidth), so that SciPy is not a dependency.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from editfollower.core.files import atomic_write

DPI = 110  # [dots per inch] of the PNGs
PANEL_COLUMNS = 3  # panels per row of a per-model grid
#: psi factors from calm (blue) through purple to discourteous (red); no pale middle that would vanish on white
FACTOR_COLORS = ("#2166ac", "#6a3d9a", "#c51b2b")
MIN_FIGURE_WIDTH = 7.0  # [in] so that a one-panel figure still holds its title and caption
KDE_GRID_POINTS = 256
KDE_CHUNK = 4096  # samples per chunk of the density sum (memory: chunk x grid points doubles)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, stem: str | Path, dpi: int = DPI) -> tuple[Path, Path]:
    """Write ``fig`` to ``stem.png`` (``dpi``) and ``stem.svg``, each atomically, and close it.

    The SVG carries no date, so the same figure gives the same file.
    """
    stem = Path(stem)
    paths = []
    for fmt in ("png", "svg"):
        path = stem.with_name(f"{stem.name}.{fmt}")
        metadata = {"Date": None} if fmt == "svg" else None

        def write(tmp: Path, fmt: str = fmt, metadata: dict | None = metadata) -> None:
            fig.savefig(tmp, dpi=dpi, format=fmt, metadata=metadata)

        paths.append(atomic_write(path, write, f".{fmt}"))
    _pyplot().close(fig)
    return paths[0], paths[1]


def scott_bandwidth(samples: np.ndarray) -> float:
    """Scott's rule for a 1-D Gaussian kernel: ``std(x, ddof=1) * n^(-1/5)`` (SciPy's default).

    Degenerate samples (fewer than two, or all equal) get ``1e-3 * max(1, |mean|)`` so that a density still draws.
    """
    x = np.asarray(samples, np.float64).ravel()
    x = x[np.isfinite(x)]
    spread = float(x.std(ddof=1)) if x.size > 1 else 0.0
    if spread > 0:
        return spread * x.size ** (-0.2)
    return 1e-3 * max(1.0, abs(float(x.mean())) if x.size else 1.0)


def gaussian_kde(samples: np.ndarray, grid: np.ndarray, bandwidth: float | None = None) -> np.ndarray:
    """Gaussian kernel density of ``samples`` (any shape, non-finite values dropped) at ``grid`` (G,): (G,).

    ``bandwidth`` is the kernel's standard deviation, in the samples' unit; None: :func:`scott_bandwidth`. The
    density integrates to 1 over the real line (its unit is one over the samples' unit). No samples: zeros.
    """
    x = np.asarray(samples, np.float64).ravel()
    x = x[np.isfinite(x)]
    grid = np.asarray(grid, np.float64)
    if x.size == 0:
        return np.zeros_like(grid)
    h = scott_bandwidth(x) if bandwidth is None else float(bandwidth)
    density = np.zeros_like(grid)
    for start in range(0, x.size, KDE_CHUNK):  # chunks bound the (samples x grid) temporary
        z = (grid[None, :] - x[start : start + KDE_CHUNK, None]) / h
        density += np.exp(-0.5 * z**2).sum(axis=0)
    return density / (x.size * h * math.sqrt(2 * math.pi))


def factor_colors(factors: Sequence[float]) -> list[Any]:
    """One colour per psi factor: blue for the calmest request, red for the most discourteous."""
    from matplotlib.colors import LinearSegmentedColormap

    cmap = LinearSegmentedColormap.from_list("psi_factor", FACTOR_COLORS)
    f = np.asarray(factors, np.float64)
    span = f.max() - f.min()
    u = (f - f.min()) / span if span > 0 else np.full_like(f, 0.5)
    return [cmap(float(v)) for v in u]


CAPTION_LINE_IN = 0.16  # [in] height of one line of 8-point caption text
LEGEND_ROW_IN = 0.55  # [in] height of a one-row legend with a title


def _wrap(text: str, width_in: float, chars_per_in: float) -> str:
    return "\n".join(textwrap.wrap(text, max(40, int(width_in * chars_per_in))))


def _figure(
    rows: int, cols: int, panel_w: float, panel_h: float, *, title: str, caption: str, legend_row: bool = False
) -> tuple[Any, np.ndarray, Any]:
    """A figure of ``rows x cols`` panels, a wrapped title, and a footer row for a legend and the caption.

    The footer is an invisible axes as wide as the grid whose height fits the wrapped caption, so that
    constrained layout never lets the caption or a figure-wide legend overlap the panels.

    Returns:
        (figure, axes (rows, cols), footer axes).
    """
    plt = _pyplot()
    width = max(panel_w * cols, MIN_FIGURE_WIDTH)
    caption_text = _wrap(caption, width, 15) if caption else ""  # about 15 characters of 8-point text per inch
    legend_in = LEGEND_ROW_IN if legend_row else 0.0
    footer_in = legend_in + CAPTION_LINE_IN * (caption_text.count("\n") + 1 if caption_text else 0) + 0.1
    fig = plt.figure(figsize=(width, panel_h * rows + footer_in + 0.6), layout="constrained")
    grid = fig.add_gridspec(rows + 1, cols, height_ratios=[panel_h] * rows + [footer_in])
    axes = np.empty((rows, cols), dtype=object)
    for r in range(rows):
        for c in range(cols):
            axes[r, c] = fig.add_subplot(grid[r, c])
    footer = fig.add_subplot(grid[rows, :])
    footer.axis("off")
    if caption_text:
        footer.text(
            0.0, 1.0 - legend_in / footer_in, caption_text, transform=footer.transAxes, ha="left", va="top",
            fontsize=8, color="0.25",
        )  # fmt: skip
    fig.suptitle(_wrap(title, width, 9), fontsize=12)  # about 9 characters of 12-point text per inch
    return fig, axes, footer


def _grid(n: int, panel_w: float, panel_h: float, *, title: str, caption: str, legend_row: bool = False):
    """:func:`_figure` with ``n`` panels in rows of :data:`PANEL_COLUMNS`, unused ones hidden: (fig, axes, footer)."""
    cols = min(max(n, 1), PANEL_COLUMNS)
    rows = math.ceil(max(n, 1) / cols)
    fig, axes, footer = _figure(rows, cols, panel_w, panel_h, title=title, caption=caption, legend_row=legend_row)
    flat = list(axes.ravel())
    for ax in flat[n:]:
        ax.set_visible(False)
    return fig, flat[:n], footer


@dataclass(frozen=True)
class DensityPanel:
    """Time-gap samples of one model at a few psi factors.

    Attributes:
        title: panel title (the model). curves: (legend label, samples [s]) per factor. colors: one per curve.
        reference: (label, samples [s]) of the recorded followers, drawn dashed grey; None to omit.
    """

    title: str
    curves: tuple[tuple[str, np.ndarray], ...]
    colors: tuple[Any, ...]
    reference: tuple[str, np.ndarray] | None = None


def plot_densities(
    panels: Sequence[DensityPanel], stem: str | Path, *, title: str, caption: str = "", xlabel: str = "time gap [s]"
) -> tuple[Path, Path]:
    """One kernel-density panel per model (Scott's bandwidth); x from 0 to the pooled 99th percentile."""
    fig, axes, _ = _grid(len(panels), 4.6, 3.4, title=title, caption=caption)
    for ax, panel in zip(axes, panels, strict=True):
        pooled = [s for _, s in panel.curves] + ([panel.reference[1]] if panel.reference else [])
        values = np.concatenate([np.asarray(s, np.float64).ravel() for s in pooled]) if pooled else np.zeros(0)
        values = values[np.isfinite(values)]
        hi = float(np.percentile(values, 99)) * 1.1 if values.size else 1.0
        grid = np.linspace(0.0, max(hi, 1e-3), KDE_GRID_POINTS)
        if panel.reference is not None:
            label, samples = panel.reference
            ax.plot(grid, gaussian_kde(samples, grid), color="0.45", ls="--", lw=1.3, label=label)
        for (label, samples), color in zip(panel.curves, panel.colors, strict=True):
            ax.plot(grid, gaussian_kde(samples, grid), color=color, lw=2.0, label=label)
        ax.set(xlabel=xlabel, ylabel="density [1/s]", title=panel.title, xlim=(0, grid[-1]))
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7.5)
    return save_figure(fig, stem)


@dataclass(frozen=True)
class ScatterPanel:
    """Requested vs behaved psi of one model over events and factors.

    Attributes:
        title: panel title (the model). requested, behaved: (N, K) raw psi. factors: (K,). axis_label: the psi's
        name with its unit, e.g. ``speed-based psi [-]``. correlation: Pearson of requested vs behaved (all points).
    """

    title: str
    requested: np.ndarray
    behaved: np.ndarray
    factors: np.ndarray
    axis_label: str
    correlation: float


def plot_requested_vs_behaved(
    panels: Sequence[ScatterPanel], stem: str | Path, *, title: str, caption: str = ""
) -> tuple[Path, Path]:
    """One scatter panel per model, points coloured by factor, the identity line and Pearson r in the title."""
    fig, axes, footer = _grid(len(panels), 4.4, 4.0, title=title, caption=caption, legend_row=True)
    for ax, panel in zip(axes, panels, strict=True):
        colors = factor_colors(panel.factors)
        both = np.concatenate([panel.requested.ravel(), panel.behaved.ravel()])
        both = both[np.isfinite(both)]
        lo, hi = (float(both.min()), float(both.max())) if both.size else (0.0, 1.0)
        pad = 0.05 * (hi - lo or 1.0)
        lo, hi = lo - pad, hi + pad
        ax.plot([lo, hi], [lo, hi], color="0.3", ls="--", lw=1, label="identity (behaved = requested)")
        for k, (factor, color) in enumerate(zip(panel.factors, colors, strict=True)):
            ax.scatter(
                panel.requested[:, k], panel.behaved[:, k], s=14, color=color, alpha=0.75, lw=0, label=f"{factor:g}x"
            )
        r = panel.correlation
        r_text = "n/a" if not math.isfinite(r) else f"{r:.3f}"
        ax.set(
            xlabel=f"requested {panel.axis_label}",
            ylabel=f"behaved {panel.axis_label}",
            title=f"{panel.title}\nPearson r = {r_text}",
            xlim=(lo, hi),
            ylim=(lo, hi),
        )
        ax.set_aspect("equal", adjustable="box")
        ax.grid(alpha=0.3)
    if axes:  # the factors' colours are the same in every panel: one legend beside the grid
        handles, labels = axes[0].get_legend_handles_labels()
        footer.legend(
            handles, labels, loc="upper center", ncol=len(labels), fontsize=8, title="psi factor (colour)",
            title_fontsize=8, frameon=False,
        )  # fmt: skip
    return save_figure(fig, stem)


@dataclass(frozen=True)
class HistogramPanel:
    """Per-event Spearman correlations of one model; NaN (a flat event, behaved psi constant) is counted apart.

    Attributes:
        title: panel title (the model). values: (N,) per-event Spearman of factor vs behaved psi.
    """

    title: str
    values: np.ndarray


def plot_spearman_histogram(
    panels: Sequence[HistogramPanel], stem: str | Path, *, title: str, caption: str = ""
) -> tuple[Path, Path]:
    """One histogram panel per model on [-1, 1], wrong-way events (rho < 0) in red, the mean as a line."""
    fig, axes, _ = _grid(len(panels), 4.4, 3.2, title=title, caption=caption)
    edges = np.linspace(-1.0, 1.0, 21)
    for ax, panel in zip(axes, panels, strict=True):
        v = np.asarray(panel.values, np.float64)
        finite = v[np.isfinite(v)]
        counts, _ = np.histogram(np.clip(finite, -1, 1), bins=edges)
        centers, width = 0.5 * (edges[:-1] + edges[1:]), np.diff(edges)
        wrong = centers < 0
        for part, color, label in ((wrong, "tab:red", "wrong way (<0)"), (~wrong, "tab:blue", "not wrong way (>=0)")):
            ax.bar(centers[part], counts[part], width[part], color=color, edgecolor="white", label=label)
        if finite.size:
            mean = float(finite.mean())
            ax.axvline(mean, color="black", ls="--", lw=1.2, label=f"mean {mean:.2f}")
        flat = int((~np.isfinite(v)).sum())
        share = float((finite < 0).mean()) if finite.size else float("nan")
        ax.set(
            xlabel="per-event Spearman rho (factor vs behaved psi) [-]",
            ylabel="events",
            title=f"{panel.title}\n{v.size} events, wrong way {share:.0%}, flat {flat}",
            xlim=(-1.05, 1.05),
            xticks=np.linspace(-1, 1, 5),
        )
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=7.5, loc="upper left")
    return save_figure(fig, stem)


@dataclass(frozen=True)
class TrajectoryPanel:
    """One scenario (a real event or a synthetic lead) driven at K psi levels; a column of speed and gap plots.

    Time 0 is the start of the generated horizon; the history (if any) has negative times.

    Attributes:
        title: column title. t: (T,) horizon times [s]. leader_speed: (T,) [m/s]. speeds, gaps: (K, T) generated
        follower speed [m/s] and gap [m]. labels: (K,) legend labels. factors: (K,) psi factors (for colours).
        t_history: (H,) history times [s] (<= 0), or empty. history_speed, history_gap, history_leader: (H,) the
        recorded history. recorded_speed, recorded_gap: (T,) the recorded follower in the horizon, or None.
        markers: (time [s], label) vertical lines, for example the end of the training horizon.
        history_label: legend label of the history. short_labels: (K,) legend labels of the gap plot (default:
        the part of ``labels`` before a colon).
    """

    title: str
    t: np.ndarray
    leader_speed: np.ndarray
    speeds: np.ndarray
    gaps: np.ndarray
    labels: tuple[str, ...]
    factors: tuple[float, ...]
    t_history: np.ndarray = field(default_factory=lambda: np.zeros(0))
    history_speed: np.ndarray = field(default_factory=lambda: np.zeros(0))
    history_gap: np.ndarray = field(default_factory=lambda: np.zeros(0))
    history_leader: np.ndarray = field(default_factory=lambda: np.zeros(0))
    recorded_speed: np.ndarray | None = None
    recorded_gap: np.ndarray | None = None
    markers: tuple[tuple[float, str], ...] = ()
    history_label: str = "recorded history (model input)"
    short_labels: tuple[str, ...] = ()


def plot_trajectories(
    panels: Sequence[TrajectoryPanel], stem: str | Path, *, title: str, caption: str = ""
) -> tuple[Path, Path]:
    """Speed (top row) and gap (bottom row) over time, one column per scenario, one line per psi factor."""
    n = len(panels)
    fig, axes, _ = _figure(2, n, max(6.2, 9.0 / n), 3.7, title=title, caption=caption)
    for j, panel in enumerate(panels):
        ax_v, ax_s = axes[0, j], axes[1, j]
        ax_v.sharex(ax_s)
        ax_v.tick_params(labelbottom=False)
        colors = factor_colors(panel.factors)
        has_history = panel.t_history.size > 0
        if has_history:
            ax_v.plot(panel.t_history, panel.history_leader, color="black", lw=1.2, ls=":", label="_leader history")
            ax_v.plot(panel.t_history, panel.history_speed, color="0.25", lw=1.8, label=panel.history_label)
            ax_s.plot(panel.t_history, panel.history_gap, color="0.25", lw=1.8, label=panel.history_label)
        ax_v.plot(panel.t, panel.leader_speed, color="black", lw=1.2, ls=":", label="leader")
        if panel.recorded_speed is not None:
            ax_v.plot(panel.t, panel.recorded_speed, color="0.55", lw=1.5, ls="--", label="recorded follower")
        if panel.recorded_gap is not None:
            ax_s.plot(panel.t, panel.recorded_gap, color="0.55", lw=1.5, ls="--", label="recorded follower")
        # each generated line starts from the last history sample, so history and horizon join up
        t0 = panel.t_history[-1:] if has_history else np.zeros(0)
        v0 = panel.history_speed[-1:] if has_history else np.zeros(0)
        s0 = panel.history_gap[-1:] if has_history else np.zeros(0)
        short = panel.short_labels or tuple(label.split(":")[0] for label in panel.labels)
        t = np.concatenate([t0, panel.t])
        for k, color in enumerate(colors):
            ax_v.plot(t, np.concatenate([v0, panel.speeds[k]]), color=color, lw=1.6, label=panel.labels[k])
            ax_s.plot(t, np.concatenate([s0, panel.gaps[k]]), color=color, lw=1.6, label=short[k])
        for ax in (ax_v, ax_s):
            if has_history:
                ax.axvline(0.0, color="0.6", lw=0.8)
            for time, text in panel.markers:
                ax.axvline(time, color="0.4", lw=1.0, ls="-.")
                ax.annotate(
                    text, (time, 1.0), xycoords=("data", "axes fraction"), xytext=(3, -3), textcoords="offset points",
                    ha="left", va="top", fontsize=7.5, color="0.3",
                )  # fmt: skip
            ax.grid(alpha=0.3)
        ax_v.set(ylabel="speed [m/s]", title=panel.title)
        ax_s.set(xlabel="time from the start of the generated horizon [s]", ylabel="gap [m]")
        ax_v.legend(fontsize=7, loc="best", ncol=1)
        ax_s.legend(fontsize=7, loc="best", ncol=1)
    return save_figure(fig, stem)
