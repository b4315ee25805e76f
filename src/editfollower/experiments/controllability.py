"""Controllability of ``Edit_`` models: does the discourtesy knob psi move the driving, and in which direction?
(DESIGN.md, "Controllability"; the paper's figures "distribution changes when adjusting discourtesy levels" and
"correlation analysis", and its case studies.)

For every evaluation event of the chosen split (each event's first window: recorded history, then a horizon
generated in closed loop, windows as :func:`~editfollower.experiments.evaluate.evaluate_checkpoint` makes them
from the checkpoint's training config) the recorded psi is multiplied by each factor (default 0.5, 0.75, 1, 1.25,
1.5) and the model drives the horizon again (:func:`editfollower.metrics.sweep`). Measured per event and factor:
behaved psi (the model's own metric on the generated horizon), mean time gap, gap, speed and RMS jerk.

Outputs in ``out``:

- ``controllability.json``: per model the summary numbers, per-factor means, case events, the sine-wave results
  and per-event rows; the skipped checkpoints and the files written.
- ``controllability.csv``: one row per model x event x factor (``model, metric, event_id, factor,
  requested_psi, behaved_psi, time_gap_mean_s, gap_mean_m, speed_mean_mps, rms_jerk``).
- ``summary.csv`` / ``summary.md``: one row per model with :data:`SUMMARY_COLUMNS`.
- ``figures/``: ``time_gap_density``, ``requested_vs_behaved``, ``spearman_histogram`` (one panel per model) and
  ``case_<slug>``, ``sine_<slug>`` (one per model), each as PNG and SVG.

Choices where the issue left room:

- Case events (:func:`pick_case_events`), chosen by rule on each model's evaluation windows, never by hand:
  (a) the event whose leader speed varies most in its horizon (largest standard deviation of the leader speed
  over the valid horizon samples [m/s]) and (b) the event whose leader-speed standard deviation is closest to
  the median over all events (other than (a); the first on ties). The rule is written in each figure's caption.
- Sine-wave lead (:func:`sine_windows`, :class:`SineLead`): a steady 4 s history (leader and follower at the mean
  speed, 20 m/s by default, at the IDM equilibrium gap of :data:`~editfollower.physics.IDM_DEFAULTS`, 34.4 m at
  20 m/s), then a leader speed ``mean + amplitude sin(2 pi t / period)`` (3 m/s, 15 s) for 30 s, longer than the
  11 s training horizon (marked in the figure) so that two whole periods show; the followers ask for
  ``factor x`` the checkpoint's training median psi.
- Time-gap density: pooled time gaps ``gap / v`` of every horizon sample with ``v > 1 m/s`` of every event, at the
  smallest factor, the factor closest to 1 and the largest; the recorded followers dashed for reference.
- A directory argument means every ``**/model.pt`` below it (sorted; ``last.pt`` is ignored) whose model is an
  ``Edit_`` one; baselines found there are skipped with a note. A baseline given as a file is an error.
  Checkpoints that share a label (the same model and metric from two runs) get the run directory appended.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from tqdm.auto import tqdm

from editfollower import plots
from editfollower.checkpoint import Checkpoint, dataset_fingerprint, load_checkpoint
from editfollower.discourtesy import UNITS
from editfollower.errors import DataError, EditFollowerError
from editfollower.experiments.evaluate import EVAL_SPLITS, evaluation_windows, write_json
from editfollower.files import atomic_write
from editfollower.metrics import FACTORS, MIN_SPEED_FOR_TIME_GAP, Sweep, behaved, run, sweep, time_gaps
from editfollower.physics import IDM_DEFAULTS, Rollout
from editfollower.types import Event, Feature
from editfollower.windows import HISTORY_S, HZ, WindowBatch

CASE_RULE = (
    "Case events chosen by rule, not by hand: (a) the event whose leader speed varies most in its horizon "
    "(largest std of leader speed), (b) the event whose leader-speed std is closest to the median over events."
)

#: Per-model numbers of ``summary.csv`` / ``summary.md``, with their labels.
SUMMARY_COLUMNS: dict[str, str] = {
    "n_events": "events",
    "sweep_spearman": "mean per-event Spearman",
    "wrong_way_fraction": "wrong-way fraction",
    "flat_fraction": "flat fraction",
    "behaved_ratio": "behaved psi ratio max/min factor",
    "time_gap_at_min_factor_s": "time gap at min factor [s]",
    "time_gap_at_max_factor_s": "time gap at max factor [s]",
    "time_gap_change_s": "time-gap change min->max factor [s]",
    "time_gap_monotone": "time gap monotone",
    "requested_behaved_correlation": "requested/behaved Pearson r",
}

#: Columns of ``controllability.csv``.
CSV_COLUMNS = (
    "model",
    "metric",
    "event_id",
    "factor",
    "requested_psi",
    "behaved_psi",
    "time_gap_mean_s",
    "gap_mean_m",
    "speed_mean_mps",
    "rms_jerk",
)


@dataclass(frozen=True)
class SineLead:
    """The synthetic lead of the sine-wave case study.

    Attributes:
        mean_speed: [m/s]. amplitude: [m/s]. period_s: [s]. duration_s: generated horizon [s].
    """

    mean_speed: float = 20.0
    amplitude: float = 3.0
    period_s: float = 15.0
    duration_s: float = 30.0


@dataclass(frozen=True)
class CaseEvent:
    """An event picked for the case-study figure.

    Attributes:
        index: row in the evaluation windows. event_id: the event. rule: which rule picked it (``most varying
        leader`` or ``median leader``). leader_speed_std: its leader-speed std over the horizon [m/s].
    """

    index: int
    event_id: str
    rule: str
    leader_speed_std: float


@dataclass(frozen=True)
class SineResult:
    """Followers of the sine-wave lead, one per factor.

    Attributes:
        lead: the lead's settings. factors: (K,). requested, behaved: (K,) psi [raw]. time_gap_mean: (K,) [s].
        windows: the K identical sine windows. rollout: the K generated horizons.
    """

    lead: SineLead
    factors: np.ndarray
    requested: np.ndarray
    behaved: np.ndarray
    time_gap_mean: np.ndarray
    windows: WindowBatch = field(repr=False)
    rollout: Rollout = field(repr=False)


@dataclass(frozen=True)
class ModelControllability:
    """Everything measured for one ``Edit_`` checkpoint.

    Attributes:
        label: e.g. ``Edit_LSTM_IDM (speed)``. slug: file-name form of the label. checkpoint: its file.
        name, metric: architecture and psi metric. split, split_seed: evaluation split. event_ids: (N,) one per
        window row. same_data: the events are the checkpoint's training data (same fingerprint).
        summary: :data:`SUMMARY_COLUMNS` numbers. per_factor: per-factor means over events (lists of K).
        sweep: the sweep (rollouts included). windows: the N evaluation windows. case_events: the picked events.
        sine: the sine-wave case. psi_median: the training median psi [raw].
    """

    label: str
    slug: str
    checkpoint: Path
    name: str
    metric: str
    split: str
    split_seed: int
    event_ids: tuple[str, ...]
    same_data: bool
    summary: dict[str, float]
    per_factor: dict[str, list[float]]
    sweep: Sweep = field(repr=False)
    windows: WindowBatch = field(repr=False)
    case_events: tuple[CaseEvent, ...]
    sine: SineResult = field(repr=False)
    psi_median: float


@dataclass(frozen=True)
class ControllabilityResult:
    """What :func:`run_controllability` measured and wrote.

    Attributes:
        models: one entry per ``Edit_`` checkpoint, in argument order. skipped: (path, reason) of checkpoints
        left out (baselines found in a directory). notes: other remarks (data that is not the training data).
        factors: (K,). split: evaluation split. out: output directory. files: name -> written path.
    """

    models: tuple[ModelControllability, ...]
    skipped: tuple[tuple[Path, str], ...]
    notes: tuple[str, ...]
    factors: tuple[float, ...]
    split: str
    out: Path
    files: dict[str, Path]


# ----------------------------------------------------------------------------------------------------------------
# Finding checkpoints


def model_label(checkpoint: Checkpoint) -> str:
    """``Edit_LSTM_IDM (speed)``: the paper's model name and the psi metric it obeys."""
    return f"{checkpoint.config.display_name} ({checkpoint.config.metric})"


