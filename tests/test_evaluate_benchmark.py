"""Evaluation, the paper's tables and the benchmark: fields and strict JSON of an evaluation, table layout and
bold-best on hand-made numbers, an end-to-end benchmark that resumes, and the CLI's one-line errors."""

import csv
import dataclasses
import io
import json
import math
import os
import re
import socket
import subprocess
import sys
import threading
import time

import pytest
import torch

from editfollower.cli import main
from editfollower.config import RunConfig
from editfollower.core.discourtesy import METRICS
from editfollower.core.errors import EditFollowerError
from editfollower.data.split import split_events
from editfollower.data.store import write_events
from editfollower.data.windows import make_windows
from editfollower.evaluation.metrics import run, spacing_mse
from editfollower.experiments import benchmark, claims
from editfollower.experiments.benchmark import (
    EPOCH_SECONDS,
    combine_shards,
    epoch_costs,
    plan_runs,
    rebuild_tables,
    run_benchmark,
    water_level,
)
from editfollower.experiments.evaluate import (
    CONTROL_FIGURES,
    FIGURES,
    evaluate_checkpoint,
    flatten_evaluation,
    format_evaluation,
)
from editfollower.experiments.jsonfiles import write_json
from editfollower.experiments.records import read_results
from editfollower.experiments.tables import (
    Cell,
    accuracy_table,
    best_rows,
    knob_notes,
    safety_table,
    to_csv,
    to_latex,
    to_markdown,
)
from editfollower.models import ModelConfig
from editfollower.models.checkpoint import load_checkpoint
from editfollower.models.knob_branch import KNOB_BRANCH
from editfollower.presets import cell_preset, resolve
from editfollower.training.train import TrainConfig, train
from tests.helpers import make_event

#: The benchmark's explicit settings of a quick run, and the same with a small network.
TINY = {"train": {"epochs": 1, "batch_size": 16, "max_windows": 32, "patience": 1}}
TINY8 = {**TINY, "model": {"hidden": 8}}
TINY_CONFIG = TrainConfig(**TINY["train"])


def strict_json(text: str) -> dict:
    """Parse JSON, refusing NaN/Infinity (not JSON, though Python writes them by default)."""

    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def events():
    # 30 drivers (one group each), 16 s at 10 Hz: one 4 s + 11 s window per event, a few with a stride
    return [make_event(f"test/rec/{i}-x/0", follower=str(i), seed=i, n=170) for i in range(30)]


