"""The benchmark's plan: its runs (:class:`RunSpec`: the run ids and labels, defined once), their order, their
shares over processes and their time budgets (below).

Budget: before each run, :data:`BUDGET_FRACTION` of the time left is shared over the runs still to do by
water-filling on what each needs for all its epochs (epochs x cost per epoch; the priors of :data:`EPOCH_SECONDS`,
replaced by the epoch times measured in the benchmark's directory as runs finish): every run gets what it needs up
to a common cap, chosen so that the shares add up to the budget. Cheap runs (IDM, the LSTMs) thus train fully,
and only the most expensive (the Transformers) are cut when the budget is short; a proportional share would cut
IDM, the anchor every model is compared with, as hard as the rest. The run's share, less one epoch (training
checks its budget before each epoch, so it overshoots by up to one), is its TrainConfig ``budget_minutes``; what
early stopping leaves over goes to the runs after it. The rest of the budget covers window preparation and
evaluation.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from editfollower.config import METRICS, load_run_config
from editfollower.core.errors import EditFollowerError
from editfollower.core.names import ARCHITECTURES, run_id, run_label
from editfollower.models import MODELS
from editfollower.training.run_dir import read_log

#: Architectures of the benchmark, in table order.
MODEL_NAMES: tuple[str, ...] = tuple(ARCHITECTURES)
#: Share of the time left that goes to training; the rest covers windows and evaluation.
BUDGET_FRACTION = 0.9
#: Seconds per training epoch of (architecture, Edit_) on the bundled FHWA events (about 1600 training windows,
#: default settings: five extra psi requests for Edit_), medians of the 5-seed benchmark's epochs, two processes
#: of one thread on a 2-core machine (the pipeline's setting): the prior by which the budget is shared out.
EPOCH_SECONDS: dict[tuple[str, bool], float] = {
    ("idm", False): 0.8,
    ("idm", True): 1.0,  # Edit_IDM: measured side by side with IDM
    ("lstm", False): 1.6,
    ("lstm", True): 5.7,
    ("lstm_idm", False): 1.6,
    ("lstm_idm", True): 5.7,
    ("transformer", False): 10.4,
    ("transformer", True): 48.0,
}


@dataclass(frozen=True)
class RunSpec:
    """One training run of the benchmark: an architecture, a psi metric (None: the baseline) and a seed."""

    name: str
    metric: str | None
    seed: int

    @property
    def conditioned(self) -> bool:
        """True for an ``Edit_`` model."""
        return self.metric is not None

    @property
    def run_id(self) -> str:
        """``seed0/lstm`` or ``seed0/edit_lstm_headway``: the run's directory under ``OUT/runs``."""
        return run_id(self.name, self.metric, self.seed)

    @property
    def label(self) -> str:
        """``Edit_LSTM_IDM (headway)`` or ``LSTM_IDM``."""
        return run_label(self.name, self.metric)


def check_names(models: Sequence[str], metrics: Sequence[str]) -> None:
    """Refuse unknown architectures or psi metrics with one message listing the valid ones."""
    unknown = [m for m in models if m not in MODELS]
    if unknown:
        raise EditFollowerError(f"unknown model {unknown[0]!r}; models: {', '.join(MODELS)}")
    unknown = [m for m in metrics if m not in METRICS]
    if unknown:
        raise EditFollowerError(f"unknown psi metric {unknown[0]!r}; metrics: {', '.join(METRICS)}")


def plan_runs(models: Sequence[str], metrics: Sequence[str], seeds: int, first_seed: int = 0) -> list[RunSpec]:
    """Every run, seed by seed (``first_seed`` ... ``first_seed + seeds - 1``): the baselines (table order), then
    the Edit_ models metric by metric."""
    check_names(models, metrics)
    if seeds < 1:
        raise EditFollowerError(f"--seeds must be at least 1, got {seeds}")
    ordered = [m for m in MODEL_NAMES if m in models] + [m for m in models if m not in MODEL_NAMES]
    runs = []
    for seed in range(first_seed, first_seed + seeds):
        runs += [RunSpec(name, None, seed) for name in ordered]
        for metric in [m for m in METRICS if m in metrics]:
            runs += [RunSpec(name, metric, seed) for name in ordered]
    return runs


