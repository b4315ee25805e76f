"""Evaluate a checkpoint on the evaluation windows of one split: the paper's four figures, safety, the leak-free
row and, for ``Edit_`` models, the controllability sweep (docs/design.md, "Metrics", "Leak-free comparison",
"Controllability").

What is measured, all on closed-loop rollouts of each event's first window (4 s history, 11 s horizon; the
paper's protocol, the default) or of every window of each event (:class:`WindowProtocol`, ``--windows all``: one
window every ``stride_s`` seconds while a full window fits, so a long event weighs as many windows as it holds;
the result's ``protocol`` names which):

- ``recorded``: the model asked for each event's recorded psi (an ``Edit_`` model) or no psi (a baseline):
  spacing and speed MSE, courtesy MSE and correlation of the model's own metric (``None`` for a baseline, whose
  courtesy figures are under ``courtesy``), collision rate, minimum TTC, time-gap mean and 5th percentile, RMS
  jerk.
- ``courtesy``: for every psi metric, behaved psi of that rollout vs the recorded psi of the metric (MSE in raw
  units squared, Pearson across events). A baseline reports all four metrics: that is its row in each metric
  block of the benchmark, the part of the correlation that the leader's motion alone explains.
- ``psi_median`` (``Edit_`` only): the same model asked for the training median psi for every event, the
  leak-free row (the recorded psi summarises the future it is scored on). Its courtesy figures compare behaved
  psi with the recorded psi, as for a baseline: the request itself is constant.
- ``psi_history`` (``Edit_`` only): asked for the psi of each event's recorded *history*
  (:func:`~editfollower.core.discourtesy.history_psi`, the 4 s before the horizon; the training median where the
  history gives none, e.g. a stopped follower for the headway metric), uncalibrated, a second leak-free row: what
  an ACC that estimates the driver's style from the recent past would get. A knob strong enough to override the
  history makes the median row poor (everybody drives at the median style); this row tells that apart from a
  model that is simply inaccurate. psi on 4 s is not distributed as on 11 s (less variation for the speed
  metric), so this row is biased for the speed, acceleration and jerk metrics.
- ``psi_anchor`` (``Edit_`` models trained with ``anchor="history"`` only; None otherwise): asked for factor 1 of
  the anchor they were trained with, the *calibrated* history psi
  (:meth:`~editfollower.data.windows.Normalization.anchor_psi`): the leak-free headline figure of such a model, "drive
  like this driver". It also says which calibration was applied (``calibrated`` False: a checkpoint older than the
  calibration, whose history psi is used as it is).
- ``controllability`` (``Edit_`` only): :func:`editfollower.evaluation.metrics.sweep` summary around the anchor the
model was
  trained with (``base``: the calibrated history psi or the recorded psi) (per-event Spearman of factor vs behaved
  psi, wrong-way fraction, behaved psi ratio 1.5x / 0.5x, time-gap change 0.5x -> 1.5x, whether the mean time gap
  moves monotonically, the largest RMS jerk and collision rate of a factor) plus the per-factor means.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from editfollower.core.discourtesy import METRICS, history_psi
from editfollower.core.errors import DataError, EditFollowerError
from editfollower.core.names import CONTROL_FIGURES, FIGURES
from editfollower.core.stats import pearson
from editfollower.core.types import Event
from editfollower.data.split import SPLITS, split_events
from editfollower.data.windows import WindowBatch, make_windows
from editfollower.evaluation.metrics import FACTORS, accuracy_and_safety, behaved, courtesy_mse, run, sweep
from editfollower.models.checkpoint import Checkpoint, dataset_fingerprint, load_checkpoint
from editfollower.training.losses import request_anchor

EVAL_SPLITS: tuple[str, ...] = (*SPLITS, "all")
#: Which windows of each event are scored: the first only (the paper's protocol) or every one that fits.
WINDOW_CHOICES: tuple[str, ...] = ("first", "all")


@dataclass(frozen=True)
class WindowProtocol:
    """Which windows of each event an evaluation scores (the windows' lengths are the checkpoint's).

    Attributes:
        windows: ``first`` (each event's first history + horizon, the paper's protocol) or ``all`` (every window
            that fits, starting every ``stride_s``).
        stride_s: ``all`` only: seconds between two window starts [s]; None = one window length (history +
            horizon), windows that do not overlap.
    """

    windows: str = "first"
    stride_s: float | None = None

    def __post_init__(self) -> None:
        if self.windows not in WINDOW_CHOICES:
            raise EditFollowerError(f"--windows must be one of {', '.join(WINDOW_CHOICES)}, got {self.windows!r}")
        if self.stride_s is None:
            return
        if self.windows == "first":
            raise EditFollowerError("--window-stride-s applies to --windows all only")
        if not (isinstance(self.stride_s, (int, float)) and math.isfinite(self.stride_s) and self.stride_s > 0):
            raise EditFollowerError(f"--window-stride-s must be a positive number of seconds, got {self.stride_s!r}")

    def stride(self, window_s: float) -> float | None:
        """The stride [s] for :func:`~editfollower.data.windows.make_windows` (None: the first window only)
        given the window's length ``window_s`` [s] (history + horizon)."""
        if self.windows == "first":
            return None
        return float(self.stride_s) if self.stride_s is not None else float(window_s)

    def describe(self, window_s: float) -> str:
        """The protocol in words, for captions and reports (``window_s``: history + horizon [s])."""
        if self.windows == "first":
            return f"each event's first {window_s:g} s window (the paper's protocol)"
        return f"every {window_s:g} s window of each event, one every {self.stride(window_s):g} s"

    def to_dict(self, window_s: float) -> dict[str, Any]:
        """The JSON form of the protocol: ``windows``, ``stride_s`` (None for ``first``) and ``text``."""
        return {"windows": self.windows, "stride_s": self.stride(window_s), "text": self.describe(window_s)}


