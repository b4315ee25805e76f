"""The benchmark's tables from per-run results, as :class:`~editfollower.experiments.table_format.Table` objects
(written as
Markdown, CSV and LaTeX by :mod:`editfollower.experiments.table_format`, whose names are importable from here too).

Layout (the EditFollower paper's Table 2, extended): a block "Baseline Models" (IDM, LSTM, LSTM_IDM,
Transformer), then one block per psi metric, "Speed-based Courtesy", "Acceleration-based Courtesy",
"Jerk-based Courtesy" and ours, "Headway-based Courtesy", holding that metric's ``Edit_`` models (``Edit_IDM``
first). Each cell is the mean +- sample standard deviation over split seeds (the mean alone with one seed); the
best mean of each block and column is in bold (lower is better for errors, higher for correlations), when the
block has at least two values to compare. ``/`` marks a figure that does not apply, ``-`` one that could not be
computed (for example a correlation of a constant).

Where the paper prints ``/`` for the courtesy of a baseline, each metric block here also carries the baselines
as reference rows, ``LSTM (baseline)`` etc., with the courtesy figures of their rollouts against that metric's
recorded psi (docs/design.md: the leader's motion alone explains part of the correlation); the reference rows take
part in the bold comparison, so a conditioned model that does no better than its baseline is visible at once.

The second table holds the safety figures, the leak-free accuracy (``Edit_`` models asked for the training
median psi, and asked for the psi of each event's recorded history; a baseline's ordinary figures, since it
never sees psi) and the controllability figures.

The third, :func:`equal_request_table`, judges every ``Edit_`` model against ``Edit_IDM`` (IDM whose parameters
follow the request, :mod:`editfollower.models.idm`) at the same request: per metric block, the ratio of the
model's spacing MSE to Edit_IDM's of the same metric and split seed, for each request row (the recorded psi, psi
at the training median, psi from the history), next to the ratio to plain IDM's. Below 1 the model beats it.

The fourth, :func:`training_table`, says what training cost: epochs run, the kept epoch and the minutes, and for
``Edit_`` models the first epoch whose validation sweep met the knob and comfort aims and the minutes to it.

The input is a list of *records*, flat dicts of one run each (see
:func:`editfollower.experiments.evaluate.flatten_evaluation`): ``name``, ``conditioned``, ``metric``, ``seed``
and the figures. :func:`benchmark_tables` builds the tables from them: the benchmark's files and the report
render these same :class:`Table` objects.

Column titles are the evaluation's labels of its figures (:data:`editfollower.core.names.FIGURES`), model names the
display names (:func:`editfollower.core.names.display_name`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from editfollower.core.names import ARCHITECTURES, CONTROL_FIGURES, FIGURES, display_name
from editfollower.evaluation.knob import knob_aims_text, knob_misses, seed_means
from editfollower.experiments.table_format import (
    MISSING,
    NOT_APPLICABLE,
    Block,
    Cell,
    Column,
    Row,
    Table,
    TextTable,
    best_rows,
    cell_text,
    format_number,
    latex_escape,
    text_table_markdown,
    to_csv,
    to_latex,
    to_markdown,
    write_table,
)

# the Table type and its formats are table_format's; they are importable from here too, as they always were
__all__ = [
    "ACCURACY_COLUMNS",
    "ARCHITECTURES",
    "BASELINE_BLOCK",
    "EQUAL_REQUEST_COLUMNS",
    "METRIC_BLOCKS",
    "MISSING",
    "NOT_APPLICABLE",
    "REQUEST_ROWS",
    "SAFETY_COLUMNS",
    "TRAINING_COLUMNS",
    "Block",
    "Cell",
    "Column",
    "Row",
    "Table",
    "TextTable",
    "accuracy_table",
    "benchmark_tables",
    "best_rows",
    "cell_text",
    "equal_request_table",
    "format_number",
    "knob_notes",
    "latex_escape",
    "leak_notes",
    "protocol_caption",
    "safety_table",
    "text_table_markdown",
    "to_csv",
    "to_latex",
    "to_markdown",
    "training_table",
    "write_table",
]

BASELINE_BLOCK = "Baseline Models"
#: psi metric -> block title, in table order (ours, headway, last).
METRIC_BLOCKS: dict[str, str] = {
    "speed": "Speed-based Courtesy",
    "acceleration": "Acceleration-based Courtesy",
    "jerk": "Jerk-based Courtesy",
    "headway": "Headway-based Courtesy",
}

#: The paper's four columns, titled as the evaluation labels its figures (:data:`editfollower.core.names.FIGURES`).
ACCURACY_COLUMNS: tuple[Column, ...] = (
    Column("spacing_mse", FIGURES["spacing_mse"], "lower"),
    Column("speed_mse", FIGURES["speed_mse"], "lower"),
    Column("courtesy_mse", FIGURES["courtesy_mse"], "lower"),
    Column("courtesy_correlation", FIGURES["courtesy_correlation"], "higher"),
)

SAFETY_COLUMNS: tuple[Column, ...] = (
    Column("collision_rate", FIGURES["collision_rate"], "lower"),
    Column("min_ttc_s", FIGURES["min_ttc_s"], "higher"),
    Column("time_gap_mean_s", FIGURES["time_gap_mean_s"]),
    Column("time_gap_p5_s", FIGURES["time_gap_p5_s"]),
    Column("rms_jerk", FIGURES["rms_jerk"], "lower"),
    Column("leak_free_spacing_mse", f"Leak-free {FIGURES['spacing_mse']}", "lower"),
    Column("leak_free_speed_mse", f"Leak-free {FIGURES['speed_mse']}", "lower"),
    Column("history_spacing_mse", f"History-psi {FIGURES['spacing_mse']}", "lower"),
    Column("sweep_spearman", CONTROL_FIGURES["sweep_spearman"], "higher"),
    Column("wrong_way_fraction", CONTROL_FIGURES["wrong_way_fraction"], "lower"),
    Column("behaved_ratio", CONTROL_FIGURES["behaved_ratio"], "higher"),
    Column("time_gap_change_s", CONTROL_FIGURES["time_gap_change_s"]),
)


#: The request rows of an evaluation: (column key suffix, title words, the record key of its spacing MSE).
REQUEST_ROWS: tuple[tuple[str, str, str], ...] = (
    ("recorded", "recorded psi", "spacing_mse"),
    ("median", "median psi", "median_spacing_mse"),
    ("history", "history psi", "history_spacing_mse"),
)
#: Spacing MSE ratios at equal requests: to Edit_IDM's (same metric, request row and seed), then to plain IDM's.
EQUAL_REQUEST_COLUMNS: tuple[Column, ...] = tuple(
    Column(f"vs_{ref}_{row}", f"vs {title}, {words}", "lower")
    for ref, title in (("edit_idm", "Edit_IDM"), ("idm", "IDM"))
    for row, words, _ in REQUEST_ROWS
)


#: What a record without a ``protocol`` scored: it was evaluated before the option, on the first window only.
LEGACY_PROTOCOL = "each event's first window (the paper's protocol)"


# --- the paper's two tables from run records -------------------------------------------------------------------


def _select(records: Sequence[Mapping[str, Any]], name: str, metric: str | None) -> list[Mapping[str, Any]]:
    """Records of one model: a baseline (``metric`` None) or the Edit_ model of ``metric``."""
    if metric is None:
        return [r for r in records if r["name"] == name and not r["conditioned"]]
    return [r for r in records if r["name"] == name and r["conditioned"] and r["metric"] == metric]


def _cells(
    runs: Sequence[Mapping[str, Any]], columns: Sequence[Column], source: Callable[[str], str | None]
) -> dict[str, Cell | None]:
    """A Cell per column from the record key ``source(column.key)`` (None: the column does not apply)."""
    cells: dict[str, Cell | None] = {}
    for column in columns:
        key = source(column.key)
        cells[column.key] = None if key is None else Cell.of(run.get(key) for run in runs)
    return cells


def _architectures(records: Sequence[Mapping[str, Any]]) -> list[str]:
    present = {r["name"] for r in records}
    return [a for a in ARCHITECTURES if a in present] + sorted(present - set(ARCHITECTURES))


def _metrics(records: Sequence[Mapping[str, Any]]) -> list[str]:
    present = {r["metric"] for r in records if r["conditioned"]}
    return [m for m in METRIC_BLOCKS if m in present] + sorted(present - set(METRIC_BLOCKS))


def _seeds(records: Sequence[Mapping[str, Any]]) -> int:
    return len({r["seed"] for r in records})


def accuracy_table(records: Sequence[Mapping[str, Any]], baseline_references: bool = True) -> Table:
    """The paper's table: Spacing MSE, Speed MSE, Courtesy MSE, Courtesy Metric Correlation per block.

    Edit_ rows use the recorded psi (the paper's protocol; see :func:`safety_table` for the leak-free figures).
    ``baseline_references`` adds each baseline's courtesy figures to every metric block.
    """
    columns = ACCURACY_COLUMNS
    blocks = []
    architectures = _architectures(records)
    baseline_rows = []
    for name in architectures:
        runs = _select(records, name, None)
        if runs:
            source = lambda k: k if k in ("spacing_mse", "speed_mse") else None  # noqa: E731
            baseline_rows.append(Row(display_name(name, False), _cells(runs, columns, source)))
    if baseline_rows:
        blocks.append(Block(BASELINE_BLOCK, baseline_rows))
    for metric in _metrics(records):
        rows = []
        for name in architectures:
            runs = _select(records, name, metric)
            if runs:
                rows.append(Row(display_name(name, True), _cells(runs, columns, lambda k: k)))
        if baseline_references:
            for name in architectures:
                runs = _select(records, name, None)
                if runs:
                    source = lambda k, m=metric: f"{k}_{m}" if k.startswith("courtesy") else None  # noqa: E731
                    rows.append(Row(f"{display_name(name, False)} (baseline)", _cells(runs, columns, source)))
        blocks.append(Block(METRIC_BLOCKS.get(metric, f"{metric}-based Courtesy"), rows))
    seeds = _seeds(records)
    caption = (
        f"Accuracy on the test split, mean ± sd over {seeds} grouped split seeds; Edit_ models with the recorded "
        "psi (see the leak-free columns of the second table)"
    )
    return Table(with_protocol(caption, records), columns, blocks, notes=leak_notes(records))


def safety_table(records: Sequence[Mapping[str, Any]]) -> Table:
    """Safety, leak-free accuracy and controllability per model (same blocks as :func:`accuracy_table`)."""
    columns = SAFETY_COLUMNS
    control_keys = {"sweep_spearman", "wrong_way_fraction", "behaved_ratio", "time_gap_change_s"}
    architectures = _architectures(records)
    blocks = []

    def baseline_source(key: str) -> str | None:
        if key in control_keys:
            return None
        # a baseline never sees psi: its own figures are leak-free
        return key.removeprefix("leak_free_").removeprefix("history_")

    def edit_source(key: str) -> str | None:
        return key.replace("leak_free_", "median_") if key.startswith("leak_free_") else key

    rows = [
        Row(display_name(name, False), _cells(runs, columns, baseline_source))
        for name in architectures
        if (runs := _select(records, name, None))
    ]
    if rows:
        blocks.append(Block(BASELINE_BLOCK, rows))
    for metric in _metrics(records):
        rows = [
            Row(display_name(name, True), _cells(runs, columns, edit_source))
            for name in architectures
            if (runs := _select(records, name, metric))
        ]
        blocks.append(Block(METRIC_BLOCKS.get(metric, f"{metric}-based Courtesy"), rows))
    caption = (
        f"Safety, leak-free accuracy (Edit_ models asked for the training median psi, or for the psi of each "
        f"event's recorded history) and controllability "
        f"(psi x 0.5 ... 1.5), test split, mean ± sd over {_seeds(records)} grouped split seeds"
    )
    return Table(with_protocol(caption, records), columns, blocks, notes=knob_notes(records))


def _knob_misses(runs: Sequence[Mapping[str, Any]], metric: str) -> list[str]:
    """The knob aims one Edit_ model misses on its mean over seeds, as text (empty when it meets them all)."""
    return knob_misses(seed_means(runs), metric, format_number)


def knob_notes(records: Sequence[Mapping[str, Any]]) -> list[str]:
    """Which Edit_ models' knobs work (judged by :func:`~editfollower.evaluation.knob.knob_misses` on the means over
    seeds),
    and for each one that does not, what it misses and whether the time budget cut its training."""
    met, notes = [], []
    for metric in _metrics(records):
        for name in _architectures(records):
            runs = _select(records, name, metric)
            if not runs:
                continue
            label = f"{display_name(name, True)} ({metric})"
            misses = _knob_misses(runs, metric)
            if not misses:
                met.append(label)
                continue
            cut = [r for r in runs if r.get("train_stop_reason") == "budget"]
            note = f"{label} misses the knob aims: {'; '.join(misses)}."
            if cut:
                epochs = sorted({int(r["train_epochs_run"]) for r in cut if r.get("train_epochs_run") is not None})
                runs_text = f"{len(cut)} of {len(runs)} runs" if len(runs) > 1 else "its run"
                if epochs:
                    span = str(epochs[0]) if len(epochs) == 1 else f"{epochs[0]}-{epochs[-1]}"
                    runs_text += f" after {span} epoch{'' if epochs == [1] else 's'}"
                note += f" The time budget stopped {runs_text}: a larger --budget-minutes trains it further."
            notes.append(note)
    total = len(met) + len(notes)
    if total:
        aims = knob_aims_text()
        summary = f"The knob works (means over seeds: {aims}) for {len(met)} of {total} Edit_ models"
        notes.insert(0, summary + (f": {', '.join(met)}." if met else "."))
    return notes


def leak_notes(records: Sequence[Mapping[str, Any]]) -> list[str]:
    """Plain findings on the leak: Edit_ models that beat their baseline's spacing MSE only with the recorded
    psi, and learned models that do not beat IDM leak-free (means over seeds)."""

    def mean(runs: Sequence[Mapping[str, Any]], key: str) -> float:
        return Cell.of(r.get(key) for r in runs).mean

    notes = []
    idm = mean(_select(records, "idm", None), "spacing_mse")
    for name in _architectures(records):
        base_runs = _select(records, name, None)
        base = mean(base_runs, "spacing_mse") if base_runs else float("nan")
        if name != "idm" and base_runs and math.isfinite(idm) and math.isfinite(base) and base >= idm:
            notes.append(f"{display_name(name, False)} does not beat IDM on spacing MSE ({base:.3g} vs {idm:.3g} m^2).")
        for metric in _metrics(records):
            runs = _select(records, name, metric)
            if not runs:
                continue
            recorded, leak_free = mean(runs, "spacing_mse"), mean(runs, "median_spacing_mse")
            history = mean(runs, "history_spacing_mse")
            label = f"{display_name(name, True)} ({metric})"
            figures = (
                f"spacing MSE {recorded:.3g} with the recorded psi, {leak_free:.3g} with psi at the median"
                + (f", {history:.3g} with psi from the history" if math.isfinite(history) else "")
                + f", baseline {base:.3g} m^2"
            )
            if math.isfinite(base) and recorded < base <= leak_free:
                if math.isfinite(history) and history < base:
                    notes.append(f"{label} beats its baseline leak-free only with psi from the history: {figures}.")
                else:
                    notes.append(f"{label} gains only through the leak: {figures}.")
            if math.isfinite(idm) and math.isfinite(leak_free) and leak_free >= idm:
                notes.append(f"{label} does not beat IDM leak-free ({leak_free:.3g} vs {idm:.3g} m^2).")
    return notes


def _by_seed(runs: Sequence[Mapping[str, Any]], key: str) -> dict[Any, float]:
    """Split seed -> the finite value of ``key`` (a seed's first record that has one)."""
    out: dict[Any, float] = {}
    for run in runs:
        value = run.get(key)
        if run["seed"] not in out and value is not None and math.isfinite(value):
            out[run["seed"]] = float(value)
    return out


def _ratios(runs: Sequence[Mapping[str, Any]], key: str, reference: Mapping[Any, float]) -> Cell:
    """The ratios of ``key`` to ``reference`` of the same seed, over the seeds both have (a zero reference gives
    none)."""
    own = _by_seed(runs, key)
    return Cell.of(own[s] / reference[s] for s in own if s in reference and reference[s] > 0)


def _equal_request_cells(
    runs: Sequence[Mapping[str, Any]], edit_idm: Sequence[Mapping[str, Any]] | None, idm: Mapping[Any, float]
) -> dict[str, Cell | None]:
    """The cells of :data:`EQUAL_REQUEST_COLUMNS` of one Edit_ model; ``edit_idm`` None: the row is Edit_IDM's own
    (``/`` against itself)."""
    cells: dict[str, Cell | None] = {}
    for row, _, key in REQUEST_ROWS:
        cells[f"vs_edit_idm_{row}"] = None if edit_idm is None else _ratios(runs, key, _by_seed(edit_idm, key))
        cells[f"vs_idm_{row}"] = _ratios(runs, key, idm)
    return cells


def equal_request_table(records: Sequence[Mapping[str, Any]]) -> Table | None:
    """Every Edit_ model against Edit_IDM and plain IDM at the same request: ratios of spacing MSE, per metric
    block, paired by split seed (None when the records hold no Edit_ model, or neither IDM nor any Edit_IDM).

    Each ratio is the model's spacing MSE over the reference's for the same split seed (and, for Edit_IDM, the
    same metric and request row: recorded psi, psi at the training median, psi from the history), then the mean
    +- sd over seeds; plain IDM sees no psi, so its one spacing MSE is the reference of every row.
    """
    idm = _by_seed(_select(records, "idm", None), "spacing_mse")
    metrics = _metrics(records)
    if not metrics or not (idm or any(_select(records, "idm", m) for m in metrics)):
        return None
    blocks, notes = [], []
    for metric in metrics:
        edit_idm = _select(records, "idm", metric)
        rows = []
        for name in _architectures(records):
            runs = _select(records, name, metric)
            if not runs:
                continue
            reference = None if name == "idm" else edit_idm
            cells = _equal_request_cells(runs, reference, idm)
            rows.append(Row(display_name(name, True), cells))
            if reference is not None:
                notes += _equal_request_notes(f"{display_name(name, True)} ({metric})", cells, bool(edit_idm))
        blocks.append(Block(METRIC_BLOCKS.get(metric, f"{metric}-based Courtesy"), rows))
    caption = (
        "Spacing MSE at equal requests: each Edit_ model's over Edit_IDM's (same metric, request and split seed) "
        f"and over IDM's, test split, mean ± sd over {_seeds(records)} grouped split seeds; below 1 beats it"
    )
    return Table(with_protocol(caption, records), EQUAL_REQUEST_COLUMNS, blocks, notes=notes)


def _equal_request_notes(label: str, cells: Mapping[str, Cell | None], has_edit_idm: bool) -> list[str]:
    """What one Edit_ model's row says against Edit_IDM: no reference run, or the request rows where it does not
    beat Edit_IDM (ratio >= 1)."""
    if not has_edit_idm:
        return [f"{label}: no Edit_IDM run of this metric to compare with."]
    behind = [
        f"{words} {format_number(cell.mean)}"
        for row, words, _ in REQUEST_ROWS
        if (cell := cells[f"vs_edit_idm_{row}"]) is not None and cell.n and cell.mean >= 1
    ]
    return [f"{label} does not beat Edit_IDM at the same request: ratio {', '.join(behind)}."] if behind else []


#: The training table's columns: record keys (times in minutes, from the records' seconds) and titles.
TRAINING_COLUMNS: tuple[Column, ...] = (
    Column("train_epochs_run", "Epochs run"),
    Column("train_best_epoch", "Kept epoch"),
    Column("train_aims_epoch", "First epoch meeting the aims (validation)", "lower"),
    Column("train_aims_minutes", "Minutes to the aims", "lower"),
    Column("train_minutes", "Training minutes", "lower"),
)


def training_table(records: Sequence[Mapping[str, Any]]) -> Table:
    """What training cost per model (same blocks as :func:`accuracy_table`): epochs run, the kept epoch and the
    training minutes, and for Edit_ models the first epoch whose validation sweep met the knob and comfort aims
    (the records' ``train_aims_epoch``) and the minutes of training through it, means over the seeds whose run
    met them; a note names the models with a seed that never did."""

    def minutes(record: Mapping[str, Any]) -> dict[str, Any]:
        per_minute = {
            f"{k}_minutes": (v / 60 if (v := record.get(f"{k}_seconds")) is not None else None)
            for k in ("train", "train_aims")
        }
        return {**record, **per_minute}

    timed = [minutes(r) for r in records]
    edit_only = {"train_aims_epoch", "train_aims_minutes"}
    architectures = _architectures(timed)
    blocks, notes = [], []
    rows = [
        Row(display_name(name, False), _cells(runs, TRAINING_COLUMNS, lambda k: None if k in edit_only else k))
        for name in architectures
        if (runs := _select(timed, name, None))
    ]
    if rows:
        blocks.append(Block(BASELINE_BLOCK, rows))
    for metric in _metrics(timed):
        rows = []
        for name in architectures:
            if runs := _select(timed, name, metric):
                rows.append(Row(display_name(name, True), _cells(runs, TRAINING_COLUMNS, lambda k: k)))
                # records written before the log was read hold no train_aims_epoch key: they say nothing
                never = sum("train_aims_epoch" in r and r["train_aims_epoch"] is None for r in runs)
                label = f"{display_name(name, True)} ({metric})"
                if never and never == len(runs):
                    notes.append(f"{label} never met the aims on validation (0 of {never} runs).")
                elif never:
                    notes.append(
                        f"{label}: {never} of {len(runs)} runs never met the aims on validation; the first-epoch "
                        "and minutes columns are the mean of the others."
                    )
        blocks.append(Block(METRIC_BLOCKS.get(metric, f"{metric}-based Courtesy"), rows))
    caption = (
        f"Training, mean ± sd over {_seeds(records)} grouped split seeds: epochs, the kept epoch, the first epoch "
        "whose validation sweep met the knob and comfort aims and the training minutes through it (a warm-started "
        "Edit_ run's minutes are its own, after its baseline's)"
    )
    return Table(with_protocol(caption, records), TRAINING_COLUMNS, blocks, notes=notes)


def protocol_caption(records: Sequence[Mapping[str, Any]]) -> str:
    """The caption sentence naming which windows of each event the records' figures score (their ``protocol``,
    :func:`~editfollower.experiments.evaluate.flatten_evaluation`; a record without one scored the first)."""
    texts = sorted({str(r.get("protocol") or LEGACY_PROTOCOL) for r in records}) or [LEGACY_PROTOCOL]
    return f"Windows scored: {' and '.join(texts)}."


def with_protocol(caption: str, records: Sequence[Mapping[str, Any]]) -> str:
    """``caption`` ended by :func:`protocol_caption`: every table says which windows its figures score."""
    return f"{caption.rstrip('.')}. {protocol_caption(records)}"


def benchmark_tables(records: Sequence[Mapping[str, Any]]) -> dict[str, Table]:
    """The tables of the benchmark from its records, by name, in the order they are shown: ``accuracy``
    (:func:`accuracy_table`), ``safety`` (:func:`safety_table`), when the records hold an Edit_ model and
    a reference to judge it by ``equal_requests`` (:func:`equal_request_table`), and ``training``
    (:func:`training_table`)."""
    tables = {"accuracy": accuracy_table(records), "safety": safety_table(records)}
    equal = equal_request_table(records)
    if equal is not None:
        tables["equal_requests"] = equal
    tables["training"] = training_table(records)
    return tables
