"""Controllability of ``Edit_`` models: does the discourtesy knob psi move the driving, and in which direction?
(docs/design.md, "Controllability"; the paper's figures "distribution changes when adjusting discourtesy levels"
and "correlation analysis", and its case studies.)

:func:`run_controllability` measures every ``Edit_`` checkpoint (:mod:`~editfollower.experiments.control_analysis`:
what is measured and the rules that pick the case events), draws the figures
(:mod:`~editfollower.experiments.control_figures`) and writes, in ``out``:

- ``controllability.json``: per model the summary numbers, per-factor means, case events, the sine-wave results
  and per-event rows; the skipped checkpoints and the files written.
- ``controllability.csv``: one row per model x event x factor (``model, metric, event_id, factor,
  requested_psi, behaved_psi, time_gap_mean_s, gap_mean_m, speed_mean_mps, rms_jerk``).
- ``summary.csv`` / ``summary.md``: one row per model with
  :data:`~editfollower.experiments.control_summary.SUMMARY_COLUMNS`.
- ``figures/``: ``time_gap_density``, ``requested_vs_behaved``, ``spearman_histogram`` (one panel per model) and
  ``case_<slug>``, ``sine_<slug>`` (one per model), each as PNG and SVG.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
from tqdm.auto import tqdm

from editfollower.core.discourtesy import UNITS
from editfollower.core.errors import DataError, EditFollowerError
from editfollower.core.files import atomic_write, check_output
from editfollower.core.types import Event
from editfollower.evaluation.metrics import FACTORS
from editfollower.experiments.control_analysis import (
    CASE_RULE,
    ModelControllability,
    SineLead,
    analyse_checkpoint,
    check_factors,
    find_checkpoints,
    unique_labels,
)
from editfollower.experiments.control_figures import draw_figures
from editfollower.experiments.control_summary import SUMMARY_COLUMNS, ControlSummary, factor_text, summary_cell
from editfollower.experiments.evaluate import EVAL_SPLITS
from editfollower.experiments.jsonfiles import write_json
from editfollower.models.checkpoint import dataset_fingerprint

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


def run_controllability(
    checkpoints: Sequence[str | Path] | str | Path,
    events: Sequence[Event],
    out: str | Path,
    *,
    factors: Sequence[float] = FACTORS,
    split: str = "test",
    lead: SineLead | None = None,
    progress: bool = True,
) -> ControllabilityResult:
    """Measure the knob of every ``Edit_`` checkpoint and write the JSON, CSVs, Markdown and figures to ``out``.

    Args:
        checkpoints: ``.pt`` files and/or directories (every ``**/model.pt`` below; baselines there skipped).
        events: every event of the data set; each checkpoint takes ``split`` with its own split seed.
        out: output directory (created); see the module docstring for its layout.
        factors: psi multipliers (at least two distinct positive numbers).
        split: ``test`` (default), ``val``, ``train`` or ``all``.
        lead: the sine-wave lead of the synthetic case study (None: :class:`SineLead`'s defaults).
        progress: a tqdm bar over the models.

    Raises:
        DataError / EditFollowerError: a missing or corrupt checkpoint (named), a baseline given as a file, an
        unknown or empty split, an output folder that cannot be written.
    """
    factors = check_factors(factors)
    if split not in EVAL_SPLITS:
        raise EditFollowerError(f"unknown split {split!r}; splits: {', '.join(EVAL_SPLITS)}")
    if not events:
        raise DataError("no events given")
    check_output(out, "dir")  # before any checkpoint is read
    loaded, skipped = find_checkpoints(checkpoints)
    labels = unique_labels(loaded)
    fingerprint = dataset_fingerprint(events)
    models, notes = [], []
    for checkpoint, label in zip(tqdm(loaded, desc="controllability", disable=not progress), labels, strict=True):
        result = analyse_checkpoint(
            checkpoint,
            events,
            label=label,
            factors=factors,
            split=split,
            lead=lead or SineLead(),
            events_fingerprint=fingerprint,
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
    """One row per model: ``model, metric, checkpoint`` and the numbers of ``SUMMARY_COLUMNS``."""
    rows = []
    for m in models:
        numbers = {k: m.summary.get(k) for k in SUMMARY_COLUMNS}
        rows.append({"model": m.label, "metric": m.metric, **numbers, "checkpoint": str(m.checkpoint)})
    frame = pd.DataFrame(rows)
    frame["n_events"] = frame["n_events"].astype(int)
    return frame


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
    text = ControlSummary(tuple(factors), split, tuple((m.label, m.summary) for m in models)).markdown()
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
        f"Controllability ({result.split} split; psi x {factor_text(f)}; ratio: behaved psi at {max(f):g}x / "
        f"{min(f):g}x, a perfect knob gives {max(f) / min(f):.3g}; tgap: mean time gap at the smallest / largest "
        "factor)",
        f"{'model':<{width}s}" + "".join(f"{short[k]:>13s}" for k in SUMMARY_COLUMNS),
    ]
    for m in result.models:
        lines.append(
            f"{m.label:<{width}s}" + "".join(f"{summary_cell(m.summary.get(k), k):>13s}" for k in SUMMARY_COLUMNS)
        )
    for path, why in result.skipped:
        lines.append(f"skipped {path}: {why}")
    lines += [f"note: {n}" for n in result.notes]
    lines.append(
        f"written to {result.out}: controllability.json, controllability.csv, summary.csv, summary.md, figures/"
    )
    return "\n".join(lines)