#: The paper's protocol: each event's first window.
FIRST_WINDOW = WindowProtocol()


def check_protocol(result: dict[str, Any], protocol: WindowProtocol | None, where: str | Path) -> None:
    """Refuse an evaluation ``result`` (of the run at ``where``) that scored other windows than ``protocol``
    (None: the first window), so that one table never mixes protocols."""
    window_s = result["windows"]["history_s"] + result["windows"]["horizon_s"]
    asked = (protocol or FIRST_WINDOW).describe(window_s)
    if protocol_text(result) != asked:
        raise EditFollowerError(f"{where}: evaluated on {protocol_text(result)}, not {asked}; use another --out")


def protocol_text(result: dict[str, Any]) -> str:
    """The protocol of an evaluation result in words; a result from before the option scored the first window."""
    protocol = result.get("protocol")
    if protocol:
        return str(protocol["text"])
    window_s = result["windows"]["history_s"] + result["windows"]["horizon_s"]
    return FIRST_WINDOW.describe(window_s)


def select_split(events: Sequence[Event], split: str, seed: int) -> list[Event]:
    """The events of ``split`` (``train``, ``val``, ``test`` or ``all``) of the grouped split with ``seed``."""
    if split not in EVAL_SPLITS:
        raise EditFollowerError(f"unknown split {split!r}; splits: {', '.join(EVAL_SPLITS)}")
    return list(events) if split == "all" else split_events(events, seed)[split]


def _courtesy_pair(behaved_psi: torch.Tensor, recorded: torch.Tensor) -> dict[str, float]:
    return {
        "mse": courtesy_mse(behaved_psi, recorded),
        "correlation": pearson(behaved_psi.double().numpy(), recorded.double().numpy()),
    }


