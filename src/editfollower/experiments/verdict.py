"""The report's verdict: what a person reads first, in ten seconds, from the benchmark's records.

Which knobs work (judged by :func:`editfollower.evaluation.knob.knob_misses` on
:func:`editfollower.evaluation.knob.seed_means`, the one
judge), each model's accuracy against IDM with its spread over seeds, what the knob costs at factor 1 and whether it
beats Edit_IDM, comfort and collisions against the product aims of :mod:`editfollower.evaluation.knob`, and which
checkpoint to
hand to the ACC.
"""

from __future__ import annotations

import math
import shlex
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from editfollower.bundled import reference
from editfollower.core.names import ARCHITECTURES, display_name, run_id, run_label
from editfollower.evaluation.knob import (
    COLLISION_RATE_MAX,
    COMFORT_JERK_RATIO_MAX,
    COMFORT_RMS_JERK_MAX,
    FACTOR_ONE_COST_MAX,
    KNOB_AIMS,
    comfort_excess,
    knob_aims_text,
    knob_misses,
    seed_means,
)
from editfollower.experiments.table_format import Cell, format_number
from editfollower.experiments.tables import METRIC_BLOCKS

__all__ = ["verdict"]

#: The benchmark's training runs: ``<run_id>/model.pt`` under it is a run's kept checkpoint.
BENCHMARK_RUNS = "benchmark/runs"
#: The shipped reference model: what the verdict points to when no knob works.
REFERENCE_MODEL = reference.DEFAULT


@dataclass(frozen=True)
class _Model:
    """One model of the benchmark: an architecture (``name``), its psi metric (None: the baseline) and its runs
    (one record per seed)."""

    name: str
    metric: str | None
    runs: tuple[Mapping[str, Any], ...]

    @property
    def label(self) -> str:
        """``LSTM`` or ``Edit_LSTM (headway)``."""
        return run_label(self.name, self.metric)

    def cell(self, key: str) -> Cell:
        """Mean and sd over seeds of ``key`` (None and NaN left out)."""
        return Cell.of(_number(r.get(key)) for r in self.runs)

    def mean(self, key: str) -> float:
        return self.cell(key).mean


def _number(value: Any) -> float | None:
    """A record's figure as a float; None for anything that is not a number (None, text, a list)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value)


def _q(x: float, unit: str = "") -> str:
    """A figure in three significant digits with its unit (``1.2 m/s^3``), or ``n/a`` alone where it is missing."""
    return f"{format_number(x)}{unit}" if math.isfinite(x) else "n/a"


def _times(ratio: float, whose: str) -> str:
    """``0.82x LSTM's`` or ``n/a against LSTM's``."""
    return f"{format_number(ratio)}x {whose}'s" if math.isfinite(ratio) else f"n/a against {whose}'s"


def _mean_sd(cell: Cell, unit: str = "") -> str:
    """``40.6 ± 3.1 m^2 (2 seeds)``: the sd only over two or more seeds; ``n/a`` without a value."""
    if cell.n == 0:
        return "n/a"
    sd = f" ± {format_number(cell.sd, 2)}" if cell.n > 1 and math.isfinite(cell.sd) else ""
    return f"{format_number(cell.mean)}{sd}{unit} ({cell.n} seed{'s' if cell.n > 1 else ''})"


def _ratio(a: float, b: float) -> float:
    return a / b if math.isfinite(a) and math.isfinite(b) and b > 0 else math.nan


def _judge(*checks: bool | None) -> str:
    """``missed`` when a check fails, ``n/a`` when one cannot be made (a figure is missing), ``met`` otherwise."""
    if any(c is False for c in checks):
        return "missed"
    return "n/a" if any(c is None for c in checks) else "met"


def _at_most(value: float, bound: float) -> bool | None:
    return None if not math.isfinite(value) else value <= bound


def _models(records: Sequence[Mapping[str, Any]]) -> tuple[list[_Model], list[_Model]]:
    """The baselines (architecture order) and the Edit_ models (metric order, then architecture order)."""
    groups: dict[tuple[str, str | None], list[Mapping[str, Any]]] = {}
    for r in records:
        groups.setdefault((str(r["name"]), r["metric"] if r["conditioned"] else None), []).append(r)
    arch = {a: i for i, a in enumerate(ARCHITECTURES)}
    metric = {m: i for i, m in enumerate(METRIC_BLOCKS)}

    def order(key: tuple[str, str | None]) -> tuple:
        name, m = key
        return (metric.get(str(m), len(metric)), str(m), arch.get(name, len(arch)), name)

    models = [_Model(k[0], k[1], tuple(v)) for k, v in sorted(groups.items(), key=lambda kv: order(kv[0]))]
    return [m for m in models if m.metric is None], [m for m in models if m.metric is not None]


def _run_id(run: Mapping[str, Any]) -> str:
    """The run's directory under ``benchmark/runs`` (as the benchmark names it where a record lacks it)."""
    if run.get("run_id"):
        return str(run["run_id"])
    return run_id(run["name"], run["metric"] if run["conditioned"] else None, run["seed"])