def slugify(text: str) -> str:
    """A file-name form of ``text``: lower case, runs of other characters as ``_`` (``edit_lstm_idm_speed``)."""
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_") or "model"


def find_checkpoints(paths: Sequence[str | Path]) -> tuple[list[Checkpoint], list[tuple[Path, str]]]:
    """Load the ``Edit_`` checkpoints named by ``paths`` (files, or directories searched for ``**/model.pt``).

    Returns:
        (checkpoints in argument order, directories' files sorted; (path, reason) of each skipped file: a
        baseline found in a directory, or a file already listed).

    Raises:
        DataError: a path that does not exist, a directory without ``model.pt``, a corrupt checkpoint (named).
        EditFollowerError: a baseline given as a file (it has no psi knob), or no ``Edit_`` model at all.
    """
    if isinstance(paths, str | Path):
        paths = [paths]
    found: list[Checkpoint] = []
    skipped: list[tuple[Path, str]] = []
    seen: set[Path] = set()
    for raw in paths:
        path = Path(raw)
        if path.is_dir():
            files = sorted(path.glob("**/model.pt"))
            if not files:
                raise DataError("no model.pt below this directory", path)
        elif path.is_file():
            files = [path]
        else:
            raise DataError("no such checkpoint file or directory", path)
        for file in files:
            if file.resolve() in seen:
                skipped.append((file, "listed twice"))
                continue
            seen.add(file.resolve())
            checkpoint = load_checkpoint(file)
            if checkpoint.config.conditioned:
                found.append(checkpoint)
            elif path.is_dir():
                skipped.append((file, f"{checkpoint.config.display_name} is a baseline (no psi knob)"))
            else:
                raise EditFollowerError(
                    f"{file}: {checkpoint.config.display_name} is a baseline without a psi knob; controllability "
                    "needs an Edit_ model"
                )
    if not found:
        raise EditFollowerError(
            "no Edit_ checkpoint among " + ", ".join(str(p) for p in paths) + " (baselines have no psi knob)"
        )
    return found, skipped