def evaluation_windows(
    checkpoint: Checkpoint, events: Sequence[Event], split: str, protocol: WindowProtocol = FIRST_WINDOW
) -> tuple[list[Event], WindowBatch]:
    """The events of ``split`` (the checkpoint's split seed) and their evaluation windows: each event's first
    history + horizon, or every window of ``protocol``, with the checkpoint's window settings (what every
    evaluation and sweep runs on)."""
    stored = checkpoint.run_config
    seed = stored.train.split_seed
    chosen = select_split(events, split, seed)
    if not chosen:
        raise DataError(f"the {split} split (seed {seed}) of these {len(events)} events is empty")
    try:
        windows = make_windows(
            chosen,
            hz=stored.windows.hz,
            history_s=stored.windows.history_s,
            horizon_s=stored.windows.horizon_s,
            stride_s=protocol.stride(stored.windows.history_s + stored.windows.horizon_s),
            mode=stored.windows.courtesy_mode,
            smooth=stored.windows.smooth,
        )
    except ValueError as error:
        raise DataError(f"no evaluation window in the {split} split: {error}") from None
    return chosen, windows


def _requested_rows(
    ckpt: Checkpoint,
    windows: WindowBatch,
    rollout_for: Any,
    anchor: str,
    factors: Sequence[float],
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any] | None, dict[str, Any]]:
    """The rows of an Edit_ checkpoint asked for other psi than the recorded: the training median, the psi of each
    history, the anchor (factor 1 of a history-anchored model; None otherwise), and the controllability sweep;
    ``rollout_for(psi)`` rolls the windows out at ``psi`` (N,)."""
    model, metric, normalization = ckpt.model, ckpt.config.metric, ckpt.normalization
    mode, smooth = ckpt.run_config.windows.courtesy_mode, ckpt.run_config.windows.smooth
    recorded_psi = windows.psi[metric]

    def requested_row(psi: torch.Tensor) -> dict[str, Any]:
        """The figures of the rollouts asked for ``psi`` (N,), scored against the recorded psi."""
        return {
            "psi_mean": float(psi.double().mean()),
            "request_correlation": pearson(psi.double().numpy(), recorded_psi.double().numpy()),
            **accuracy_and_safety(rollout_for(psi), windows, recorded_psi, metric, mode, smooth),
        }

    psi_anchor = None
    median = float(normalization.psi_median[metric])
    r = rollout_for(torch.full_like(recorded_psi, median))
    psi_median = {"psi": median, **accuracy_and_safety(r, windows, recorded_psi, metric, mode, smooth)}
    raw = history_psi(windows.history, windows.dt, metric, mode=mode, smooth=smooth)
    psi_history = requested_row(torch.where(torch.isnan(raw), median, raw).to(recorded_psi.dtype))
    base = request_anchor(model, windows, anchor, mode, smooth)
    if anchor == "history":
        psi_anchor = {
            "calibrated": normalization.psi_calibration is not None,
            "calibration": dataclasses.asdict(normalization.calibration(metric)),
            **requested_row(base),
        }
    s = sweep(model, windows, base, metric, factors=factors, mode=mode, smooth=smooth)
    controllability = {
        "base": anchor,
        **s.summary(),
        "factors": [float(f) for f in s.factors],
        "behaved_psi_mean": [float(x) for x in np.nanmean(s.behaved, axis=0)],
        "requested_psi_mean": [float(x) for x in np.nanmean(s.requested, axis=0)],
        "time_gap_mean_s": [float(x) for x in np.nanmean(s.time_gap_mean, axis=0)],
    }
    return psi_median, psi_history, psi_anchor, controllability