def verdict(records: Sequence[Mapping[str, Any]], run_dir: Path | None = None) -> list[tuple[str, list[str]]]:
    """What the benchmark's records say, in a few lines under a few headings: which knobs work, accuracy against
    IDM, what the knob costs at factor 1, comfort and safety, and which checkpoint to hand to the ACC.

    Every figure is the mean over seeds of the records (:func:`~editfollower.experiments.evaluate.
    flatten_evaluation`), a ratio is one of two such means. A knob is judged by
    :func:`~editfollower.evaluation.knob.knob_misses` alone, comfort by
    :func:`~editfollower.evaluation.knob.comfort_excess`, the rest
    against the product aims of :mod:`editfollower.evaluation.knob`. A figure that is not in the records reads ``n/a``.
    ``run_dir``: where the checkpoint is looked for (its path is given relative to it). Returns (heading, lines)
    pairs.
    """
    baselines, edits = _models(records)
    baseline = {m.name: m for m in baselines}
    knobs, working = _knob_lines(edits)
    cost: list[str] = []
    comfort = [_baseline_comfort_line(m) for m in baselines]
    missed_aims: dict[str, list[str]] = {}
    edit_idm = {m.metric: m for m in edits if m.name == "idm"}
    for m in edits:
        own = baseline.get(m.name)
        line, cost_ok = _cost_line(m, own, edit_idm.get(m.metric))
        cost.append(line)
        line, comfort_ok, safe = _edit_comfort_line(m, own)
        comfort.append(line)
        judged = (("cost", cost_ok), ("jerk", comfort_ok), ("collisions", safe))
        missed_aims[m.label] = [f"{aim} {judgement}" for aim, judgement in judged if judgement != "met"]
    accuracy = _accuracy_lines(baseline.get("idm"), baselines, edits)
    return [
        ("Which knobs work", knobs),
        ("Accuracy against IDM (spacing MSE, mean ± sd over seeds)", accuracy),
        ("What the knob costs at factor 1", cost),
        ("Comfort and safety", comfort),
        ("Which checkpoint to hand to the ACC", _checkpoint_lines(working, missed_aims, run_dir)),
    ]


def _knob_lines(edits: Sequence[_Model]) -> tuple[list[str], list[_Model]]:
    """The lines on which knobs work (a count, then one per Edit_ model) and the models whose knob works."""
    lines, working = [], []
    for m in edits:
        summary = seed_means(m.runs)
        misses = knob_misses(summary, m.metric, _q)
        if not misses:
            working.append(m)
            lines.append(f"{m.label}: works")
        elif not any(math.isfinite(summary[k]) for k in KNOB_AIMS):
            lines.append(f"{m.label}: n/a (no sweep figures in the results), not shown to work")
        else:
            lines.append(f"{m.label}: misses {'; '.join(misses)}")
    return [f"{len(working)} of {len(edits)} knobs work (aims: {knob_aims_text()})", *lines], working


def _accuracy_lines(idm: _Model | None, baselines: Sequence[_Model], edits: Sequence[_Model]) -> list[str]:
    """Each model's spacing MSE (mean ± sd over seeds; an Edit_ model's at factor 1) and its ratio to IDM's."""
    idm_mse = idm.mean("spacing_mse") if idm else math.nan

    def against_idm(mse: float) -> str:
        return f", {_times(_ratio(mse, idm_mse), 'IDM')}" if math.isfinite(mse) else ""

    lines = [f"IDM: {_mean_sd(idm.cell('spacing_mse'), ' m^2') if idm else 'n/a'}"]
    for m in baselines:
        if m.name != "idm":
            lines.append(f"{m.label}: {_mean_sd(m.cell('spacing_mse'), ' m^2')}{against_idm(m.mean('spacing_mse'))}")
    for m in edits:
        anchor = m.cell("anchor_spacing_mse")
        lines.append(f"{m.label} at factor 1: {_mean_sd(anchor, ' m^2')}{against_idm(anchor.mean)}")
    return lines


