"""What "the knob works" means: the aims a controllability sweep must reach, and the one function that judges
a sweep against them. Training's model selection, the benchmark tables and the report all judge with it. Also
the product aims beyond the knob (cost at factor 1, comfort, collisions) that the report's verdict judges.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

#: The aims of a working knob on a sweep of psi x 0.5 ... 1.5: mean per-event Spearman of factor vs behaved psi
#: at least, fraction of events moving the wrong way at most, behaved psi ratio 1.5x / 0.5x at least (a perfect
#: knob gives 3). A headway knob must also shorten the mean time gap, monotonically over the factors.
KNOB_AIMS = {"sweep_spearman": 0.9, "wrong_way_fraction": 0.05, "behaved_ratio": 1.5}
#: The sweep figures :func:`knob_gaps` reads (keys of a sweep summary or of a benchmark record).
KNOB_FIGURES = (*KNOB_AIMS, "time_gap_change_s", "time_gap_monotone")

# Product aims beyond the knob, judged by the report's verdict (means over seeds of the benchmark records).
#: An Edit_ model's factor-1 (anchor) spacing MSE at most this times its own baseline's [ratio of m^2 to m^2].
FACTOR_ONE_COST_MAX = 1.1
#: RMS jerk at most this times the same architecture's baseline RMS jerk, at every factor of the sweep [ratio]
#: (both pooled alike, :func:`~editfollower.evaluation.metrics.rms_jerk`).
COMFORT_JERK_RATIO_MAX = 1.5
#: RMS jerk at most this [m/s^3]: the ISO 15622 average-jerk bound for ACC (there over 1 s; here the RMS).
COMFORT_RMS_JERK_MAX = 2.5
#: Collision rate at most this [fraction of events], at the recorded request and at every factor of the sweep.
COLLISION_RATE_MAX = 0.0


def seed_means(runs: Iterable[Mapping[str, Any]]) -> dict[str, float]:
    """The sweep figures of :data:`KNOB_FIGURES` of one model over its seeds (benchmark records), as
    :func:`knob_gaps` takes them: the mean of the finite values (NaN where none is), except
    ``time_gap_monotone``, which is 1 only when every seed's mean time gap moves monotonically."""
    runs = list(runs)
    means: dict[str, float] = {}
    for key in KNOB_FIGURES[:-1]:
        finite = [float(v) for r in runs if (v := r.get(key)) is not None and math.isfinite(float(v))]
        means[key] = sum(finite) / len(finite) if finite else math.nan
    monotone = [r.get("time_gap_monotone") for r in runs]
    means["time_gap_monotone"] = float(bool(monotone) and all(m is not None and m >= 1 for m in monotone))
    return means


def knob_gaps(summary: Mapping[str, float], metric: str | None = None) -> dict[str, float]:
    """How far each figure of a sweep summary (:meth:`~editfollower.evaluation.metrics.Sweep.summary`, or means over
    seeds
    of its keys) falls short of its aim, 0 where it is met, on comparable scales: Spearman below its aim,
    wrong-way fraction above its aim, the behaved ratio below its aim as a fraction of the aim. A figure that is
    NaN (no event moved at all) misses by 1. For ``metric="headway"`` a ``time_gap`` entry is 1 unless the mean
    time gap shortens (``time_gap_change_s < 0``) monotonically (``time_gap_monotone`` >= 1), else 0."""

    def gap(value: float, worse: float) -> float:
        return 1.0 if not math.isfinite(value) else max(0.0, worse)

    spearman, wrong, ratio = (float(summary[k]) for k in ("sweep_spearman", "wrong_way_fraction", "behaved_ratio"))
    gaps = {
        "sweep_spearman": gap(spearman, KNOB_AIMS["sweep_spearman"] - spearman),
        "wrong_way_fraction": gap(wrong, wrong - KNOB_AIMS["wrong_way_fraction"]),
        "behaved_ratio": gap(ratio, 1.0 - ratio / KNOB_AIMS["behaved_ratio"]),
    }
    if metric == "headway":
        change = float(summary.get("time_gap_change_s", math.nan))
        monotone = float(summary.get("time_gap_monotone", math.nan))
        gaps["time_gap"] = 0.0 if change < 0 and monotone >= 1 else 1.0
    return gaps


