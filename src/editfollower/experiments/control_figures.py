"""The figures of the controllability experiment, from what :mod:`~editfollower.experiments.control_analysis`
measured; each is written as PNG and SVG (:mod:`editfollower.experiments.plots`).

- ``time_gap_density``: pooled time gaps of every horizon sample that has one (follower faster than
  :data:`~editfollower.core.definitions.MIN_SPEED_FOR_TIME_GAP`) of every event, at the smallest factor, the factor
  closest to 1 and the largest (:func:`~editfollower.experiments.control_analysis.density_factors`); the
  recorded followers dashed for reference. One panel per model.
- ``requested_vs_behaved``: requested against behaved psi of every event at every factor, one panel per model.
- ``spearman_histogram``: the per-event Spearman of factor and behaved psi, one panel per model.
- ``case_<slug>``: speed and gap of the two rule-picked events at every factor, one figure per model.
- ``sine_<slug>``: followers of the sine-wave lead at every factor, one figure per model.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from editfollower.core.definitions import MIN_SPEED_FOR_TIME_GAP
from editfollower.core.discourtesy import UNITS
from editfollower.core.types import Feature
from editfollower.evaluation.metrics import time_gaps
from editfollower.experiments import plots
from editfollower.experiments.control_analysis import (
    CASE_RULE,
    ModelControllability,
    density_factors,
    recorded_time_gaps,
)
from editfollower.experiments.control_summary import factor_text


def _psi_axis(metric: str) -> str:
    return f"{metric}-based psi [{UNITS[metric]}]"


def _unit_suffix(metric: str) -> str:
    """`` 1/s`` for a metric with a unit, empty for a dimensionless one."""
    return "" if UNITS[metric] == "-" else f" {UNITS[metric]}"


def draw_figures(
    models: Sequence[ModelControllability],
    figures: Path,
    *,
    factors: Sequence[float],
    split: str,
    on_figure: Callable[[int], object] | None = None,
) -> dict[str, tuple[Path, Path]]:
    """Draw every figure (see the module docstring) into ``figures``; returns name -> (png, svg).

    ``on_figure(1)`` is called after each of the ``3 + 2 * len(models)`` figures.
    """
    written: dict[str, tuple[Path, Path]] = {}

    def keep(name: str, paths: tuple[Path, Path]) -> None:
        written[name] = paths
        if on_figure is not None:
            on_figure(1)

    f_text = factor_text(factors)
    w = models[0].windows
    history_s, horizon_s = w.history.shape[1] * w.dt, w.leader_speed.shape[1] * w.dt
    protocol = (
        f"Each {split}-split event: {history_s:g} s of recorded history, then a {horizon_s:g} s horizon generated in "
        f"closed loop with the event's factor-1 discourtesy psi (each model's own psi metric and training anchor) "
        f"multiplied by a factor ({f_text})."
    )
    keep("time_gap_density", _density_figure(models, figures / "time_gap_density", factors, protocol))
    keep(
        "requested_vs_behaved",
        plots.plot_requested_vs_behaved(
            [
                plots.ScatterPanel(
                    m.label,
                    m.sweep.requested,
                    m.sweep.behaved,
                    m.sweep.factors,
                    _psi_axis(m.metric),
                    float(m.summary["requested_behaved_correlation"]),
                )
                for m in models
            ],
            figures / "requested_vs_behaved",
            title="Requested vs behaved discourtesy psi, every event at every factor",
            caption=protocol + " Requested = the psi the model was trained to take as factor 1 (the calibrated "
            "psi of the event's history; the recorded psi for the paper's recipe) x factor; behaved = the same psi "
            "metric measured on the generated horizon. Dashed: identity; r: Pearson correlation over all points of "
            "the panel.",
        ),
    )
    keep(
        "spearman_histogram",
        plots.plot_spearman_histogram(
            [plots.HistogramPanel(m.label, m.sweep.spearman) for m in models],
            figures / "spearman_histogram",
            title="Does each event follow the knob? Per-event rank correlation of psi factor and behaved psi",
            caption=protocol + " For each event, Spearman rho over the factors between factor and behaved psi: +1 = "
            "behaved psi rises with every step of the request; below 0 = it moves the wrong way; flat = behaved psi "
            "identical at every factor (no rho).",
        ),
    )
    for m in models:
        keep(f"case_{m.slug}", plot_case(m, figures / f"case_{m.slug}", protocol))
        keep(f"sine_{m.slug}", plot_sine(m, figures / f"sine_{m.slug}"))
    return written


def _density_figure(
    models: Sequence[ModelControllability], stem: Path, factors: Sequence[float], protocol: str
) -> tuple[Path, Path]:
    """The time-gap densities of every model at the factors :func:`density_factors` picks, beside the recorded
    followers' (``protocol``: the caption's first sentence); returns (png, svg)."""
    picks = density_factors(factors)
    colors = plots.factor_colors([factors[i] for i in picks])
    density = []
    for m in models:
        gaps = {k: time_gaps(m.sweep.rollouts[k], m.windows) for k in picks}
        mean = {k: f"{g.mean():.2f} s" if g.size else "none moving" for k, g in gaps.items()}
        curves = tuple((f"psi x {factors[k]:g} (mean {mean[k]})", gaps[k]) for k in picks)
        recorded = recorded_time_gaps(m.windows)
        reference = (f"recorded followers (mean {recorded.mean():.2f} s)", recorded) if recorded.size else None
        density.append(plots.DensityPanel(m.label, curves, tuple(colors), reference))
    return plots.plot_densities(
        density,
        stem,
        title="Time-gap distribution when the requested discourtesy psi is scaled to "
        + ", ".join(f"{100 * factors[i]:g} %" for i in picks),
        caption=protocol + " Time gap = gap / follower speed, every horizon sample with speed > "
        f"{MIN_SPEED_FOR_TIME_GAP:g} m/s, pooled over "
        "events; Gaussian kernel density (Scott's bandwidth). A working knob shifts the curves apart (for the "
        "headway metric, more psi = shorter time gaps).",
    )


def _level_labels(factors: np.ndarray, requested: np.ndarray, behaved_psi: np.ndarray) -> tuple[str, ...]:
    return tuple(
        f"psi x {f:g}: asked {r:.3g}, behaved {b:.3g}" for f, r, b in zip(factors, requested, behaved_psi, strict=True)
    )


def plot_case(model: ModelControllability, stem: Path, protocol: str = "") -> tuple[Path, Path]:
    """Speed and gap of the two rule-picked events (:func:`pick_case_events`) at every factor."""
    w, s = model.windows, model.sweep
    h = w.history.shape[1]
    panels = []
    for case in model.case_events:
        i = case.index
        valid = int(w.mask[i].sum())
        t = np.arange(1, valid + 1) * w.dt
        history = w.history[i].double().numpy()
        panels.append(
            plots.TrajectoryPanel(
                title=f"({case.rule}, leader speed std {case.leader_speed_std:.2f} m/s)\n{case.event_id}",
                t=t,
                leader_speed=w.leader_speed[i, :valid].double().numpy(),
                speeds=np.stack([r.speed[i, :valid].double().numpy() for r in s.rollouts]),
                gaps=np.stack([r.gap[i, :valid].double().numpy() for r in s.rollouts]),
                labels=_level_labels(s.factors, s.requested[i], s.behaved[i]),
                factors=tuple(float(f) for f in s.factors),
                t_history=(np.arange(h) - (h - 1)) * w.dt,
                history_speed=history[:, Feature.V_FOLLOWER],
                history_gap=history[:, Feature.GAP],
                history_leader=history[:, Feature.V_LEADER],
                recorded_speed=w.speed[i, :valid].double().numpy(),
                recorded_gap=w.gap[i, :valid].double().numpy(),
            )
        )
    return plots.plot_trajectories(
        panels,
        stem,
        title=f"{model.label}: two real {model.split}-split events driven at psi = recorded "
        f"{model.metric}-based psi x {factor_text(s.factors)}",
        caption=protocol + " " + CASE_RULE + " Solid grey: the recorded history the model reads; dashed grey: "
        "what the recorded follower did; dotted: leader. 'asked' / 'behaved': requested and measured psi.",
    )


def plot_sine(model: ModelControllability, stem: Path) -> tuple[Path, Path]:
    """Speed and gap of followers of the sine-wave lead at psi = factor x the training median."""
    sine, lead = model.sine, model.sine.lead
    w, r = sine.windows, sine.rollout
    h = w.history.shape[1]
    history = w.history[0].double().numpy()
    train_horizon = float(model.windows.leader_speed.shape[1] * model.windows.dt)
    panel = plots.TrajectoryPanel(
        title=f"leader {lead.mean_speed:g} +- {lead.amplitude:g} m/s, period {lead.period_s:g} s",
        t=np.arange(1, w.leader_speed.shape[1] + 1) * w.dt,
        leader_speed=w.leader_speed[0].double().numpy(),
        speeds=r.speed.double().numpy(),
        gaps=r.gap.double().numpy(),
        labels=_level_labels(sine.factors, sine.requested, sine.behaved),
        factors=tuple(float(f) for f in sine.factors),
        t_history=(np.arange(h) - (h - 1)) * w.dt,
        history_speed=history[:, Feature.V_FOLLOWER],
        history_gap=history[:, Feature.GAP],
        history_leader=history[:, Feature.V_LEADER],
        markers=((train_horizon, f"end of the {train_horizon:g} s training horizon"),),
        history_label="steady history (model input)",
    )
    return plots.plot_trajectories(
        [panel],
        stem,
        title=f"{model.label}: followers of a sine-wave leader at psi = factor x training median "
        f"({model.psi_median:.3g}{_unit_suffix(model.metric)})",
        caption=f"Synthetic lead: {h * w.dt:g} s steady history (both at {lead.mean_speed:g} m/s, gap "
        f"{history[-1, Feature.GAP]:.1f} m, the IDM equilibrium), then leader speed {lead.mean_speed:g} + "
        f"{lead.amplitude:g} sin(2 pi t / {lead.period_s:g} s) for {lead.duration_s:g} s; the model drives in closed "
        f"loop asking for {model.metric}-based psi = factor x {model.psi_median:.3g} (its training median). "
        "'asked' / 'behaved': requested and measured psi over the generated horizon.",
    )