@pytest.fixture(scope="module")
def checkpoints(events, tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for key, config in {
        "idm": ModelConfig("idm"),
        "edit": ModelConfig("lstm_idm", conditioned=True, metric="headway", hidden=8),
    }.items():
        out[key] = train(RunConfig(config, TINY_CONFIG), events, root / key, progress=False).checkpoint
    return out


def test_evaluate_edit_model_has_every_field_and_strict_json(events, checkpoints, tmp_path):
    result = evaluate_checkpoint(checkpoints["edit"], events)
    test_events = split_events(events, 0)["test"]
    assert result["model"] == "Edit_LSTM_IDM" and result["metric"] == "headway"
    assert result["split"] == "test" and result["n_events"] == result["n_windows"] == len(test_events) > 0
    assert result["data"]["same_data"] is True
    for key in FIGURES:
        assert math.isfinite(result["recorded"][key]), key
        assert math.isfinite(result["psi_median"][key]) or key == "courtesy_correlation", key
    assert set(result["courtesy"]) == set(METRICS)
    assert result["courtesy"]["headway"]["mse"] == pytest.approx(result["recorded"]["courtesy_mse"])
    # the leak-free row asks for the training median, stored in the checkpoint
    assert result["psi_median"]["psi"] == pytest.approx(
        load_checkpoint(checkpoints["edit"]).normalization.psi_median["headway"]
    )
    # the second leak-free row asks for the psi of each event's history: mean(v / gap) over its 4 s
    history = result["psi_history"]
    assert all(math.isfinite(history[k]) for k in ("spacing_mse", "speed_mse", "collision_rate"))
    windows = make_windows(test_events)
    v, gap = windows.history[:, :, 2].double(), windows.history[:, :, 0].double()
    assert history["psi_mean"] == pytest.approx(float((v / gap).mean(1).mean()), rel=1e-5)
    # trained with the default, leak-free anchor: factor 1 asks for the calibrated history psi, and the sweep is
    # factors of it
    assert result["anchor"] == "history" and result["train_config"]["anchor"] == "history"
    anchor = result["psi_anchor"]
    assert all(math.isfinite(anchor[k]) for k in ("spacing_mse", "speed_mse", "collision_rate", "psi_mean"))
    calibration = load_checkpoint(checkpoints["edit"]).normalization.calibration("headway")
    assert anchor["calibrated"] and anchor["calibration"]["slope"] == calibration.slope
    expected = calibration.apply((v / gap).mean(1)).mean()  # every test follower moves: no median fallback
    assert anchor["psi_mean"] == pytest.approx(float(expected), rel=1e-5)
    control = result["controllability"]
    assert control["base"] == "history" and control["requested_psi_mean"][2] == pytest.approx(anchor["psi_mean"])
    assert set(CONTROL_FIGURES) <= set(control) and control["factors"] == [0.5, 0.75, 1.0, 1.25, 1.5]
    assert -1 <= control["sweep_spearman"] <= 1 and 0 <= control["wrong_way_fraction"] <= 1
    assert control["requested_psi_mean"][4] == pytest.approx(3 * control["requested_psi_mean"][0], rel=1e-5)
    path = write_json(tmp_path / "eval.json", result)
    loaded = strict_json(path.read_text())
    assert loaded["recorded"]["spacing_mse"] == pytest.approx(result["recorded"]["spacing_mse"])
    text = format_evaluation(result)
    assert "psi = median" in text and "Sweep Spearman" in text and "Courtesy Metric Correlation" in text
    assert "factor 1 (calibrated)" in text and "calibrated history psi x" in text
    record = flatten_evaluation(result)
    assert record["median_spacing_mse"] == result["psi_median"]["spacing_mse"]
    assert record["history_spacing_mse"] == history["spacing_mse"]
    assert record["anchor_spacing_mse"] == anchor["spacing_mse"] and record["anchor"] == "history"
    assert record["courtesy_correlation_speed"] == result["courtesy"]["speed"]["correlation"]


def test_evaluate_baseline_split_and_other_data(events, checkpoints):
    everything = evaluate_checkpoint(checkpoints["idm"], events, split="all")
    assert everything["n_events"] == len(events)
    assert everything["psi_median"] is None and everything["controllability"] is None
    assert everything["psi_anchor"] is None and everything["anchor"] is None
    assert everything["recorded"]["courtesy_mse"] is None  # a baseline's courtesy is per metric
    assert all(math.isfinite(everything["courtesy"][m]["mse"]) for m in METRICS)
    # the same number as driving the model by hand over every event's first window
    ckpt = load_checkpoint(checkpoints["idm"])
    windows = make_windows(events)
    assert everything["recorded"]["spacing_mse"] == pytest.approx(spacing_mse(run(ckpt.model, windows, None), windows))
    other = evaluate_checkpoint(ckpt, events[:25], split="all")
    assert other["data"]["same_data"] is False
    assert "not the training data" in format_evaluation(other)


def _records():
    """Hand-made results: two seeds, IDM/LSTM baselines, Edit_LSTM and Edit_LSTM_IDM on headway."""
    rows = []

    def add(name, conditioned, metric, seed, spacing, corr, **extra):
        base = {"name": name, "conditioned": conditioned, "metric": metric, "seed": seed}
        base.update(
            {"spacing_mse": spacing, "speed_mse": spacing / 10, "courtesy_mse": 0.1, "courtesy_correlation": corr}
        )
        base.update({"courtesy_mse_headway": 0.2, "courtesy_correlation_headway": 0.5, "collision_rate": 0.0})
        base.update({"median_spacing_mse": spacing + 5, "median_speed_mse": 1.0, "sweep_spearman": corr})
        base.update(extra)
        rows.append(base)

    add("idm", False, None, 0, 10.0, None)
    add("idm", False, None, 1, 12.0, None)
    add("lstm", False, None, 0, 8.0, None, courtesy_correlation_headway=0.95)
    add("lstm", False, None, 1, 9.0, None, courtesy_correlation_headway=0.85)
    add("lstm", True, "headway", 0, 6.0, 0.8)
    add("lstm", True, "headway", 1, 7.0, 0.8)
    add("lstm_idm", True, "headway", 0, 20.0, float("nan"))
    add("lstm_idm", True, "headway", 1, 24.0, 0.7)
    return rows


def test_accuracy_table_layout_and_bold_best_on_known_numbers():
    table = accuracy_table(_records())
    assert [b.title for b in table.blocks] == ["Baseline Models", "Headway-based Courtesy"]
    assert [r.label for r in table.blocks[0].rows] == ["IDM", "LSTM"]
    assert [r.label for r in table.blocks[1].rows] == [
        "Edit_LSTM",
        "Edit_LSTM_IDM",
        "IDM (baseline)",
        "LSTM (baseline)",
    ]
    assert table.blocks[0].rows[0].cells["spacing_mse"] == Cell(11.0, math.sqrt(2.0), 2)
    assert table.blocks[0].rows[0].cells["courtesy_mse"] is None  # "/" in the baseline block
    single = table.blocks[1].rows[1].cells["courtesy_correlation"]  # one seed gave NaN: left out, not averaged
    assert single.mean == 0.7 and single.n == 1 and math.isnan(single.sd)
    best = best_rows(table)
    assert best[(0, "spacing_mse")] == {1}  # LSTM 8.5 < IDM 11
    assert best[(1, "spacing_mse")] == {0}  # Edit_LSTM 6.5 < Edit_LSTM_IDM 22 (reference rows have "/")
    assert best[(1, "courtesy_correlation")] == {3}  # LSTM baseline reference 0.9 beats Edit_LSTM's 0.8
    assert best[(1, "courtesy_mse")] == {0, 1}  # a tie: both bold
    markdown = to_markdown(table)
    lines = markdown.splitlines()
    header = "| Model | Spacing MSE [m^2] | Speed MSE [(m/s)^2] | Courtesy MSE [psi^2] | Courtesy Metric Correlation |"
    assert header in lines
    blocks = [i for i, line in enumerate(lines) if line.startswith("| *")]
    assert [lines[i].split("*")[1] for i in blocks] == ["Baseline Models", "Headway-based Courtesy"]
    assert "| IDM | 11 ± 1.4 | 1.1 ± 0.14 | / | / |" in lines
    assert "| LSTM | **8.5 ± 0.71** | **0.85 ± 0.071** | / | / |" in lines
    assert "| LSTM (baseline) | / | / | 0.2 ± 0 | **0.9 ± 0.071** |" in lines
    assert "| Edit_LSTM_IDM | 22 ± 2.8 | 2.2 ± 0.28 | **0.1 ± 0** | 0.7 |" in lines
    assert any("Edit_LSTM_IDM (headway) does not beat IDM leak-free (27 vs 11" in note for note in table.notes)
    assert any("Edit_LSTM (headway) gains only through the leak" in note for note in table.notes)
    rows = list(csv.DictReader(io.StringIO(to_csv(table))))
    assert [r["model"] for r in rows] == [
        "IDM",
        "LSTM",
        "Edit_LSTM",
        "Edit_LSTM_IDM",
        "IDM (baseline)",
        "LSTM (baseline)",
    ]
    spacing, speed, courtesy = "Spacing MSE [m^2]", "Speed MSE [(m/s)^2]", "Courtesy MSE [psi^2]"
    assert float(rows[0][spacing]) == 11.0 and float(rows[0][f"{spacing} sd"]) == pytest.approx(math.sqrt(2))
    assert rows[1]["best"] == f"{spacing};{speed}" and rows[0]["best"] == "" and rows[0][courtesy] == ""
    assert rows[5]["best"] == "Courtesy Metric Correlation" and rows[5]["seeds"] == "2"
    latex = to_latex(table)
    assert r"\multicolumn{5}{l}{\textit{Baseline Models}} \\" in latex
    assert r"LSTM & \textbf{8.5 $\pm$ 0.71} & \textbf{0.85 $\pm$ 0.071} & / & / \\" in latex
    assert r"Edit\_LSTM\_IDM & 22 $\pm$ 2.8" in latex and latex.count(r"\textbf") == 7
    assert latex.startswith(r"\begin{table}") and r"\bottomrule" in latex


def test_safety_table_leak_free_and_controllability_columns():
    table = safety_table(_records())
    baseline, headway = table.blocks
    idm = baseline.rows[0].cells
    assert idm["leak_free_spacing_mse"].mean == 11.0  # a baseline's own figure: it never sees psi
    assert idm["sweep_spearman"] is None and idm["time_gap_mean_s"].n == 0
    edit_lstm = headway.rows[0].cells
    assert edit_lstm["leak_free_spacing_mse"].mean == 11.5  # the psi-at-median figure
    best = best_rows(table)
    assert best[(1, "sweep_spearman")] == {0} and (0, "sweep_spearman") not in best
    assert best[(0, "collision_rate")] == {0, 1}
    assert "| *Headway-based Courtesy* |" in to_markdown(table)


def test_knob_notes_say_which_knobs_work_and_when_the_budget_cut_training():
    def edit(name, metric, seed, spearman, wrong, ratio, **extra):
        record = {"name": name, "conditioned": True, "metric": metric, "seed": seed, "sweep_spearman": spearman}
        record.update({"wrong_way_fraction": wrong, "behaved_ratio": ratio, **extra})
        return record

    shortens = {"time_gap_monotone": 1.0, "time_gap_change_s": -1.2}
    records = [
        edit("lstm", "speed", 0, 0.95, 0.0, 1.8),
        edit("lstm", "speed", 1, 0.91, 0.04, 1.6),
        # the mean misses the Spearman and wrong-way aims though seed 0 alone would meet them
        edit("transformer", "speed", 0, 0.95, 0.0, 1.6, train_stop_reason="early_stopping", train_epochs_run=20),
        edit("transformer", "speed", 1, 0.4, 0.3, 1.6, train_stop_reason="budget", train_epochs_run=1),
        edit("lstm", "headway", 0, 1.0, 0.0, 2.8, **shortens),
        # a strong knob that lengthens the time gap: more headway-discourtesy must mean closer following
        edit("lstm_idm", "headway", 0, 1.0, 0.0, 2.8, time_gap_monotone=1.0, time_gap_change_s=0.4),
        edit("lstm_idm", "speed", 0, float("nan"), float("nan"), float("nan")),  # nothing moved
        {"name": "idm", "conditioned": False, "metric": None, "seed": 0},  # baselines have no knob
    ]
    notes = knob_notes(records)
    assert notes[0].endswith("for 2 of 5 Edit_ models: Edit_LSTM (speed), Edit_LSTM (headway).")
    transformer = next(n for n in notes if n.startswith("Edit_Transformer (speed)"))
    assert "Spearman 0.675 (aim >= 0.9); wrong way 15 % (aim <= 5 %)." in transformer
    assert "ratio" not in transformer  # 1.6 meets its aim
    assert "The time budget stopped 1 of 2 runs after 1 epoch:" in transformer
    headway = next(n for n in notes if n.startswith("Edit_LSTM_IDM (headway)"))
    assert "time gap not shortened monotonically (change 0.4 s)" in headway and "budget" not in headway
    stuck = next(n for n in notes if n.startswith("Edit_LSTM_IDM (speed)"))
    assert "Spearman - (aim" in stuck and "wrong way" in stuck and "ratio 1.5x/0.5x -" in stuck
    assert knob_notes([records[-1]]) == []  # no Edit_ model, nothing to say
    assert safety_table(records).notes == notes


def test_plan_runs_order():
    runs = plan_runs(["lstm", "idm"], ["headway", "speed"], seeds=2)
    assert [r.run_id for r in runs[:6]] == [
        "seed0/idm",
        "seed0/lstm",
        "seed0/edit_idm_speed",
        "seed0/edit_lstm_speed",
        "seed0/edit_idm_headway",
        "seed0/edit_lstm_headway",
    ]
    assert len(runs) == 12 and runs[6].run_id == "seed1/idm"


def test_water_level_caps_only_what_does_not_fit():
    assert water_level([1.0, 2.0, 3.0], 10.0) == math.inf
    assert water_level([1.0, 2.0, 30.0], 9.0) == pytest.approx(6.0)  # 1 + 2 + 6 = 9: only the dear run is cut
    assert water_level([5.0, 5.0, 5.0], 9.0) == pytest.approx(3.0)
    needs = [0.4, 0.7, 2.1, 19.5, 36.0, 36.0]
    cap = water_level(needs, 40.0)
    assert sum(min(n, cap) for n in needs) == pytest.approx(40.0)


def test_shards_split_the_runs_and_together_fill_the_tables(events, tmp_path):
    out = tmp_path / "bench"
    options = dict(seeds=1, models=["idm", "lstm_idm"], metrics=[], settings=TINY8, progress=False)
    lines: list[str] = []
    # balanced by expected training time: the dearer LSTM_IDM is the first share
    first = run_benchmark(events, out, shard=(0, 2), log=lines.append, **options)
    assert first.trained == 1 and [r["run_id"] for r in first.records] == ["seed0/lstm_idm"]
    assert any("tables hold 1 of 2 runs" in line for line in lines)
    second = run_benchmark(events, out, shard=(1, 2), log=lines.append, **options)
    assert second.trained == 1 and sorted(r["run_id"] for r in second.records) == ["seed0/idm", "seed0/lstm_idm"]
    # the shards' results as one: every record once, the counts summed, the tables and results.json rewritten
    both = combine_shards(out, [first, second])
    assert [r["run_id"] for r in both.records] == ["seed0/idm", "seed0/lstm_idm"]
    assert (both.trained, both.evaluated, both.skipped) == (2, 2, 0)
    assert both.seconds == max(first.seconds, second.seconds)
    assert "2 runs trained, 2 evaluated, 0 skipped" in both.files["benchmark_md"].read_text()
    results = read_results(both.files["results_json"])
    assert (results.title, results.about) == (both.results().title, both.results().about)
    assert results.title == "Benchmark: 2 runs, 1 grouped split seeds, 30 events"
    assert [r["run_id"] for r in results.records] == ["seed0/idm", "seed0/lstm_idm"]
    assert combine_shards(out, [second]) is second
    with pytest.raises(EditFollowerError, match="shards of one benchmark"):
        combine_shards(out, [first, dataclasses.replace(second, setup=dataclasses.replace(second.setup, seeds=2))])


def test_shards_balance_the_expected_training_time():
    """The main job's ten runs on two workers: each gets two of the four dear Edit_LSTM_IDMs (a round robin over
    the plan gave one worker all four); every run once, each share in plan order."""
    runs = plan_runs(["idm", "lstm_idm"], list(METRICS), seeds=1)
    shares = benchmark.shard_runs(runs, 2)
    assert sorted(r.run_id for share in shares for r in share) == sorted(r.run_id for r in runs)
    for share in shares:
        assert sum(r.name == "lstm_idm" and r.conditioned for r in share) == 2
        assert share == [r for r in runs if r in share]
    assert benchmark.shard_runs(runs, 1) == [runs]
    assert benchmark.shard_runs(runs[:1], 3) == [runs[:1], [], []]


def test_warm_start_waits_for_the_baseline_of_another_shard(events, tmp_path, monkeypatch):
    monkeypatch.setattr(benchmark, "WAIT_POLL_S", 0.05)
    out = tmp_path / "bench"
    # speed: Edit_IDM (speed) has no preset, so warm_start alone decides its start
    options = dict(seeds=1, models=["idm"], metrics=["speed"], settings=TINY, progress=False, warm_start=True)
    lines: list[str] = []
    waited: list[str] = []
    results = {}
    # the Edit_IDM shard (the dearer run, so the first share) starts first: it must wait until the other has
    # trained IDM
    edit = threading.Thread(
        target=lambda: results.update(edit=run_benchmark(events, out, shard=(0, 2), log=waited.append, **options))
    )
    edit.start()
    while not any("waiting for its baseline" in line for line in waited):
        assert edit.is_alive()
        time.sleep(0.05)
    assert not (out / "runs/seed0/edit_idm_speed/model.pt").exists()
    base = run_benchmark(events, out, shard=(1, 2), log=lines.append, **options)
    edit.join(timeout=120)
    assert not edit.is_alive() and base.trained == 1 and results["edit"].trained == 1
    spec = strict_json((out / "runs/seed0/edit_idm_speed/run.json").read_text())
    assert spec["run_config"]["train"]["warm_start"] == str(out / "runs/seed0/idm/model.pt")
    assert strict_json((out / "runs/seed0/idm/run.json").read_text())["run_config"]["train"]["warm_start"] is None
    assert "their same-seed baseline (warm start)" in "\n".join(results["edit"].results().about)
    lines.clear()
    cold = run_benchmark(events, out, log=lines.append, **{**options, "warm_start": False})
    assert cold.skipped == 2 and sum("(trained with warm_start=True)" in line for line in lines) == 1


def _gone_pid() -> int:
    """The pid of a process that has exited and been reaped."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_a_run_claim_is_exclusive_and_a_stale_one_is_taken_over(tmp_path):
    run = tmp_path / "seed0" / "idm"
    path = run / claims.CLAIM_FILE
    token, holder = claims.claim_run(run)
    assert token is not None and holder is None
    # another caller of this very process (a thread, a second invocation in it) waits for it too
    again, holder = claims.claim_run(run)
    assert again is None and holder["pid"] == os.getpid() and holder["host"] == socket.gethostname()
    claims.release_run(run, "not its token")
    assert path.is_file()
    claims.release_run(run, token)
    assert not path.exists()
    # a claim of a process that is gone is taken over; one of another host cannot be checked and holds
    write_json(path, {"pid": _gone_pid(), "host": socket.gethostname(), "token": "old"})
    token, holder = claims.claim_run(run)
    assert token is not None and strict_json(path.read_text())["pid"] == os.getpid()
    write_json(path, {"pid": 1, "host": socket.gethostname() + "-elsewhere", "token": "x"})
    assert claims.claim_run(run)[0] is None
    # an unreadable claim: being written now, or left by a process killed while writing it
    path.write_text('{"pid": ')
    assert claims.claim_run(run)[0] is None
    old = time.time() - 2 * claims.CLAIM_UNREADABLE_S
    os.utime(path, (old, old))
    assert claims.claim_run(run)[0] is not None


def test_benchmark_waits_for_a_run_another_process_claimed(events, tmp_path, monkeypatch):
    monkeypatch.setattr(benchmark, "WAIT_POLL_S", 0.05)
    out = tmp_path / "bench"
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(1.0)"])
    reaper = threading.Thread(target=holder.wait)
    reaper.start()
    write_json(out / "runs/seed0/idm" / claims.CLAIM_FILE, {"pid": holder.pid, "host": socket.gethostname()})
    lines: list[str] = []
    start = time.perf_counter()
    result = run_benchmark(
        events, out, seeds=1, models=["idm"], metrics=[], settings=TINY, progress=False, log=lines.append
    )
    reaper.join()
    assert any(f"claimed by process {holder.pid}" in line for line in lines)
    assert time.perf_counter() - start >= 0.5  # it waited for the holder to end before training the run
    assert result.trained == 1 and not (out / "runs/seed0/idm" / claims.CLAIM_FILE).exists()


def test_benchmark_end_to_end_and_resume(events, tmp_path):
    out = tmp_path / "bench"
    lines: list[str] = []
    options = dict(seeds=1, models=["idm", "lstm_idm"], metrics=["headway"])
    first = run_benchmark(events, out, budget_minutes=3.0, settings=TINY8, progress=False, log=lines.append, **options)
    assert first.trained == 4 and first.skipped == 0 and len(first.records) == 4
    specs = {
        leaf: strict_json((out / f"runs/seed0/{leaf}/run.json").read_text())
        for leaf in ("idm", "lstm_idm", "edit_idm_headway", "edit_lstm_idm_headway")
    }
    budgets = [spec["run_config"]["train"]["budget_minutes"] for spec in specs.values()]
    # water-filling: 3 min is far more than these runs need, so none of them is capped
    assert budgets == [None, None, None, None]
    assert specs["edit_lstm_idm_headway"]["run_config"]["model"]["hidden"] == 8
    assert specs["edit_lstm_idm_headway"]["preset"] == "benchmark/lstm_idm-headway"
    idm = specs["idm"]["run_config"]["train"]
    assert idm["split_seed"] == 0 and idm["epochs"] == 1 and specs["idm"]["preset"] is None
    for leaf in specs:  # every run directory records its resolved configuration
        assert (out / f"runs/seed0/{leaf}/config.toml").is_file()
    cost = epoch_costs(out)
    idm_seconds = [
        float(row["seconds"]) for row in csv.DictReader(io.StringIO((out / "runs/seed0/idm/log.csv").read_text()))
    ]
    assert cost("idm", False) == pytest.approx(sum(idm_seconds) / len(idm_seconds))
    kinds = [("idm", False), ("idm", True), ("lstm_idm", False), ("lstm_idm", True)]
    ratios = sorted(cost(*kind) / EPOCH_SECONDS[kind] for kind in kinds)
    median = (ratios[1] + ratios[2]) / 2  # the measured kinds scale the priors of the others
    assert cost("transformer", True) == pytest.approx(EPOCH_SECONDS[("transformer", True)] * median)
    for name in ("benchmark.md", "results.csv", "results.json", "table_accuracy.tex", "table_safety.csv"):
        assert (out / name).stat().st_size > 100, name
    markdown = (out / "table_accuracy.md").read_text()
    assert "| *Baseline Models* |" in markdown and "| *Headway-based Courtesy* |" in markdown
    assert "| Edit_LSTM_IDM |" in markdown and "| LSTM_IDM (baseline) |" in markdown
    assert "Spacing MSE" in (out / "benchmark.md").read_text() and "min wall time" in (out / "benchmark.md").read_text()
    assert len(list(csv.DictReader(io.StringIO((out / "results.csv").read_text())))) == 4
    assert any("Edit_LSTM_IDM (headway): 1 epochs" in line and "sweep Spearman" in line for line in lines)
    # the records say from each run's log when its validation sweep first met the aims (a baseline never sweeps)
    for record in first.records:
        (row,) = csv.DictReader(io.StringIO((out / "runs" / record["run_id"] / "log.csv").read_text()))
        met = float(row["val_knob_shortfall"]) == 0 and float(row["val_comfort_shortfall"]) == 0
        assert record["train_aims_epoch"] == (1 if met else None), record["run_id"]
        assert record["train_aims_seconds"] == (pytest.approx(float(row["seconds"])) if met else None)
    (idm,) = [r for r in first.records if r["run_id"] == "seed0/idm"]
    assert idm["train_aims_epoch"] is None and idm["train_aims_seconds"] is None
    assert "| Model | Epochs run | Kept epoch |" in (out / "table_training.md").read_text()
    stamp = (out / "runs/seed0/idm/model.pt").stat().st_mtime_ns

    lines.clear()
    # a setting that only Edit_ training reads changed since: only the Edit_ run is said to differ
    changed = {**TINY8, "train": {**TINY["train"], "extra_requests": TrainConfig.extra_requests + 1}}
    second = run_benchmark(events, out, settings=changed, progress=False, log=lines.append, **options)
    assert second.trained == 0 and second.skipped == 4
    assert sum("done before, skipped" in line for line in lines) == 4
    differs = [line for line in lines if "trained with" in line]
    assert len(differs) == 2 and all(
        f"(trained with extra_requests={TrainConfig.extra_requests})" in d for d in differs
    )
    assert any("Edit_LSTM_IDM" in d for d in differs) and any("Edit_IDM" in d for d in differs)
    assert (out / "runs/seed0/idm/model.pt").stat().st_mtime_ns == stamp
    # the lines above the tables name the settings the kept runs were trained with, not this invocation's alone
    note = "Runs kept from an earlier invocation were trained with other settings than these: see their lines"
    assert note not in first.results().about and note in second.results().about
    kept_lines = [line for line in second.results().about if "kept run(s) of seed 0 trained with" in line]
    assert len(kept_lines) == 2 and all(line.startswith("- Edit_") for line in kept_lines)
    now, kept_text = zip(*(line.split("; kept run(s) of seed 0 trained with ") for line in kept_lines), strict=True)
    assert all(f"train.extra_requests={TrainConfig.extra_requests + 1}" in text for text in now)
    assert not any("extra_requests" in text for text in kept_text)
    assert [r["spacing_mse"] for r in second.records] == [r["spacing_mse"] for r in first.records]

    lines.clear()
    # an architecture that changed since: a per-step LSTM_IDM evaluated before idm_step_correction existed, and
    # this invocation's other hidden size
    evaluation = out / "runs/seed0/lstm_idm/evaluation.json"
    old = strict_json(evaluation.read_text())
    del old["model_config"]["idm_step_correction"]
    write_json(evaluation, old)
    hidden16 = {**TINY, "model": {"hidden": 16}}
    run_benchmark(events, out, settings=hidden16, progress=False, log=lines.append, **options)
    (baseline,) = [line for line in lines if "seed 0 LSTM_IDM:" in line]
    assert "done before, skipped (trained with hidden=8, idm_step_correction=False)" in baseline

    # an evaluation lost after training: only the evaluation is redone
    (out / "runs/seed0/idm/evaluation.json").unlink()
    third = run_benchmark(events, out, settings=TINY, progress=False, log=lines.append, **options)
    assert (
        third.trained == 0
        and third.evaluated == 1
        and third.skipped == 3
        and (out / "runs/seed0/idm/evaluation.json").is_file()
    )
    assert rebuild_tables(out)["table_accuracy_md"].read_text() == markdown
    # the rebuilt tables keep the last invocation's title and settings, and say they were rebuilt, not timed
    header = (out / "benchmark.md").read_text().split("\n\n")
    timed = third.results()
    assert header[0] == f"# {timed.title}" and header[0].startswith("# Benchmark: 4 runs, 1 grouped split seeds")
    kept = [line for line in timed.about if not line.startswith("This invocation:")]
    assert len(kept) == len(timed.about) - 1 and any(line.startswith("Shared training config: {") for line in kept)
    minutes = sum(r["train_seconds"] for r in third.records) / 60
    rebuilt = f"Tables rebuilt from the 4 evaluated runs in {out}; training time summed over them: {minutes:.1f} min."
    assert header[1].splitlines() == [kept[0], rebuilt, *kept[1:]]
    # without a readable results.json (here a truncated one) the tables are still rebuilt, under a plain title
    (out / "results.json").write_text('{"records": [')
    rebuild_tables(out)
    assert (out / "benchmark.md").read_text().startswith("# Benchmark (4 runs)\n\nTables rebuilt from the 4")
    assert strict_json((out / "results.json").read_text())["title"] == "Benchmark (4 runs)"


def test_cli_train_and_evaluate(events, tmp_path, capsys):
    store = tmp_path / "events.parquet"
    write_events(store, events)
    run_dir = tmp_path / "run"
    argv = ["train", "--model", "lstm", "--courtesy", "speed", str(store), "--out", str(run_dir), "-q"]
    argv += ["--epochs", "1", "--batch-size", "16", "--max-windows", "32", "--hidden", "8"]
    argv += ["--request-range", "0.6,1.4"]
    assert main(argv) == 0
    kept = r"Edit_LSTM: kept epoch 1 of 1, knob (and comfort aims met|or comfort aims missed) on validation"
    assert re.search(kept, capsys.readouterr().out)
    ckpt = load_checkpoint(run_dir / "model.pt")
    assert ckpt.config.metric == "speed" and ckpt.config.hidden == 8
    assert ckpt.run_config.train.selection == "knob" and ckpt.run_config.train.extra_requests == 5
    assert ckpt.run_config.train.request_range == (0.6, 1.4) and ckpt.run_config.train.epochs == 1
    capsys.readouterr()
    assert main(["evaluate", str(run_dir / "model.pt"), str(store), "--json", str(tmp_path / "e.json")]) == 0
    assert "Edit_LSTM (speed psi)" in capsys.readouterr().out
    assert strict_json((tmp_path / "e.json").read_text())["controllability"]["factors"][0] == 0.5


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["train", "--model", "gru", "--courtesy", "none", "e.parquet", "--out", "o"], "unknown model 'gru'; models:"),
        (["train", "--model", "lstm", "--courtesy", "fun", "e.parquet", "--out", "o"], "unknown psi metric 'fun'"),
        (["benchmark", "e.parquet", "--out", "o", "--metrics", "speed,fun"], "unknown psi metric 'fun'; metrics:"),
        (["benchmark", "e.parquet", "--out", "o", "--models", "gru"], "unknown model 'gru'"),
        (["evaluate", "missing.pt", "e.parquet"], "missing.pt: no such checkpoint"),
        (["evaluate", "missing.pt", "e.parquet", "--split", "dev"], "unknown split 'dev'"),
    ],
)
def test_cli_errors_are_one_line_with_status_2(argv, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    torch.manual_seed(0)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and message in err


def test_architecture_options_reach_only_the_models_they_are_for(tmp_path):
    settings = {**TINY, "model": {"hidden": 8, "idm_per_step": False, "cah": True}}
    configs = {
        spec.name: benchmark._run_settings(
            spec,
            tmp_path / spec.run_id,
            benchmark.resolve_spec(spec, tmp_path, settings, {}, True, False),
            lambda s: None,
        ).model
        for spec in benchmark.plan_runs(["idm", "lstm", "lstm_idm", "transformer"], [], 1)
    }
    assert all(c.hidden == 8 for c in configs.values())
    assert [n for n, c in configs.items() if c.cah] == ["idm", "lstm_idm"]
    assert [n for n, c in configs.items() if not c.idm_per_step] == ["lstm_idm"]


def test_a_baseline_takes_no_jerk_term_from_the_edit_runs_shared_settings(tmp_path):
    """The shared comfort terms are the Edit_ runs': a baseline trains without the shared jerk term, the Edit_
    runs with it (over their presets', where they have one)."""
    shared = {"train": {**TINY["train"], "comfort_weight": 1.0, "jerk_weight": 30.0}}
    specs = {s.run_id.split("/")[1]: s for s in benchmark.plan_runs(["idm", "lstm_idm"], ["speed"], 1)}

    def jerk(run: str, settings=shared, job=None) -> float:
        return benchmark.resolve_spec(specs[run], tmp_path, settings, job or {}, True, False).run.train.jerk_weight

    assert jerk("lstm_idm") == jerk("idm") == 0.0
    assert jerk("edit_lstm_idm_speed") == jerk("edit_idm_speed") == 30.0  # explicit: over the preset's 10
    assert jerk("lstm_idm", settings={}, job=shared) == 0.0 and jerk("edit_idm_speed", settings={}, job=shared) == 30.0
    resolved = benchmark.resolve_spec(specs["edit_lstm_idm_speed"], tmp_path, shared, {}, True, False)
    assert resolved.overridden == ("train.jerk_weight=30 (preset 10)",)
    saved = benchmark._run_settings(specs["edit_lstm_idm_speed"], tmp_path / "run", resolved, lambda s: None)
    assert saved.train.jerk_weight == 30.0
    stored = strict_json((tmp_path / "run/run.json").read_text())
    assert stored["run_config"]["train"]["jerk_weight"] == 30.0 and stored["overridden"] == list(resolved.overridden)


def test_the_lstm_idm_presets_reach_only_the_per_step_plain_idm_model_they_were_measured_on():
    per_step = cell_preset("lstm_idm", "headway")
    assert per_step is not None and per_step.fits({}) and per_step.fits({"hidden": 8})
    assert resolve("lstm_idm", "headway", {"model": {"idm_per_step": False}}).preset is None
    assert resolve("lstm_idm", "speed", {"model": {"cah": True}}).preset is None
    assert resolve("lstm_idm", "headway", {"model": {"idm_step_correction": False}}).preset is None
    assert resolve("lstm_idm", "speed", {"model": {"idm_per_step": False}}).preset is None
    assert resolve("lstm", "headway", {"model": {"cah": True}}).preset is not None  # it names no options


def test_the_speed_and_acceleration_edit_transformers_train_knob_only_with_a_knob_branch(tmp_path):
    """Both Transformer knobs of the paper's speed and acceleration metrics train warm and knob-only with a branch
    of width 32 (docs/results.md, "The knob branch" and "The speed Edit_Transformer with a knob branch"), and the
    paper's recorded anchor trains them with the shared settings."""
    shared = {"train": {**TINY["train"], "comfort_weight": 1.0, "jerk_weight": 10.0}}
    for spec in benchmark.plan_runs(["transformer"], ["speed", "acceleration"], 1):
        if not spec.conditioned:
            continue
        resolved = benchmark.resolve_spec(spec, tmp_path, {}, shared, True, False)
        config, model = resolved.run.train, resolved.run.model
        assert resolved.warm_start and config.knob_only and (model.request, model.knob_branch) == ("relative", 32)
        assert (config.lr, config.comfort_weight, config.knob_safety_weight) == (0.003, 10.0, 0.1667)
        assert config.jerk_weight == 10.0 and config.epochs == TINY_CONFIG.epochs  # the shared settings beneath
        paper = {"train": {**shared["train"], "anchor": "recorded"}}
        plain = benchmark.resolve_spec(spec, tmp_path, {}, paper, True, False)
        assert plain.preset is None and plain.run.train == dataclasses.replace(
            TrainConfig(**paper["train"]), seed=0, split_seed=0
        )


def test_knob_only_presets_at_ten_times_the_default_learning_rate():
    # the speed Edit_LSTM_IDM, the jerk Edit_Transformer and the jerk Edit_IDM (docs/results.md, "Knob-only at a
    # higher learning rate"); the jerk Transformer with the headway one's knob safety, for 12 epochs
    for key in (("lstm_idm", "speed"), ("transformer", "jerk"), ("idm", "jerk")):
        preset = cell_preset(*key)
        assert preset is not None and preset.warm_start and preset.settings["train"]["knob_only"], key
        assert preset.settings["train"]["lr"] == 10 * TrainConfig.lr, key
    jerk = cell_preset("transformer", "jerk").settings["train"]
    assert jerk["epochs"] == 12
    assert jerk["knob_safety_weight"] == cell_preset("transformer", "headway").settings["train"]["knob_safety_weight"]


def test_presets_train_the_headway_edit_lstm_warm_and_knob_only(events, tmp_path):
    """By default the leak-free headway Edit_LSTM trains with its preset: from its baseline, only the psi weights
    learning, relative to the observed style, so at factor 1 it drives exactly as the baseline; ``presets=False``
    and the paper's recorded anchor train it with the shared settings."""
    out = tmp_path / "bench"
    options = dict(seeds=1, models=["lstm"], metrics=["headway"], progress=False)
    lines: list[str] = []
    result = run_benchmark(events, out, settings=TINY8, log=lines.append, **options)
    spec = strict_json((out / "runs/seed0/edit_lstm_headway/run.json").read_text())
    assert spec["run_config"]["model"]["request"] == "relative"
    assert spec["run_config"]["train"]["warm_start"] == str(out / "runs/seed0/lstm/model.pt")
    train_config = spec["run_config"]["train"]
    assert train_config["knob_only"] and train_config["knob_safety_weight"] == 20.0
    assert train_config["request_range"] == [0.5, 1.75] and train_config["jerk_weight"] == 10.0
    edit = strict_json((out / "runs/seed0/edit_lstm_headway/evaluation.json").read_text())
    base = strict_json((out / "runs/seed0/lstm/evaluation.json").read_text())
    assert edit["psi_anchor"]["spacing_mse"] == pytest.approx(base["recorded"]["spacing_mse"], rel=1e-6)
    about = "\n".join(result.results().about)
    assert "- Edit_LSTM (headway): preset benchmark/lstm-headway (docs/results.md#" in about
    assert "model.request=relative" in about and "train.knob_only=True" in about
    assert "train.request_range=0.5,1.75" in about and "train.knob_safety_weight=20" in about
    assert "- LSTM: no preset; model.hidden=8, train.epochs=1" in about

    lines.clear()
    again = run_benchmark(events, out, settings=TINY8, log=lines.append, **options)
    assert again.skipped == 2 and not any("trained with" in line for line in lines)
    plain = run_benchmark(events, out, settings=TINY8, log=lines.append, presets=False, **options)
    assert plain.skipped == 2 and any("trained with" in line and "knob_only=True" in line for line in lines)
    assert not any("preset benchmark/" in line for line in plain.results().about)

    paper = {**TINY8, "train": {**TINY["train"], "anchor": "recorded"}}
    run_benchmark(events, tmp_path / "paper", settings=paper, log=lines.append, **options)
    spec = strict_json((tmp_path / "paper/runs/seed0/edit_lstm_headway/run.json").read_text())["run_config"]
    assert spec["train"]["warm_start"] is None and not spec["train"]["knob_only"]
    assert spec["model"]["request"] == "absolute"


def test_the_acceleration_edit_lstm_trains_a_knob_branch_and_drives_as_its_baseline_at_factor_1(events, tmp_path):
    out = tmp_path / "bench"
    options = dict(seeds=1, models=["lstm"], metrics=["acceleration"], progress=False)
    run_benchmark(events, out, settings=TINY8, log=lambda line: None, **options)
    spec = strict_json((out / "runs/seed0/edit_lstm_acceleration/run.json").read_text())["run_config"]
    assert spec["model"]["knob_branch"] == 32 and spec["model"]["request"] == "relative"
    assert spec["train"]["knob_only"] and spec["train"]["warm_start"]
    edit = strict_json((out / "runs/seed0/edit_lstm_acceleration/evaluation.json").read_text())
    base = strict_json((out / "runs/seed0/lstm/evaluation.json").read_text())
    assert edit["psi_anchor"]["spacing_mse"] == pytest.approx(base["recorded"]["spacing_mse"], rel=1e-5)
    assert edit["controllability"]["behaved_ratio"] != pytest.approx(1.0)  # the branch learned something


def test_the_acceleration_edit_lstm_idm_trains_a_knob_branch_with_its_network_learning_beside_it(events, tmp_path):
    """Its recipe: warm, a knob branch, every weight learning (not knob-only), so the fine-tuned network departs
    from its baseline's while the branch's heads learn from zero."""
    out = tmp_path / "bench"
    options = dict(seeds=1, models=["lstm_idm"], metrics=["acceleration"], progress=False)
    run_benchmark(events, out, settings=TINY8, log=lambda line: None, **options)
    spec = strict_json((out / "runs/seed0/edit_lstm_idm_acceleration/run.json").read_text())["run_config"]
    assert spec["model"]["knob_branch"] == 32 and spec["model"]["request"] == "relative"
    assert not spec["train"]["knob_only"] and spec["train"]["warm_start"]
    assert spec["train"]["lr"] == 0.003
    edit = load_checkpoint(out / "runs/seed0/edit_lstm_idm_acceleration/model.pt").model.state_dict()
    base = load_checkpoint(out / "runs/seed0/lstm_idm/model.pt").model.state_dict()
    assert not torch.equal(edit["encoder.weight_hh_l0"], base["encoder.weight_hh_l0"])  # the network learned
    assert edit[f"{KNOB_BRANCH}.step_head.weight"].abs().sum() > 0  # and so did the branch
    assert all(name.startswith(f"{KNOB_BRANCH}.") for name in set(edit) - set(base))
