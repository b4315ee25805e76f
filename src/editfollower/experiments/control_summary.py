"""The per-model numbers of a controllability run, as ``summary.md``, the terminal and the report show them.

One definition of their columns, labels, formatting and explanation, used when the run writes its files
(:func:`editfollower.experiments.controllability.write_outputs`) and when the report reads them back from
``controllability.json`` (:func:`read_control_summary`). The module needs no torch.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from editfollower.core.errors import DataError
from editfollower.experiments.jsonfiles import read_json
from editfollower.experiments.table_format import TextTable, text_table_markdown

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


def summary_cell(value: Any, key: str = "") -> str:
    """One number of :data:`SUMMARY_COLUMNS` as text: 3 significant digits, ``yes``/``no`` for
    ``time_gap_monotone``, ``-`` where there is none (None or NaN)."""
    if key == "time_gap_monotone":
        return "-" if value is None or value != value else ("yes" if value else "no")
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, float):
        return f"{value:.3g}"
    return str(value)


def factor_text(factors: Sequence[float]) -> str:
    """``0.5, 0.75, 1``: the psi factors as the captions and tables list them."""
    return ", ".join(f"{f:g}" for f in factors)


@dataclass(frozen=True)
class ControlSummary:
    """The per-model numbers of one controllability run.

    Attributes:
        factors: (K,) the psi multipliers. split: the evaluation split. rows: per model, its label and its
            numbers keyed by :data:`SUMMARY_COLUMNS` (others ignored).
    """

    factors: tuple[float, ...]
    split: str
    rows: tuple[tuple[str, Mapping[str, Any]], ...]

    @property
    def title(self) -> str:
        """The heading of ``summary.md``."""
        return f"Controllability of the psi knob ({self.split} split)"

    def explanation(self) -> str:
        """What the numbers mean, in one paragraph."""
        f = self.factors
        return (
            "Each event's factor-1 psi (the model's training anchor: the calibrated psi of the event's history, or "
            f"the recorded psi for the paper's recipe) multiplied by {factor_text(f)}; the horizon generated in closed "
            "loop at each. "
            "Spearman: per event, rank correlation of factor and behaved psi (1: behaved psi rises with every step of "
            "the request), averaged over events; wrong way: share of events with a negative one; flat: behaved psi "
            "equal at all factors; ratio: mean behaved psi at the largest over the smallest factor (a perfect knob "
            f"gives {max(f) / min(f):.3g}); time gaps: mean over events."
        )

    def table(self) -> TextTable:
        """One row per model: its label, then :data:`SUMMARY_COLUMNS` (right-aligned)."""
        keys = list(SUMMARY_COLUMNS)
        rows = tuple((label, *(summary_cell(numbers.get(k), k) for k in keys)) for label, numbers in self.rows)
        header = ("model", *SUMMARY_COLUMNS.values())
        return TextTable(header, rows, (None,) + ("right",) * len(keys))

    def markdown(self) -> str:
        """``summary.md``: the title, the explanation and the table."""
        return f"# {self.title}\n\n{self.explanation()}\n\n{text_table_markdown(self.table())}\n"


def read_control_summary(path: str | Path) -> ControlSummary:
    """The summary of a ``controllability.json`` written by the controllability run.

    Raises:
        DataError: naming the file, when it cannot be read or lacks the factors, split or models.
    """
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, dict):
        raise DataError(f"must hold a JSON object, not {type(data).__name__}", path)
    factors, split, models = data.get("factors"), data.get("split"), data.get("models")
    if not isinstance(factors, list) or len(factors) < 2 or not all(_is_number(f) and f > 0 for f in factors):
        raise DataError("'factors' must be a list of at least two positive numbers", path)
    if not isinstance(split, str) or not isinstance(models, list):
        raise DataError("needs a 'split' and a list of 'models'", path)
    for i, model in enumerate(models):
        if not isinstance(model, dict) or not isinstance(model.get("model"), str):
            raise DataError(f"model {i} needs a 'model' label", path)
        if not isinstance(model.get("summary"), dict):
            raise DataError(f"model {i} needs a 'summary' object", path)
    rows = tuple((m["model"], m["summary"]) for m in models)
    return ControlSummary(tuple(float(f) for f in factors), split, rows)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)