def unique_labels(checkpoints: Sequence[Checkpoint]) -> list[str]:
    """:func:`model_label` of each checkpoint; labels shared by several get their run directory appended
    (relative to the directory the sharing checkpoints have in common)."""
    labels = [model_label(c) for c in checkpoints]
    for label in set(labels):
        idx = [i for i, x in enumerate(labels) if x == label]
        if len(idx) < 2:
            continue
        parents = [checkpoints[i].path.resolve().parent for i in idx]
        common = Path(*_common_parts([p.parts for p in parents]))
        for i, parent in zip(idx, parents, strict=True):
            where = parent.relative_to(common).as_posix() if parent != common else checkpoints[i].path.name
            labels[i] = f"{label} [{where or i}]"
    return labels


def _common_parts(parts: list[tuple[str, ...]]) -> tuple[str, ...]:
    common: list[str] = []
    for items in zip(*parts, strict=False):
        if len(set(items)) != 1:
            break
        common.append(items[0])
    return tuple(common)


# ----------------------------------------------------------------------------------------------------------------
# Pure helpers


def check_factors(factors: Sequence[float]) -> tuple[float, ...]:
    """``factors`` as a tuple of floats; at least two distinct, every one positive and finite."""
    values = tuple(float(f) for f in factors)
    if len(set(values)) < 2 or not all(math.isfinite(f) and f > 0 for f in values):
        raise EditFollowerError(f"psi factors must be at least two distinct positive numbers, got {list(factors)}")
    return values


