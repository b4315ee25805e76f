"""Edit_IDM in the benchmark tables: its rows sit with the other Edit_ models, and the equal-request table judges
every Edit_ model against it (same metric, request row and split seed) next to plain IDM, on hand-made
records."""

from __future__ import annotations

import csv
import io
import math

import pytest

from editfollower.experiments.tables import (
    EQUAL_REQUEST_COLUMNS,
    accuracy_table,
    benchmark_tables,
    best_rows,
    equal_request_table,
    safety_table,
    to_csv,
    to_latex,
    to_markdown,
)


def _record(name: str, metric: str | None, seed: int, recorded: float, median: float, history: float) -> dict:
    figures = {"spacing_mse": recorded, "median_spacing_mse": median, "history_spacing_mse": history}
    return {"name": name, "conditioned": metric is not None, "metric": metric, "seed": seed, **figures}


#: Two seeds of IDM, Edit_IDM (headway), Edit_LSTM (headway) and Edit_LSTM (speed, without an Edit_IDM).
RECORDS = [
    _record("idm", None, 0, 10.0, float("nan"), float("nan")),
    _record("idm", None, 1, 20.0, float("nan"), float("nan")),
    _record("idm", "headway", 0, 8.0, 10.0, 12.0),
    _record("idm", "headway", 1, 16.0, 20.0, 0.0),  # a zero reference gives no ratio
    _record("lstm", "headway", 0, 4.0, 12.0, 6.0),
    _record("lstm", "headway", 1, 8.0, 30.0, 9.0),
    _record("lstm", "speed", 0, 5.0, 15.0, 10.0),
    _record("lstm", "speed", 2, 6.0, 6.0, 6.0),  # no IDM of seed 2: left out of the IDM ratios
]


def test_equal_request_table_ratios_pair_seeds_and_request_rows():
    table = equal_request_table(RECORDS)
    assert table is not None and table.columns == EQUAL_REQUEST_COLUMNS
    assert [c.title for c in table.columns[:3]] == [
        "vs Edit_IDM, recorded psi",
        "vs Edit_IDM, median psi",
        "vs Edit_IDM, history psi",
    ]
    assert [b.title for b in table.blocks] == ["Speed-based Courtesy", "Headway-based Courtesy"]
    speed, headway = table.blocks
    assert [r.label for r in headway.rows] == ["Edit_IDM", "Edit_LSTM"]
    edit_idm, edit_lstm = (r.cells for r in headway.rows)
    assert edit_idm["vs_edit_idm_recorded"] is None  # not against itself
    assert edit_idm["vs_idm_recorded"].mean == 0.8 and edit_idm["vs_idm_recorded"].n == 2  # 8/10, 16/20
    assert edit_idm["vs_idm_median"].mean == 1.0  # plain IDM's one figure is the reference of every row
    assert edit_lstm["vs_edit_idm_recorded"].mean == 0.5  # 4/8, 8/16
    assert edit_lstm["vs_edit_idm_median"].mean == pytest.approx((1.2 + 1.5) / 2)
    assert edit_lstm["vs_edit_idm_median"].sd == pytest.approx(math.sqrt(0.045))
    history = edit_lstm["vs_edit_idm_history"]
    assert (history.mean, history.n) == (0.5, 1)  # seed 1's Edit_IDM history figure is 0: no ratio
    assert edit_lstm["vs_idm_median"].mean == pytest.approx((1.2 + 1.5) / 2)
    (lstm_speed,) = (r.cells for r in speed.rows)
    assert lstm_speed["vs_edit_idm_recorded"].n == 0  # no Edit_IDM of the speed metric: "-"
    assert lstm_speed["vs_idm_recorded"].mean == 0.5 and lstm_speed["vs_idm_recorded"].n == 1
    assert table.notes == [
        "Edit_LSTM (speed): no Edit_IDM run of this metric to compare with.",
        "Edit_LSTM (headway) does not beat Edit_IDM at the same request: ratio median psi 1.35.",
    ]
    best = best_rows(table)
    assert best[(1, "vs_idm_recorded")] == {1} and best[(1, "vs_idm_median")] == {0}  # 0.4 < 0.8, 1 < 1.35
    assert (1, "vs_edit_idm_recorded") not in best  # one value: nothing to compare


def test_equal_request_table_in_every_format_and_in_the_benchmark_tables():
    table = equal_request_table(RECORDS)
    lines = to_markdown(table).splitlines()
    assert lines[2].startswith("| Model | vs Edit_IDM, recorded psi | vs Edit_IDM, median psi |")
    # bold: the lower ratio to IDM of the block's two rows; a seed's zero figure of its own is a ratio of 0
    assert "| Edit_IDM | / | / | / | 0.8 ± 0 | **1 ± 0** | 0.6 ± 0.85 |" in lines
    assert "| Edit_LSTM | 0.5 ± 0 | 1.35 ± 0.21 | 0.5 | **0.4 ± 0** | 1.35 ± 0.21 | **0.525 ± 0.11** |" in lines
    assert "| Edit_LSTM | - | - | - | 0.5 | 1.5 | 1 |" in lines  # the speed block: no Edit_IDM
    rows = list(csv.DictReader(io.StringIO(to_csv(table))))
    assert [(r["block"], r["model"]) for r in rows] == [
        ("Speed-based Courtesy", "Edit_LSTM"),
        ("Headway-based Courtesy", "Edit_IDM"),
        ("Headway-based Courtesy", "Edit_LSTM"),
    ]
    assert rows[1]["vs Edit_IDM, recorded psi"] == "" and float(rows[2]["vs Edit_IDM, recorded psi"]) == 0.5
    assert r"Edit\_LSTM & 0.5 $\pm$ 0 & 1.35 $\pm$ 0.21 & 0.5" in to_latex(table)
    tables = benchmark_tables(RECORDS)
    assert list(tables) == ["accuracy", "safety", "equal_requests", "training"]
    assert to_markdown(tables["equal_requests"]) == to_markdown(table)


def test_edit_idm_rows_sit_with_the_other_edit_models():
    accuracy = accuracy_table(RECORDS)
    headway = next(b for b in accuracy.blocks if b.title == "Headway-based Courtesy")
    assert [r.label for r in headway.rows] == ["Edit_IDM", "Edit_LSTM", "IDM (baseline)"]
    assert headway.rows[0].cells["spacing_mse"].mean == 12.0
    assert [r.label for r in accuracy.blocks[0].rows] == ["IDM"]  # the baseline block keeps plain IDM only
    safety = safety_table(RECORDS)
    headway = next(b for b in safety.blocks if b.title == "Headway-based Courtesy")
    assert headway.rows[0].label == "Edit_IDM" and headway.rows[0].cells["leak_free_spacing_mse"].mean == 15.0
    assert any(note.startswith("Edit_IDM (headway) misses the knob aims") for note in safety.notes)


def test_no_equal_request_table_without_an_edit_model_or_a_reference():
    baselines = [r for r in RECORDS if not r["conditioned"]]
    assert equal_request_table(baselines) is None
    assert list(benchmark_tables(baselines)) == ["accuracy", "safety", "training"]
    no_reference = [r for r in RECORDS if r["name"] == "lstm"]
    assert equal_request_table(no_reference) is None
    only_edit_idm = [r for r in RECORDS if r["name"] == "idm" and r["conditioned"]]
    table = equal_request_table(only_edit_idm)
    assert table is not None and table.notes == [] and table.blocks[0].rows[0].cells["vs_idm_recorded"].n == 0
