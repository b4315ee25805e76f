"""What training cost, from the runs' logs: the first epoch whose validation sweep met the aims (``aims_reached``
on ``log.csv``), and the benchmark's training table of hand-made records."""

from __future__ import annotations

import math

import pytest

from editfollower.experiments.tables import to_markdown, training_table
from editfollower.training.run_dir import LOG_COLUMNS, aims_reached, read_log, write_log

NAN = math.nan


def _rows(shortfalls: list[tuple[float, float]], seconds: list[float]) -> list[dict[str, float]]:
    return [
        {"epoch": i + 1, "val_knob_shortfall": knob, "val_comfort_shortfall": comfort, "seconds": s}
        for i, ((knob, comfort), s) in enumerate(zip(shortfalls, seconds, strict=True))
    ]


def test_the_aims_are_reached_at_the_first_epoch_with_no_knob_and_no_comfort_shortfall(tmp_path):
    # epoch 2 meets the knob aims but not comfort; epoch 3 meets both; epoch 4 falls back
    rows = _rows([(0.3, 0.0), (0.0, 0.1), (0.0, 0.0), (0.2, 0.0)], [10.0, 20.0, 30.0, 40.0])
    write_log(tmp_path / "log.csv", rows)
    log = read_log(tmp_path / "log.csv")
    assert [row["epoch"] for row in log] == [1, 2, 3, 4] and set(log[0]) == set(LOG_COLUMNS)
    assert math.isnan(log[0]["val_total"])  # a column the rows did not fill reads as NaN
    assert aims_reached(log) == (3, pytest.approx(60.0))
    baseline = _rows([(NAN, NAN), (NAN, NAN)], [5.0, 5.0])  # a baseline never sweeps
    assert aims_reached(baseline) is None
    assert aims_reached(_rows([(0.1, 0.0)], [1.0])) is None


def test_a_missing_or_foreign_log_reads_as_no_epochs(tmp_path):
    assert read_log(tmp_path / "absent.csv") == []
    (tmp_path / "binary.csv").write_bytes(b"\xff\xfe\x00garbage")
    assert read_log(tmp_path / "binary.csv") == []
    (tmp_path / "other.csv").write_text("epoch,seconds\n1,oops\n")
    (row,) = read_log(tmp_path / "other.csv")
    assert row["epoch"] == 1 and math.isnan(row["seconds"]) and math.isnan(row["val_knob_shortfall"])


def _record(name: str, metric: str | None, seed: int, epochs: int, kept: int, seconds: float, **aims) -> dict:
    return {
        "name": name,
        "conditioned": metric is not None,
        "metric": metric,
        "seed": seed,
        "train_epochs_run": epochs,
        "train_best_epoch": kept,
        "train_seconds": seconds,
        **aims,
    }


def test_the_training_table_gives_epochs_and_minutes_to_the_aims_per_model():
    records = [
        _record("lstm", None, 0, 20, 10, 60.0),
        _record("lstm", None, 1, 30, 30, 180.0),
        _record("lstm", "headway", 0, 30, 28, 300.0, train_aims_epoch=4, train_aims_seconds=30.0),
        _record("lstm", "headway", 1, 30, 25, 420.0, train_aims_epoch=6, train_aims_seconds=90.0),
        _record("idm", "speed", 0, 12, 3, 6.0, train_aims_epoch=None, train_aims_seconds=None),
        _record("lstm", "speed", 0, 30, 20, 240.0, train_aims_epoch=None, train_aims_seconds=None),
        _record("lstm", "speed", 1, 30, 22, 240.0, train_aims_epoch=2, train_aims_seconds=12.0),
    ]
    table = training_table(records)
    lines = to_markdown(table).splitlines()
    assert lines[2] == (
        "| Model | Epochs run | Kept epoch | First epoch meeting the aims (validation) | Minutes to the aims "
        "| Training minutes |"
    )
    assert "| LSTM | 25 ± 7.1 | 20 ± 14 | / | / | 2 ± 1.4 |" in lines  # a baseline has no aims to meet
    assert "| Edit_LSTM | 30 ± 0 | 26.5 ± 2.1 | 5 ± 1.4 | 1 ± 0.71 | 6 ± 1.4 |" in lines
    assert "| Edit_IDM | 12 | 3 | - | - | **0.1** |" in lines
    assert "| Edit_LSTM | 30 ± 0 | 21 ± 1.4 | 2 | 0.2 | 4 ± 0 |"  # one seed met them in lines
    old = [{k: v for k, v in r.items() if not k.startswith("train_aims")} for r in records]
    assert training_table(old).notes == []  # records from before the logs were read: no aims figures, no notes
    assert table.notes == [
        "Edit_IDM (speed) never met the aims on validation (0 of 1 runs).",
        "Edit_LSTM (speed): 1 of 2 runs never met the aims on validation; the first-epoch and minutes columns "
        "are the mean of the others.",
    ]