def leader_speed_std(leader_speed: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N,) population std of each row of ``leader_speed`` (N, F) [m/s] over ``mask`` (N, F); NaN for no sample."""
    v = np.asarray(leader_speed, np.float64)
    m = np.asarray(mask, bool)
    count = m.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(m, v, 0).sum(axis=1) / count
        var = np.where(m, (v - mean[:, None]) ** 2, 0).sum(axis=1) / count
    return np.where(count > 0, np.sqrt(var), np.nan)


def pick_case_events(leader_speed: np.ndarray, mask: np.ndarray) -> list[tuple[int, str, float]]:
    """The case-study rule: rows of ``leader_speed`` (N, F) [m/s] (valid where ``mask``) to show.

    (a) ``most varying leader``: the row with the largest leader-speed std over its valid samples; (b) ``median
    leader``: the row, other than (a), whose std is closest to the median std over all rows. Ties go to the first
    row. One row gives only (a); rows without a valid sample never count.

    Returns:
        [(row, rule, std [m/s]), ...], one or two entries.
    """
    std = leader_speed_std(leader_speed, mask)
    valid = np.isfinite(std)
    if not valid.any():
        raise DataError("no evaluation window has a valid horizon sample for the case studies")
    masked = np.where(valid, std, -np.inf)
    a = int(np.argmax(masked))  # argmax returns the first maximum
    picks = [(a, "most varying leader", float(std[a]))]
    distance = np.abs(std - np.nanmedian(std))
    distance[~valid] = np.inf
    distance[a] = np.inf
    if np.isfinite(distance).any():
        b = int(np.argmin(distance))
        picks.append((b, "median leader", float(std[b])))
    return picks


def idm_equilibrium_gap(speed: float, params: dict[str, float] = IDM_DEFAULTS) -> float:
    """Gap [m] at which an IDM follower at ``speed`` [m/s] behind a leader at the same speed does not accelerate:
    ``(s0 + v T) / sqrt(1 - (v / v0)^delta)`` (34.4 m at 20 m/s with :data:`IDM_DEFAULTS`)."""
    ratio = min(speed / params["v0"], 0.95) ** params["delta"]
    return (params["s0"] + speed * params["T"]) / math.sqrt(1.0 - ratio)


def sine_windows(
    n: int = 1,
    lead: SineLead = SineLead(),
    *,
    dt: float = 1.0 / HZ,
    history_s: float = HISTORY_S,
    gap_m: float | None = None,
    dtype: torch.dtype = torch.float32,
) -> WindowBatch:
    """``n`` identical windows of a leader whose speed follows a sine, ready for :func:`editfollower.metrics.run`.

    History (``history_s``): leader and follower steady at ``lead.mean_speed`` with ``gap_m`` between them
    (default :func:`idm_equilibrium_gap`), ``dv = 0``. Horizon (``lead.duration_s``): leader speed at
    ``t = dt, 2 dt, ...`` is ``mean + amplitude sin(2 pi t / period)`` [m/s]. There is no recorded follower: the
    ``speed`` and ``gap`` targets are NaN and ``psi`` is empty; every horizon sample is valid.

    Returns:
        A WindowBatch with history (n, H, 4), leader_speed (n, F), mask all True.
    """
    history = round(history_s / dt)
    horizon = round(lead.duration_s / dt)
    gap = idm_equilibrium_gap(lead.mean_speed) if gap_m is None else float(gap_m)
    state = torch.tensor([gap, lead.mean_speed, lead.mean_speed, 0.0], dtype=dtype)  # Feature order
    t = torch.arange(1, horizon + 1, dtype=torch.float64) * dt
    leader = lead.mean_speed + lead.amplitude * torch.sin(2 * math.pi * t / lead.period_s)
    nan = torch.full((n, horizon), float("nan"), dtype=dtype)
    return WindowBatch(
        history=state.expand(n, history, 4).clone(),
        leader_speed=leader.to(dtype).expand(n, horizon).clone(),
        speed=nan.clone(),
        gap=nan.clone(),
        mask=torch.ones(n, horizon, dtype=torch.bool),
        psi={},
        event_index=torch.zeros(n, dtype=torch.long),
        start=torch.zeros(n, dtype=torch.long),
        dt=dt,
    )


def _recorded_time_gaps(windows: WindowBatch) -> np.ndarray:
    """Time gaps [s] of the recorded followers over valid horizon samples with speed > 1 m/s (flat)."""
    moving = windows.mask & (windows.speed > MIN_SPEED_FOR_TIME_GAP)
    return (windows.gap / windows.speed.clamp_min(MIN_SPEED_FOR_TIME_GAP))[moving].double().numpy()


def _mean_time_gap(rollout: Rollout, mask: torch.Tensor) -> np.ndarray:
    """(N,) mean time gap [s] of each rollout row over valid samples with speed > 1 m/s (NaN if none)."""
    w = (mask & (rollout.speed > MIN_SPEED_FOR_TIME_GAP)).double()
    tgap = rollout.gap.double() / rollout.speed.double().clamp_min(MIN_SPEED_FOR_TIME_GAP)
    return ((tgap * w).sum(1) / w.sum(1)).numpy()


def density_factors(factors: Sequence[float]) -> list[int]:
    """Indices of the factors the time-gap density shows: the smallest, the one closest to 1, the largest."""
    f = np.asarray(factors, np.float64)
    picks = [int(np.argmin(f)), int(np.argmin(np.abs(f - 1.0))), int(np.argmax(f))]
    return sorted(set(picks), key=lambda i: f[i])


# ----------------------------------------------------------------------------------------------------------------
# Measuring


def analyse_checkpoint(
    checkpoint: Checkpoint,
    events: Sequence[Event],
    *,
    label: str,
    factors: Sequence[float] = FACTORS,
    split: str = "test",
    lead: SineLead = SineLead(),
    events_fingerprint: str | None = None,
) -> ModelControllability:
    """Sweep, case events and sine-wave case of one ``Edit_`` checkpoint (see the module docstring)."""
    factors = check_factors(factors)
    tc = checkpoint.train_config
    mode, smooth = tc.get("courtesy_mode", "magnitude"), int(tc.get("smooth", 1))
    metric = checkpoint.config.metric
    chosen, windows = evaluation_windows(checkpoint, events, split)
    torch.manual_seed(0)  # nothing should draw at evaluation; a stray dropout cannot vary the numbers
    s = sweep(checkpoint.model, windows, windows.psi[metric], metric, factors=factors, mode=mode, smooth=smooth)
    event_ids = tuple(chosen[int(i)].event_id for i in windows.event_index)

    lo, hi = int(np.argmin(s.factors)), int(np.argmax(s.factors))
    per_factor_gap = np.nanmean(s.time_gap_mean, axis=0)
    summary: dict[str, float] = {
        "n_events": len(windows),
        **s.summary(),
        "time_gap_at_min_factor_s": float(per_factor_gap[lo]),
        "time_gap_at_max_factor_s": float(per_factor_gap[hi]),
    }
    ordered = {key: summary[key] for key in SUMMARY_COLUMNS}
    summary = ordered | {k: v for k, v in summary.items() if k not in ordered}
    means = lambda x: [float(v) for v in np.nanmean(x, axis=0)]  # noqa: E731
    per_factor = {
        "factor": [float(f) for f in s.factors],
        "requested_psi_mean": means(s.requested),
        "behaved_psi_mean": means(s.behaved),
        "time_gap_mean_s": means(s.time_gap_mean),
        "gap_mean_m": means(s.gap_mean),
        "speed_mean_mps": means(s.speed_mean),
        "rms_jerk": means(s.rms_jerk),
    }
    picks = pick_case_events(windows.leader_speed.numpy(), windows.mask.numpy())
    cases = tuple(CaseEvent(i, event_ids[i], rule, std) for i, rule, std in picks)

    median = float(checkpoint.normalization.psi_median[metric])
    sine = sine_windows(len(factors), lead, dt=windows.dt, history_s=windows.history.shape[1] * windows.dt)
    requested = torch.tensor(factors, dtype=sine.history.dtype) * median
    r = run(checkpoint.model, sine, requested)
    sine_result = SineResult(
        lead=lead,
        factors=np.asarray(factors),
        requested=requested.double().numpy(),
        behaved=behaved(r, sine, metric, mode, smooth).numpy(),
        time_gap_mean=_mean_time_gap(r, sine.mask),
        windows=sine,
        rollout=r,
    )
    same = events_fingerprint == checkpoint.fingerprint if events_fingerprint is not None else True
    return ModelControllability(
        label=label,
        slug=slugify(label),
        checkpoint=checkpoint.path,
        name=checkpoint.config.name,
        metric=metric,
        split=split,
        split_seed=int(tc.get("split_seed", 0)),
        event_ids=event_ids,
        same_data=same,
        summary=summary,
        per_factor=per_factor,
        sweep=s,
        windows=windows,
        case_events=cases,
        sine=sine_result,
        psi_median=median,
    )


def run_controllability(
    checkpoints: Sequence[str | Path] | str | Path,
    events: Sequence[Event],
    out: str | Path,
    *,
    factors: Sequence[float] = FACTORS,
    split: str = "test",
    lead: SineLead = SineLead(),
    progress: bool = True,
) -> ControllabilityResult:
    """Measure the knob of every ``Edit_`` checkpoint and write the JSON, CSVs, Markdown and figures to ``out``.

    Args:
        checkpoints: ``.pt`` files and/or directories (every ``**/model.pt`` below; baselines there skipped).
        events: every event of the data set; each checkpoint takes ``split`` with its own split seed.
        out: output directory (created); see the module docstring for its layout.
        factors: psi multipliers (at least two distinct positive numbers).
        split: ``test`` (default), ``val``, ``train`` or ``all``.
        lead: the sine-wave lead of the synthetic case study.
        progress: a tqdm bar over the models.

    Raises:
        DataError / EditFollowerError: a missing or corrupt checkpoint (named), a baseline given as a file, an
        unknown or empty split.
    """
    factors = check_factors(factors)
    if split not in EVAL_SPLITS:
        raise EditFollowerError(f"unknown split {split!r}; splits: {', '.join(EVAL_SPLITS)}")
    if not events:
        raise DataError("no events given")
    loaded, skipped = find_checkpoints(checkpoints)
    labels = unique_labels(loaded)
    fingerprint = dataset_fingerprint(events)
    models, notes = [], []
    for checkpoint, label in zip(tqdm(loaded, desc="controllability", disable=not progress), labels, strict=True):
        result = analyse_checkpoint(
            checkpoint, events, label=label, factors=factors, split=split, lead=lead, events_fingerprint=fingerprint
        )
        if not result.same_data:
            notes.append(
                f"{label}: these events are not its training data (other fingerprint); split taken with its seed"
            )
        models.append(result)
    out = Path(out)
    with tqdm(total=3 + 2 * len(models), desc="figures", disable=not progress) as bar:
        files = write_outputs(
            models, out, factors=factors, split=split, skipped=skipped, notes=notes, on_figure=bar.update
        )
    return ControllabilityResult(
        models=tuple(models),
        skipped=tuple(skipped),
        notes=tuple(notes),
        factors=factors,
        split=split,
        out=out,
        files=files,
    )


# ----------------------------------------------------------------------------------------------------------------
# Writing


def event_rows(model: ModelControllability) -> list[dict[str, Any]]:
    """One record per event x factor with :data:`CSV_COLUMNS`."""
    s = model.sweep
    rows = []
    for i, event_id in enumerate(model.event_ids):
        for k, factor in enumerate(s.factors):
            rows.append(
                {
                    "model": model.label,
                    "metric": model.metric,
                    "event_id": event_id,
                    "factor": float(factor),
                    "requested_psi": float(s.requested[i, k]),
                    "behaved_psi": float(s.behaved[i, k]),
                    "time_gap_mean_s": float(s.time_gap_mean[i, k]),
                    "gap_mean_m": float(s.gap_mean[i, k]),
                    "speed_mean_mps": float(s.speed_mean[i, k]),
                    "rms_jerk": float(s.rms_jerk[i, k]),
                }
            )
    return rows


def model_record(model: ModelControllability) -> dict[str, Any]:
    """The JSON-friendly record of one model in ``controllability.json``."""
    s = model.sweep
    return {
        "model": model.label,
        "slug": model.slug,
        "name": model.name,
        "metric": model.metric,
        "psi_unit": UNITS[model.metric],
        "checkpoint": str(model.checkpoint),
        "split": model.split,
        "split_seed": model.split_seed,
        "same_data": model.same_data,
        "psi_median": model.psi_median,
        "summary": model.summary,
        "per_factor": model.per_factor,
        "case_events": [
            {"event_id": c.event_id, "rule": c.rule, "leader_speed_std_mps": c.leader_speed_std}
            for c in model.case_events
        ],
        "sine": {
            "lead": vars(model.sine.lead),
            "factors": model.sine.factors.tolist(),
            "requested_psi": model.sine.requested.tolist(),
            "behaved_psi": model.sine.behaved.tolist(),
            "time_gap_mean_s": model.sine.time_gap_mean.tolist(),
        },
        "events": [
            {
                "event_id": event_id,
                "spearman": float(s.spearman[i]),
                "requested_psi": s.requested[i].tolist(),
                "behaved_psi": s.behaved[i].tolist(),
                "time_gap_mean_s": s.time_gap_mean[i].tolist(),
                "gap_mean_m": s.gap_mean[i].tolist(),
                "speed_mean_mps": s.speed_mean[i].tolist(),
                "rms_jerk": s.rms_jerk[i].tolist(),
            }
            for i, event_id in enumerate(model.event_ids)
        ],
    }


def summary_frame(models: Sequence[ModelControllability]) -> pd.DataFrame:
    """One row per model: ``model, metric, checkpoint`` and :data:`SUMMARY_COLUMNS`."""
    rows = []
    for m in models:
        numbers = {k: m.summary.get(k) for k in SUMMARY_COLUMNS}
        rows.append({"model": m.label, "metric": m.metric, **numbers, "checkpoint": str(m.checkpoint)})
    frame = pd.DataFrame(rows)
    frame["n_events"] = frame["n_events"].astype(int)
    return frame


def _cell(value: Any, key: str = "") -> str:
    if key == "time_gap_monotone":
        return "-" if value is None or value != value else ("yes" if value else "no")
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, float):
        return f"{value:.3g}"
    return str(value)


def summary_markdown(models: Sequence[ModelControllability], factors: Sequence[float], split: str) -> str:
    """``summary.md``: the per-model numbers as a Markdown table, with what they mean."""
    keys = list(SUMMARY_COLUMNS)
    lines = [
        f"# Controllability of the psi knob ({split} split)",
        "",
        f"Each event's recorded psi multiplied by {', '.join(f'{f:g}' for f in factors)}; the horizon generated in "
        "closed loop at each. Spearman: per event, rank correlation of factor and behaved psi (1: behaved psi rises "
        "with every step of the request), averaged over events; wrong way: share of events with a negative one; "
        "flat: behaved psi equal at all factors; ratio: mean behaved psi at the largest over the smallest factor "
        f"(a perfect knob gives {max(factors) / min(factors):.3g}); time gaps: mean over events.",
        "",
        "| model | " + " | ".join(SUMMARY_COLUMNS[k] for k in keys) + " |",
        "|---|" + "---:|" * len(keys),
    ]
    for m in models:
        lines.append(f"| {m.label} | " + " | ".join(_cell(m.summary.get(k), k) for k in keys) + " |")
    return "\n".join(lines) + "\n"


def write_outputs(
    models: Sequence[ModelControllability],
    out: Path,
    *,
    factors: Sequence[float],
    split: str,
    skipped: Sequence[tuple[Path, str]] = (),
    notes: Sequence[str] = (),
    on_figure: Callable[[int], object] | None = None,
) -> dict[str, Path]:
    """Write every output file of :func:`run_controllability` into ``out``; returns name -> path.

    ``on_figure(1)`` is called after each figure (a progress bar's ``update``).
    """
    out.mkdir(parents=True, exist_ok=True)
    figures = out / "figures"
    files: dict[str, Path] = {}
    rows = [row for m in models for row in event_rows(m)]
    frame = pd.DataFrame(rows, columns=list(CSV_COLUMNS))
    files["csv"] = atomic_write(out / "controllability.csv", lambda tmp: frame.to_csv(tmp, index=False), ".csv")
    summary = summary_frame(models)
    files["summary_csv"] = atomic_write(out / "summary.csv", lambda tmp: summary.to_csv(tmp, index=False), ".csv")
    text = summary_markdown(models, factors, split)
    files["summary_md"] = atomic_write(out / "summary.md", lambda tmp: tmp.write_text(text), ".md")

    for name, (png, svg) in draw_figures(models, figures, factors=factors, split=split, on_figure=on_figure).items():
        files[f"{name}_png"], files[f"{name}_svg"] = png, svg
    files["json"] = out / "controllability.json"
    write_json(
        files["json"],
        {
            "factors": list(factors),
            "split": split,
            "case_rule": CASE_RULE,
            "models": [model_record(m) for m in models],
            "skipped": [{"checkpoint": str(p), "reason": why} for p, why in skipped],
            "notes": list(notes),
            "files": {k: str(v) for k, v in files.items()},
        },
    )
    return files


# ----------------------------------------------------------------------------------------------------------------
# Figures


def _psi_axis(metric: str) -> str:
    return f"{metric}-based psi [{UNITS[metric]}]"


def _unit_suffix(metric: str) -> str:
    """`` 1/s`` for a metric with a unit, empty for a dimensionless one."""
    return "" if UNITS[metric] == "-" else f" {UNITS[metric]}"


def _factor_text(factors: Sequence[float]) -> str:
    return ", ".join(f"{f:g}" for f in factors)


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

    f_text = _factor_text(factors)
    w = models[0].windows
    history_s, horizon_s = w.history.shape[1] * w.dt, w.leader_speed.shape[1] * w.dt
    protocol = (
        f"Each {split}-split event: {history_s:g} s of recorded history, then a {horizon_s:g} s horizon generated in "
        f"closed loop with the event's recorded discourtesy psi (each model's own psi metric) multiplied by a factor "
        f"({f_text})."
    )
    picks = density_factors(factors)
    colors = plots.factor_colors([factors[i] for i in picks])
    density = []
    for m in models:
        gaps = {k: time_gaps(m.sweep.rollouts[k], m.windows) for k in picks}
        mean = {k: f"{g.mean():.2f} s" if g.size else "none moving" for k, g in gaps.items()}
        curves = tuple((f"psi x {factors[k]:g} (mean {mean[k]})", gaps[k]) for k in picks)
        recorded = _recorded_time_gaps(m.windows)
        reference = (f"recorded followers (mean {recorded.mean():.2f} s)", recorded) if recorded.size else None
        density.append(plots.DensityPanel(m.label, curves, tuple(colors), reference))
    keep(
        "time_gap_density",
        plots.plot_densities(
            density,
            figures / "time_gap_density",
            title="Time-gap distribution when the requested discourtesy psi is scaled to "
            + ", ".join(f"{100 * factors[i]:g} %" for i in picks),
            caption=protocol + " Time gap = gap / follower speed, every horizon sample with speed > 1 m/s, pooled over "
            "events; Gaussian kernel density (Scott's bandwidth). A working knob shifts the curves apart (for the "
            "headway metric, more psi = shorter time gaps).",
        ),
    )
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
            caption=protocol + " Requested = recorded psi x factor; behaved = the same psi metric measured on the "
            "generated horizon. Dashed: identity; r: Pearson correlation over all points of the panel.",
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
        f"{model.metric}-based psi x {_factor_text(s.factors)}",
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


# ----------------------------------------------------------------------------------------------------------------
# Terminal


def format_summary(result: ControllabilityResult) -> str:
    """A plain-text table of the per-model numbers, the notes and where the files are."""
    short = {
        "n_events": "events",
        "sweep_spearman": "Spearman",
        "wrong_way_fraction": "wrong way",
        "flat_fraction": "flat",
        "behaved_ratio": "ratio",
        "time_gap_at_min_factor_s": "tgap lo [s]",
        "time_gap_at_max_factor_s": "tgap hi [s]",
        "time_gap_change_s": "tgap chg [s]",
        "time_gap_monotone": "monotone",
        "requested_behaved_correlation": "Pearson r",
    }
    width = max([len(m.label) for m in result.models] + [5]) + 2
    f = result.factors
    lines = [
        f"Controllability ({result.split} split; psi x {_factor_text(f)}; ratio: behaved psi at {max(f):g}x / "
        f"{min(f):g}x, a perfect knob gives {max(f) / min(f):.3g}; tgap: mean time gap at the smallest / largest "
        "factor)",
        f"{'model':<{width}s}" + "".join(f"{short[k]:>13s}" for k in SUMMARY_COLUMNS),
    ]
    for m in result.models:
        lines.append(f"{m.label:<{width}s}" + "".join(f"{_cell(m.summary.get(k), k):>13s}" for k in SUMMARY_COLUMNS))
    for path, why in result.skipped:
        lines.append(f"skipped {path}: {why}")
    lines += [f"note: {n}" for n in result.notes]
    lines.append(
        f"written to {result.out}: controllability.json, controllability.csv, summary.csv, summary.md, figures/"
    )
    return "\n".join(lines)
