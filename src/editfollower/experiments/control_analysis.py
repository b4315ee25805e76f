"""Measuring the psi knob of ``Edit_`` models: the computation of the controllability experiment
(:mod:`editfollower.experiments.controllability` writes its files, :mod:`~editfollower.experiments.control_figures`
draws its figures).

For every evaluation event of the chosen split (each event's first window: recorded history, then a horizon
generated in closed loop, windows as :func:`~editfollower.experiments.evaluate.evaluate_checkpoint` makes them
from the checkpoint's training config) the psi the model was trained to take as factor 1 (its training anchor,
:func:`~editfollower.data.windows.request_anchor`: the calibrated history psi, or the recorded psi for the paper's
recipe) is multiplied by each factor (default 0.5, 0.75, 1, 1.25, 1.5) and the model drives the horizon again
(:func:`editfollower.evaluation.metrics.sweep`). Measured per event and factor:
behaved psi (the model's own metric on the generated horizon), mean time gap, gap, speed and RMS jerk.

Choices where the issue left room:

- Case events (:func:`pick_case_events`), chosen by rule on each model's evaluation windows, never by hand:
  (a) the event whose leader speed varies most in its horizon (largest standard deviation of the leader speed
  over the valid horizon samples [m/s]) and (b) the event whose leader-speed standard deviation is closest to
  the median over all events (other than (a); the first on ties). The rule is written in each figure's caption.
- Sine-wave lead (:func:`sine_windows`, :class:`SineLead`): a steady 4 s history (leader and follower at the mean
  speed, 20 m/s by default, at the IDM equilibrium gap of :data:`~editfollower.core.physics.IDM_DEFAULTS`, 34.4 m at
  20 m/s), then a leader speed ``mean + amplitude sin(2 pi t / period)`` (3 m/s, 15 s) for 30 s, longer than the
  11 s training horizon (marked in the figure) so that two whole periods show; the followers ask for
  ``factor x`` the checkpoint's training median psi.
- Time gaps: :func:`editfollower.core.definitions.time_gap`, counting only samples faster than
  :data:`~editfollower.core.definitions.MIN_SPEED_FOR_TIME_GAP`.
- A directory argument means every ``**/model.pt`` below it (sorted; ``last.pt`` is ignored) whose model is an
  ``Edit_`` one; baselines found there are skipped with a note. A baseline given as a file is an error.
  Checkpoints that share a label (the same model and metric from two runs) get the run directory appended.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from editfollower.core.definitions import MIN_SPEED_FOR_TIME_GAP, time_gap
from editfollower.core.errors import DataError, EditFollowerError
from editfollower.core.physics import Rollout, idm_equilibrium_gap
from editfollower.core.types import Event
from editfollower.data.windows import HISTORY_S, HZ, WindowBatch, request_anchor
from editfollower.evaluation.metrics import FACTORS, Sweep, behaved, run, sweep
from editfollower.experiments.control_summary import SUMMARY_COLUMNS
from editfollower.experiments.evaluate import evaluation_windows
from editfollower.models.checkpoint import Checkpoint, load_checkpoint

CASE_RULE = (
    "Case events chosen by rule, not by hand: (a) the event whose leader speed varies most in its horizon "
    "(largest std of leader speed), (b) the event whose leader-speed std is closest to the median over events."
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
        summary: the numbers of ``SUMMARY_COLUMNS`` (control_summary). per_factor: per-factor means over events
        (lists of K; the RMS jerk pooled over them, :meth:`~editfollower.evaluation.metrics.Sweep.rms_jerk_per_factor`).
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


def sine_windows(
    n: int = 1,
    lead: SineLead = SineLead(),
    *,
    dt: float = 1.0 / HZ,
    history_s: float = HISTORY_S,
    gap_m: float | None = None,
    dtype: torch.dtype = torch.float32,
) -> WindowBatch:
    """``n`` identical windows of a leader whose speed follows a sine, ready for
    :func:`editfollower.evaluation.metrics.run`.

    History (``history_s``): leader and follower steady at ``lead.mean_speed`` with ``gap_m`` between them
    (default :func:`~editfollower.core.physics.idm_equilibrium_gap` with
    :data:`~editfollower.core.physics.IDM_DEFAULTS`),
    ``dv = 0``. Horizon (``lead.duration_s``): leader speed at ``t = dt, 2 dt, ...`` is ``mean + amplitude sin(2 pi
    t / period)`` [m/s]. There is no recorded follower: the ``speed`` and ``gap`` targets are NaN and ``psi`` is
    empty; every horizon sample is valid.

    Returns:
        A WindowBatch with history (n, H, 4), leader_speed (n, F), mask all True.
    """
    history = round(history_s / dt)
    horizon = round(lead.duration_s / dt)
    gap = float(idm_equilibrium_gap(lead.mean_speed)) if gap_m is None else float(gap_m)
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


def recorded_time_gaps(windows: WindowBatch) -> np.ndarray:
    """Time gaps [s] of the recorded followers over the valid horizon samples that have one (flat, numpy)."""
    moving = windows.mask & (windows.speed > MIN_SPEED_FOR_TIME_GAP)
    return time_gap(windows.gap, windows.speed)[moving].double().numpy()


def mean_time_gap(rollout: Rollout, mask: torch.Tensor) -> np.ndarray:
    """(N,) mean time gap [s] of each rollout row over the valid samples (``mask`` (N, F)) that have one (NaN if
    none)."""
    counted = mask & (rollout.speed > MIN_SPEED_FOR_TIME_GAP)
    gaps = time_gap(rollout.gap.double(), rollout.speed.double())
    return (torch.where(counted, gaps, 0.0).sum(1) / counted.sum(1)).numpy()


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
    stored = checkpoint.run_config
    mode, smooth = stored.windows.courtesy_mode, stored.windows.smooth
    metric = checkpoint.config.metric
    chosen, windows = evaluation_windows(checkpoint, events, split)
    torch.manual_seed(0)  # nothing should draw at evaluation; a stray dropout cannot vary the numbers
    base = request_anchor(checkpoint.model, windows, stored.train.anchor, mode, smooth)  # as the model was trained
    s = sweep(checkpoint.model, windows, base, metric, factors=factors, mode=mode, smooth=smooth)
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
        "rms_jerk": [float(v) for v in s.rms_jerk_per_factor()],  # pooled over events, as every RMS jerk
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
        time_gap_mean=mean_time_gap(r, sine.mask),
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
        split_seed=stored.train.split_seed,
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