def _cost_line(m: _Model, own: _Model | None, edit_idm: _Model | None) -> tuple[str, str]:
    """What one Edit_ model's knob costs at factor 1 against its own baseline and how it does against Edit_IDM of
    its metric, and the judgement of the cost aim (``met``, ``missed`` or ``n/a``)."""
    anchor = m.mean("anchor_spacing_mse")
    ratio = _ratio(anchor, own.mean("spacing_mse") if own else math.nan)
    cost_ok = _judge(_at_most(ratio, FACTOR_ONE_COST_MAX))
    line = (
        f"{m.label}: cost {cost_ok} (factor-1 spacing MSE {_times(ratio, display_name(m.name, False))}; "
        f"aim <= {FACTOR_ONE_COST_MAX:g}x)"
    )
    if m.name != "idm":
        ref = edit_idm.mean("anchor_spacing_mse") if edit_idm else math.nan
        if edit_idm is None:
            line += f"; no Edit_IDM ({m.metric}) to compare with"
        elif math.isfinite(anchor) and math.isfinite(ref):
            beats = "beats" if anchor < ref else "does not beat"
            line += f"; {beats} Edit_IDM ({m.metric}) at factor 1 ({_q(anchor)} vs {_q(ref)} m^2)"
        else:
            line += f"; against Edit_IDM ({m.metric}) at factor 1: n/a"
    return line, cost_ok


def _comfort_judged(excess: Mapping[str, float]) -> str:
    """:func:`_judge` of the comfort aims from :func:`~editfollower.evaluation.knob.comfort_excess` (NaN: not
    judged)."""
    return _judge(*(None if math.isnan(e) else e == 0 for e in excess.values()))


def _baseline_comfort_line(m: _Model) -> str:
    """A baseline's RMS jerk against the absolute comfort aim and its collision rate against its aim."""
    jerk, hit = m.mean("rms_jerk"), m.mean("collision_rate")
    return (
        f"{m.label}: jerk {_comfort_judged(comfort_excess(jerk))} (RMS {_q(jerk, ' m/s^3')}; "
        f"aim <= {COMFORT_RMS_JERK_MAX:g} m/s^3); collisions {_judge(_at_most(hit, COLLISION_RATE_MAX))} "
        f"(rate {_q(hit)}; aim {COLLISION_RATE_MAX:g})"
    )


def _edit_comfort_line(m: _Model, own: _Model | None) -> tuple[str, str, str]:
    """An Edit_ model's worst-factor RMS jerk against both comfort aims (the relative one against its own
    baseline's RMS jerk, pooled alike) and its collision rates, with the judgements (jerk, collisions)."""
    jerk = m.mean("sweep_rms_jerk_max")
    reference = own.mean("rms_jerk") if own else math.nan
    comfort_ok = _comfort_judged(comfort_excess(jerk, reference))
    hit, sweep_hit = m.mean("collision_rate"), m.mean("sweep_collision_rate_max")
    safe = _judge(_at_most(hit, COLLISION_RATE_MAX), _at_most(sweep_hit, COLLISION_RATE_MAX))
    line = (
        f"{m.label}: jerk {comfort_ok} (max RMS over the sweep {_q(jerk, ' m/s^3')}, "
        f"{_times(_ratio(jerk, reference), display_name(m.name, False))}; "
        f"aims <= {COMFORT_JERK_RATIO_MAX:g}x, <= {COMFORT_RMS_JERK_MAX:g} m/s^3); "
        f"collisions {safe} (rate {_q(hit)} at the recorded psi, {_q(sweep_hit)} at the worst factor; "
        f"aim {COLLISION_RATE_MAX:g})"
    )
    return line, comfort_ok, safe


def _checkpoint_lines(
    working: Sequence[_Model], missed_aims: Mapping[str, list[str]], run_dir: Path | None
) -> list[str]:
    """The checkpoint to use: among the working knobs headway first (the ACC setting), then the lowest factor-1
    spacing MSE; of its seeds, the run with the lowest. Without a working knob: the shipped reference model."""
    if not working:
        return [
            f'No knob works: hand the ACC the shipped reference model, `Follower.load("{REFERENCE_MODEL}")` or '
            f"`editfollower serve {REFERENCE_MODEL}`"
        ]

    def lowest(x: float | None) -> float:
        """A spacing MSE to sort by: a missing one last."""
        return x if x is not None and math.isfinite(x) else math.inf

    best = min(working, key=lambda m: (m.metric != "headway", lowest(m.mean("anchor_spacing_mse"))))
    run = min(best.runs, key=lambda r: (lowest(_number(r.get("anchor_spacing_mse"))), _run_id(r)))
    path = f"{BENCHMARK_RUNS}/{_run_id(run)}/model.pt"
    why = "its knob works" + (", headway: the ACC setting" if best.metric == "headway" else "")
    mse = _q(lowest(_number(run.get("anchor_spacing_mse"))), " m^2")
    lines = [
        f"{best.label}, run {_run_id(run)} ({why}; factor-1 spacing MSE {mse}): `{path}`",
        f'Use it from the run directory: `Follower.load("{path}")` or `editfollower serve {shlex.quote(path)}`',
    ]
    if missed_aims.get(best.label):
        lines.append(f"Mind: {', '.join(missed_aims[best.label])} (above)")
    if run_dir is not None and not (run_dir / path).is_file():
        lines.append("The checkpoint is not in this run directory (copied or cleaned up?)")
    return lines