def evaluate_checkpoint(
    checkpoint: str | Path | Checkpoint,
    events: Sequence[Event],
    *,
    split: str = "test",
    factors: Sequence[float] = FACTORS,
    batch_size: int = 1024,
    protocol: WindowProtocol | None = None,
) -> dict[str, Any]:
    """Every evaluation figure of one checkpoint on one split of ``events`` (see the module docstring).

    Args:
        checkpoint: a checkpoint file or a loaded :class:`~editfollower.models.checkpoint.Checkpoint`.
        events: every event of the data set; the split is taken with the checkpoint's split seed, so the
            test events are the ones the model never saw when ``events`` is its training data.
        split: ``test`` (default), ``val``, ``train`` or ``all``.
        factors: psi multipliers of the controllability sweep.
        batch_size: windows per rollout batch.
        protocol: which windows of each event are scored (None: the first, the paper's protocol).

    Returns:
        A JSON-friendly dict (floats may be NaN; :func:`write_json` turns them into ``null``).
    """
    ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint)
    run_config, protocol = ckpt.run_config, protocol or FIRST_WINDOW
    split_seed = run_config.train.split_seed
    mode, smooth = run_config.windows.courtesy_mode, run_config.windows.smooth
    chosen, windows = evaluation_windows(ckpt, events, split, protocol)
    model, config = ckpt.model, ckpt.config
    metric = config.metric if config.conditioned else None
    torch.manual_seed(0)  # nothing should draw at eval time; this makes sure a stray dropout cannot vary

    def rollout_for(psi: torch.Tensor | None):
        return run(model, windows, psi, batch_size=batch_size)

    recorded_psi = windows.psi[metric] if metric else None
    main = rollout_for(recorded_psi)
    if metric:
        recorded = accuracy_and_safety(main, windows, recorded_psi, metric, mode, smooth)
    else:  # a baseline has no metric of its own: the safety/accuracy figures, courtesy under "courtesy"
        recorded = accuracy_and_safety(main, windows, windows.psi[METRICS[0]], METRICS[0], mode, smooth)
        recorded["courtesy_mse"] = recorded["courtesy_correlation"] = None
    courtesy = {m: _courtesy_pair(behaved(main, windows, m, mode, smooth), windows.psi[m]) for m in METRICS}

    anchor = run_config.train.anchor
    psi_median = psi_history = psi_anchor = controllability = None
    if metric:
        psi_median, psi_history, psi_anchor, controllability = _requested_rows(
            ckpt, windows, rollout_for, anchor, factors
        )
    events_fingerprint = dataset_fingerprint(events)
    return {
        "model": config.display_name,
        "name": config.name,
        "conditioned": config.conditioned,
        "metric": metric,
        "model_config": config.to_dict(),
        "checkpoint": str(ckpt.path),
        "package_version": ckpt.version,
        "best_epoch": ckpt.extra.get("best_epoch"),
        "train_config": run_config.train.to_dict(),
        "windows": run_config.windows.to_dict(),
        "protocol": protocol.to_dict(run_config.windows.history_s + run_config.windows.horizon_s),
        "anchor": anchor if metric else None,
        "split": split,
        "split_seed": split_seed,
        "n_events": len(chosen),
        "n_windows": len(windows),
        "data": {
            "checkpoint_fingerprint": ckpt.fingerprint,
            "events_fingerprint": events_fingerprint,
            "same_data": ckpt.fingerprint == events_fingerprint,
        },
        "recorded": recorded,
        "courtesy": courtesy,
        "psi_median": psi_median,
        "psi_history": psi_history,
        "psi_anchor": psi_anchor,
        "controllability": controllability,
    }