def shard_runs(runs: Sequence[RunSpec], shards: int) -> list[list[RunSpec]]:
    """``runs`` split into ``shards`` shares of about equal expected training time, each in plan order.

    Longest first: each run, dearest first by its :data:`EPOCH_SECONDS` prior, goes to the share with the least
    so far (ties: the lower index). Priors only, not this directory's measurements, so that every process of a
    sharded benchmark computes the same shares. A round robin over the plan put every dear ``Edit_`` run of the
    main job on one worker.
    """
    fallback = max(EPOCH_SECONDS.values())
    cost = [EPOCH_SECONDS.get((r.name, r.conditioned), fallback) for r in runs]
    loads = [0.0] * shards
    shares: list[list[int]] = [[] for _ in range(shards)]
    for i in sorted(range(len(runs)), key=lambda i: -cost[i]):  # stable: plan order among equal costs
        lightest = min(range(shards), key=lambda s: (loads[s], s))
        shares[lightest].append(i)
        loads[lightest] += cost[i]
    return [[runs[i] for i in sorted(share)] for share in shares]


def epoch_costs(out: str | Path) -> Callable[[str, bool], float]:
    """``cost(name, conditioned)``: seconds per epoch, measured (mean of the ``seconds`` column of every
    ``log.csv`` under ``out/runs`` of that kind) or, for a kind not yet measured, its prior scaled by the median
    measured/prior ratio of the kinds that are (1 when none is)."""
    samples: dict[tuple[str, bool], list[float]] = {}
    for log_path in Path(out).glob("runs/seed*/*/log.csv"):
        spec = log_path.parent / "run.json"
        try:
            model = load_run_config(json.loads(spec.read_text()), spec).model
        except (OSError, ValueError):
            continue  # a run being written or foreign files: no measurement
        seconds = [row["seconds"] for row in read_log(log_path) if math.isfinite(row["seconds"])]
        samples.setdefault((model.name, model.conditioned), []).extend(seconds)
    measured = {kind: float(np.mean(v)) for kind, v in samples.items() if v}
    ratios = [measured[k] / EPOCH_SECONDS[k] for k in measured if k in EPOCH_SECONDS]
    scale = float(np.median(ratios)) if ratios else 1.0
    fallback = max(EPOCH_SECONDS.values())

    def cost(name: str, conditioned: bool) -> float:
        kind = (name, conditioned)
        return measured.get(kind, EPOCH_SECONDS.get(kind, fallback) * scale)

    return cost


def water_level(needs: Sequence[float], budget: float) -> float:
    """The cap c with ``sum(min(need, c)) == budget`` (infinity when every need fits), in the units of both."""
    if sum(needs) <= budget:
        return math.inf
    ordered = sorted(needs)
    spent = 0.0
    for i, need in enumerate(ordered):
        level = (budget - spent) / (len(ordered) - i)  # share left for each run not yet capped
        if need >= level:
            return level
        spent += need
    return ordered[-1]


def budget_share(
    out: Path, spec: RunSpec, pending: Sequence[RunSpec], epochs: int, seconds_left: float
) -> float | None:
    """The training budget [min] of ``spec`` by water-filling ``seconds_left`` over the ``pending`` runs (see the
    module docstring); None when the run's every epoch fits."""
    cost = epoch_costs(out)
    needs = [epochs * cost(p.name, p.conditioned) for p in pending]
    cap = water_level(needs, BUDGET_FRACTION * max(seconds_left, 0.0))
    epoch = cost(spec.name, spec.conditioned)
    if epochs * epoch <= cap:
        return None
    return max(cap - epoch, cap / 2, 1e-3) / 60  # capped: less one epoch (the overshoot), at least one or two