def knob_shortfall(summary: Mapping[str, float], metric: str | None = None) -> float:
    """How far a sweep falls short of the knob aims (0 when every aim is met): the sum of :func:`knob_gaps`."""
    return sum(knob_gaps(summary, metric).values())


def comfort_excess(rms_jerk: float, reference: float | None = None) -> dict[str, float]:
    """How far a pooled RMS jerk [m/s^3] (:func:`~editfollower.evaluation.metrics.rms_jerk`) exceeds each comfort aim,
    as a
    fraction of its allowance, 0 within it: ``absolute``, over :data:`COMFORT_RMS_JERK_MAX`; with a ``reference``
    (a baseline's pooled RMS jerk on the same windows [m/s^3]), ``relative``, over :data:`COMFORT_JERK_RATIO_MAX`
    times it. NaN where an aim cannot be judged (a jerk, or a reference, that is not finite; a reference <= 0).
    The one comfort judge: training's :func:`comfort_gap` and the report's verdict both read it."""
    jerk = float(rms_jerk)
    finite = math.isfinite(jerk)
    excess = {"absolute": max(0.0, jerk / COMFORT_RMS_JERK_MAX - 1.0) if finite else math.nan}
    if reference is not None:
        base = float(reference)
        judged = finite and math.isfinite(base) and base > 0
        excess["relative"] = max(0.0, jerk / (COMFORT_JERK_RATIO_MAX * base) - 1.0) if judged else math.nan
    return excess


def comfort_gap(
    factors: Sequence[float], rms_jerk_per_factor: Sequence[float], reference: float | None = None
) -> float:
    """How far the jerkiest factor of a sweep misses the comfort aims (:func:`comfort_excess`): the larger of its
    excesses, 0 within both and for what cannot be judged. ``reference`` is the baseline's pooled RMS jerk on the
    same windows [m/s^3] where training has one (a warm start); otherwise the sweep's own factor 1 stands in for
    it, and the relative aim is not judged without a finite factor-1 figure. factors, rms_jerk_per_factor: (K,)
    each, [m/s^3] for the second."""
    jerk = dict(zip((float(f) for f in factors), (float(j) for j in rms_jerk_per_factor), strict=True))
    worst = max((j for j in jerk.values() if math.isfinite(j)), default=math.nan)
    if not math.isfinite(worst):
        return 0.0
    base = jerk.get(1.0, math.nan) if reference is None else float(reference)
    return max((e for e in comfort_excess(worst, base).values() if math.isfinite(e)), default=0.0)


def knob_misses(
    summary: Mapping[str, float], metric: str | None = None, number: Callable[[float], str] = lambda x: f"{x:.3g}"
) -> list[str]:
    """The aims a sweep summary misses, as short text (empty when the knob works), judged by :func:`knob_gaps`;
    ``number`` formats a figure."""
    v = {k: float(summary.get(k, math.nan)) for k in (*KNOB_AIMS, "time_gap_change_s")}
    text = {
        "sweep_spearman": f"Spearman {number(v['sweep_spearman'])} (aim >= {KNOB_AIMS['sweep_spearman']:g})",
        "wrong_way_fraction": (
            f"wrong way {number(100 * v['wrong_way_fraction'])} % (aim <= {100 * KNOB_AIMS['wrong_way_fraction']:g} %)"
        ),
        "behaved_ratio": f"ratio 1.5x/0.5x {number(v['behaved_ratio'])} (aim >= {KNOB_AIMS['behaved_ratio']:g})",
        "time_gap": f"mean time gap not shortened monotonically (change {number(v['time_gap_change_s'])} s)",
    }
    return [text[key] for key, miss in knob_gaps(summary, metric).items() if miss]


def knob_aims_text() -> str:
    """The aims in one line, for tables and reports."""
    return (
        f"Spearman >= {KNOB_AIMS['sweep_spearman']:g}, wrong way <= {100 * KNOB_AIMS['wrong_way_fraction']:g} %, "
        f"ratio 1.5x/0.5x >= {KNOB_AIMS['behaved_ratio']:g}; for headway the time gap shortens monotonically"
    )