def _fmt(value: Any) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def format_evaluation(result: dict[str, Any]) -> str:
    """A plain-text report of :func:`evaluate_checkpoint`'s result."""
    metric = result["metric"]
    lines = [
        f"{result['model']}" + (f" ({metric} psi)" if metric else " (baseline)") + f": {result['checkpoint']}",
        f"{result['split']} split (seed {result['split_seed']}): {result['n_events']} events, "
        f"{result['n_windows']} windows",
        f"windows scored: {protocol_text(result)}",
    ]
    data = result["data"]
    if data["same_data"]:
        lines.append(f"data: the training data (fingerprint {data['events_fingerprint'][:12]})")
    else:
        lines.append(
            f"note: these events are not the training data (fingerprint {data['events_fingerprint'][:12]}, "
            f"trained on {data['checkpoint_fingerprint'][:12] or 'unknown'}); split taken with the same seed"
        )
    lines.append("")
    columns = [("recorded psi" if metric else "rollout", result["recorded"])]
    if result["psi_median"] is not None:
        columns.append((f"psi = median {result['psi_median']['psi']:.4g}", result["psi_median"]))
    if result.get("psi_history") is not None:
        columns.append(("psi from history", result["psi_history"]))
    if result.get("psi_anchor") is not None:
        columns.append(("factor 1 (calibrated)", result["psi_anchor"]))
    width = max(len(label) for label in FIGURES.values()) + 2
    lines.append(" " * width + "".join(f"{title:>24s}" for title, _ in columns))
    for key, label in FIGURES.items():
        lines.append(f"{label:<{width}s}" + "".join(f"{_fmt(figures.get(key)):>24s}" for _, figures in columns))
    if result["psi_median"] is not None:
        lines.append(
            "(the psi = median, psi from history and factor 1 columns are leak-free; their courtesy figures compare "
            "with the recorded psi)"
        )
    anchor_row = result.get("psi_anchor")
    if anchor_row is not None:
        c = anchor_row["calibration"]
        fitted = (
            f"{c['scale']} fit on {c['pairs']} training windows, intercept {c['intercept']:.4g}, slope {c['slope']:.4g}"
            if c["pairs"]
            else "identity"
        )
        note = "" if anchor_row["calibrated"] else " (the checkpoint predates the calibration)"
        lines.append(f"factor 1: the history psi through its calibration: {fitted}{note}")
    lines.append("")
    lines.append("Behaved psi of the rollout vs recorded psi, per metric:")
    lines.append(f"  {'metric':<14s}{'MSE':>14s}{'correlation':>14s}")
    for m, pair in result["courtesy"].items():
        lines.append(f"  {m:<14s}{_fmt(pair['mse']):>14s}{_fmt(pair['correlation']):>14s}")
    control = result["controllability"]
    if control is not None:
        lines.append("")
        factors = ", ".join(f"{f:g}" for f in control["factors"])
        base = "calibrated history psi" if control.get("base") == "history" else "recorded psi"
        lines.append(f"Controllability ({base} x {factors}):")
        for key, label in CONTROL_FIGURES.items():
            lines.append(f"  {label:<36s}{_fmt(control.get(key)):>12s}")
        lines.append("  behaved psi per factor:  " + "  ".join(_fmt(x) for x in control["behaved_psi_mean"]))
        lines.append("  time gap per factor [s]: " + "  ".join(_fmt(x) for x in control["time_gap_mean_s"]))
    return "\n".join(lines)


def flatten_evaluation(result: dict[str, Any]) -> dict[str, Any]:
    """One flat record of :func:`evaluate_checkpoint`'s result (a row of the benchmark's results CSV).

    Keys: ``model, name, conditioned, metric``, the figures of :data:`FIGURES` (recorded request),
    ``courtesy_mse_<metric>`` and ``courtesy_correlation_<metric>`` for every metric, ``median_<figure>`` (the
    psi-at-median row), ``history_<figure>`` (psi from the history), ``anchor_<figure>`` (factor 1 of a
    history-anchored model), ``anchor`` (what the model's requests were factors of), ``protocol`` (which windows
    were scored, in words) and the controllability
    figures of :data:`CONTROL_FIGURES` (None where they do not apply).
    """
    record: dict[str, Any] = {k: result[k] for k in ("model", "name", "conditioned", "metric")}
    record["anchor"] = result.get("anchor")
    record["protocol"] = protocol_text(result)
    record.update({k: result["recorded"].get(k) for k in FIGURES})
    for m, pair in result["courtesy"].items():
        record[f"courtesy_mse_{m}"] = pair["mse"]
        record[f"courtesy_correlation_{m}"] = pair["correlation"]
    median = result["psi_median"] or {}
    record["median_psi"] = median.get("psi")
    record.update({f"median_{k}": median.get(k) for k in FIGURES})
    history = result.get("psi_history") or {}
    record["history_request_correlation"] = history.get("request_correlation")
    record.update({f"history_{k}": history.get(k) for k in FIGURES})
    anchor = result.get("psi_anchor") or {}
    record["anchor_request_correlation"] = anchor.get("request_correlation")
    record.update({f"anchor_{k}": anchor.get(k) for k in FIGURES})
    control = result["controllability"] or {}
    record.update({k: control.get(k) for k in CONTROL_FIGURES})
    record.update({"n_events": result["n_events"], "split_seed": result["split_seed"]})
    return record
