"""The verdict that opens the report: which knobs work (judged by editfollower.evaluation.knob alone), accuracy against
IDM,
the cost of the knob at factor 1, comfort and safety against the product aims, and the checkpoint for the ACC."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest

from editfollower.evaluation.knob import (
    COMFORT_JERK_RATIO_MAX,
    COMFORT_RMS_JERK_MAX,
    FACTOR_ONE_COST_MAX,
    comfort_excess,
    comfort_gap,
)
from editfollower.experiments.records import Results, write_results
from editfollower.experiments.report import build_report
from editfollower.experiments.verdict import verdict

#: Sweep figures of a knob that meets every aim (headway included).
GOOD = {
    "sweep_spearman": 0.95,
    "wrong_way_fraction": 0.0,
    "behaved_ratio": 2.2,
    "time_gap_change_s": -0.4,
    "time_gap_monotone": 1.0,
    "sweep_rms_jerk_max": 1.2,
    "sweep_collision_rate_max": 0.0,
}


def _record(name: str, metric: str | None, seed: int, **figures: float | None) -> dict:
    leaf = name if metric is None else f"edit_{name}_{metric}"
    return {"run_id": f"seed{seed}/{leaf}", "name": name, "conditioned": metric is not None, "metric": metric,
            "seed": seed, "collision_rate": 0.0, **figures}  # fmt: skip


def _records() -> list[dict]:
    """Two seeds of IDM, LSTM, LSTM_IDM and four Edit_ models: Edit_LSTM (speed) and Edit_LSTM_IDM (headway) work,
    the speed one with the lower factor-1 spacing MSE; Edit_IDM (speed) moves the wrong way and lacks the new
    sweep figures (an older results file); Edit_LSTM (headway) misses Spearman and the time gap."""
    out = []
    for seed in (0, 1):
        out += [
            _record("idm", None, seed, spacing_mse=(40.0, 44.0)[seed], rms_jerk=0.8),
            _record("lstm", None, seed, spacing_mse=40.0, rms_jerk=1.0),
            _record("lstm_idm", None, seed, spacing_mse=36.0, rms_jerk=1.0),
            _record(
                "idm",
                "speed",
                seed,
                anchor_spacing_mse=45.0,
                spacing_mse=30.0,
                rms_jerk=0.9,
                **{**GOOD, "wrong_way_fraction": 0.2, "sweep_rms_jerk_max": None, "sweep_collision_rate_max": None},
            ),
            _record("lstm", "speed", seed, anchor_spacing_mse=(30.0, 34.0)[seed], **GOOD),
            _record(
                "lstm",
                "headway",
                seed,
                anchor_spacing_mse=38.0,
                **{**GOOD, "sweep_spearman": 0.5, "time_gap_change_s": 0.2},
            ),
            _record(
                "lstm_idm",
                "headway",
                seed,
                anchor_spacing_mse=(46.0, 44.0)[seed],
                **{**GOOD, "sweep_rms_jerk_max": 3.0, "sweep_collision_rate_max": (0.0, 0.1)[seed]},
            ),
        ]
    return out


def _lines(records: list[dict]) -> dict[str, list[str]]:
    return dict(verdict(records))


def test_which_knobs_work_is_judged_by_the_knob_aims() -> None:
    knobs = _lines(_records())["Which knobs work"]
    assert knobs[0].startswith("2 of 4 knobs work (aims: Spearman >= 0.9")
    assert knobs[1:] == [
        "Edit_IDM (speed): misses wrong way 20 % (aim <= 5 %)",
        "Edit_LSTM (speed): works",
        "Edit_LSTM (headway): misses Spearman 0.5 (aim >= 0.9); mean time gap not shortened monotonically "
        "(change 0.2 s)",
        "Edit_LSTM_IDM (headway): works",
    ]


def test_accuracy_cost_comfort_and_safety() -> None:
    lines = _lines(_records())
    accuracy = lines["Accuracy against IDM (spacing MSE, mean ± sd over seeds)"]
    assert accuracy[:3] == [
        "IDM: 42 ± 2.8 m^2 (2 seeds)",
        "LSTM: 40 ± 0 m^2 (2 seeds), 0.952x IDM's",
        "LSTM_IDM: 36 ± 0 m^2 (2 seeds), 0.857x IDM's",
    ]
    assert "Edit_LSTM (speed) at factor 1: 32 ± 2.8 m^2 (2 seeds), 0.762x IDM's" in accuracy
    cost = lines["What the knob costs at factor 1"]
    assert FACTOR_ONE_COST_MAX == 1.1
    # 45 m^2 over IDM's 42: 1.07, within the aim; Edit_IDM is not compared with itself
    assert cost[0] == "Edit_IDM (speed): cost met (factor-1 spacing MSE 1.07x IDM's; aim <= 1.1x)"
    # 32 m^2 over LSTM's 40: 0.8; and 32 < Edit_IDM's 45
    assert cost[1] == (
        "Edit_LSTM (speed): cost met (factor-1 spacing MSE 0.8x LSTM's; aim <= 1.1x); "
        "beats Edit_IDM (speed) at factor 1 (32 vs 45 m^2)"
    )
    # 45 m^2 over LSTM_IDM's 36: 1.25; no Edit_IDM of the headway metric in these records
    assert cost[3] == (
        "Edit_LSTM_IDM (headway): cost missed (factor-1 spacing MSE 1.25x LSTM_IDM's; aim <= 1.1x); "
        "no Edit_IDM (headway) to compare with"
    )
    comfort = lines["Comfort and safety"]
    assert comfort[0] == "IDM: jerk met (RMS 0.8 m/s^3; aim <= 2.5 m/s^3); collisions met (rate 0; aim 0)"
    assert comfort[4] == (
        "Edit_LSTM (speed): jerk met (max RMS over the sweep 1.2 m/s^3, 1.2x LSTM's; aims <= 1.5x, <= 2.5 m/s^3); "
        "collisions met (rate 0 at the recorded psi, 0 at the worst factor; aim 0)"
    )
    assert comfort[6] == (
        "Edit_LSTM_IDM (headway): jerk missed (max RMS over the sweep 3 m/s^3, 3x LSTM_IDM's; aims <= 1.5x, "
        "<= 2.5 m/s^3); collisions missed (rate 0 at the recorded psi, 0.05 at the worst factor; aim 0)"
    )
    # the old Edit_IDM records have no sweep jerk or collision figure: n/a, not a crash and not "met"
    assert comfort[3] == (
        "Edit_IDM (speed): jerk n/a (max RMS over the sweep n/a, n/a against IDM's; aims <= 1.5x, <= 2.5 m/s^3); "
        "collisions n/a (rate 0 at the recorded psi, n/a at the worst factor; aim 0)"
    )


def test_checkpoint_prefers_a_working_headway_knob() -> None:
    """Edit_LSTM (speed) has the lower factor-1 spacing MSE, but the working headway knob is the ACC's setting;
    of its two seeds, the one with the lower factor-1 spacing MSE (seed 1, 44 m^2)."""
    lines = _lines(_records())["Which checkpoint to hand to the ACC"]
    path = "benchmark/runs/seed1/edit_lstm_idm_headway/model.pt"
    assert lines[0] == (
        "Edit_LSTM_IDM (headway), run seed1/edit_lstm_idm_headway (its knob works, headway: the ACC setting; "
        f"factor-1 spacing MSE 44 m^2): `{path}`"
    )
    assert lines[1] == f'Use it from the run directory: `Follower.load("{path}")` or `editfollower serve {path}`'
    assert lines[2] == "Mind: cost missed, jerk missed, collisions missed (above)"
    no_headway = [r for r in _records() if r["metric"] != "headway"]
    assert (
        "`benchmark/runs/seed0/edit_lstm_speed/model.pt`"
        in _lines(no_headway)["Which checkpoint to hand to the ACC"][0]
    )


def test_no_working_knob_points_to_the_shipped_model() -> None:
    missing = [r for r in _records() if r["name"] != "lstm_idm" and r["metric"] != "speed"]  # Edit_LSTM (headway)
    baselines = [r for r in _records() if not r["conditioned"]]
    for records, count in ((missing, "0 of 1"), (baselines, "0 of 0")):
        lines = _lines(records)
        assert lines["Which knobs work"][0].startswith(f"{count} knobs work")
        assert lines["Which checkpoint to hand to the ACC"] == [
            'No knob works: hand the ACC the shipped reference model, `Follower.load("default")` or '
            "`editfollower serve default`"
        ]


def test_missing_figures_read_n_a() -> None:
    """Records with none of the sweep, jerk or factor-1 figures (None, or absent): n/a everywhere, no crash."""
    records = [
        _record("idm", None, 0, spacing_mse=None),
        _record("lstm", "speed", 0, collision_rate=None),
    ]
    lines = _lines(records)
    assert lines["Which knobs work"][1] == "Edit_LSTM (speed): n/a (no sweep figures in the results), not shown to work"
    assert lines["Accuracy against IDM (spacing MSE, mean ± sd over seeds)"] == [
        "IDM: n/a",
        "Edit_LSTM (speed) at factor 1: n/a",
    ]
    assert lines["What the knob costs at factor 1"] == [
        "Edit_LSTM (speed): cost n/a (factor-1 spacing MSE n/a against LSTM's; aim <= 1.1x); "
        "no Edit_IDM (speed) to compare with"
    ]
    assert (
        "collisions n/a (rate n/a at the recorded psi, n/a at the worst factor; aim 0)"
        in lines["Comfort and safety"][1]
    )


@pytest.fixture
def run(tmp_path: Path) -> Path:
    run = tmp_path / "run"
    write_results(run / "benchmark", Results(tuple(_records()), "Benchmark: fake"))
    (run / "summary.txt").write_text("6 events\n")
    checkpoint = run / "benchmark" / "runs" / "seed1" / "edit_lstm_idm_headway" / "model.pt"
    checkpoint.parent.mkdir(parents=True)
    checkpoint.write_bytes(b"not a real checkpoint: the report only points to it")
    return run


def test_verdict_opens_the_report_in_html_and_markdown(run: Path, tmp_path: Path) -> None:
    result = build_report(run, tmp_path / "r.html")
    assert result.sections[:2] == ("Verdict", "Dataset summary")
    html_text = result.html_path.read_text()
    assert re.findall(r'<section id="([^"]+)">', html_text)[0] == "verdict"
    assert "<li>2 of 4 knobs work" in html_text
    path = "benchmark/runs/seed1/edit_lstm_idm_headway/model.pt"
    assert f"<code>Follower.load(&quot;{path}&quot;)</code>" in html_text
    md = result.markdown_path.read_text()
    assert re.findall(r"^## (.+)$", md, re.M)[0] == "Verdict"
    assert "- [Verdict](#verdict)\n- [Dataset summary](#dataset-summary)" in md
    verdict_md = md.split("## Verdict\n\n")[1].split("\n## ")[0]
    assert "### Which knobs work\n\n- 2 of 4 knobs work" in verdict_md
    assert "- Edit_LSTM (speed): works\n" in verdict_md
    assert f"`editfollower serve {path}`" in verdict_md
    assert "not in this run directory" not in verdict_md  # the fixture has the checkpoint file
    print(verdict_md)


def test_no_results_no_verdict(tmp_path: Path, run: Path) -> None:
    (tmp_path / "bare").mkdir()
    (tmp_path / "bare" / "summary.txt").write_text("6 events\n")
    assert "Verdict" not in build_report(tmp_path / "bare", tmp_path / "a.html").sections
    (run / "benchmark" / "results.json").write_text(json.dumps({"records": []}))  # unusable: no verdict, one note
    lenient = build_report(run, tmp_path / "b.html", strict=False)
    assert lenient.sections[0] == "Dataset summary" and len(lenient.skipped) == 1


def test_the_comfort_judge_is_knobs_and_judges_like_with_like() -> None:
    """comfort_excess is the one judge (the verdict and training's comfort_gap read it); the ratio of the aim is a
    sweep's worst factor over the baseline's RMS jerk, pooled alike (metrics.rms_jerk)."""
    assert comfort_excess(2.0) == {"absolute": 0.0}  # a baseline: the absolute aim alone
    assert comfort_excess(3.0) == {"absolute": pytest.approx(3.0 / COMFORT_RMS_JERK_MAX - 1.0)}
    excess = comfort_excess(2.0, reference=1.0)
    assert excess == {"absolute": 0.0, "relative": pytest.approx(2.0 / (COMFORT_JERK_RATIO_MAX * 1.0) - 1.0)}
    assert comfort_excess(1.4, reference=1.0)["relative"] == 0.0
    assert math.isnan(comfort_excess(1.0, reference=math.nan)["relative"])  # no baseline: not judged
    assert math.isnan(comfort_excess(1.0, reference=0.0)["relative"])
    assert all(math.isnan(e) for e in comfort_excess(math.nan, reference=1.0).values())
    # comfort_gap is the larger excess of the sweep's worst factor, 0 where nothing can be judged
    assert comfort_gap((0.5, 1.0, 1.5), (0.6, 0.2, 0.45), reference=0.5) == 0.0
    assert comfort_gap((0.5, 1.0, 1.5), (3.0, 2.0, 1.0)) == pytest.approx(max(comfort_excess(3.0, 2.0).values()))
    # the verdict: 1.6 m/s^3 at the worst factor is 1.6x the baseline's 1.0 (missed), and within 2.5 m/s^3
    records = [
        _record("lstm", None, 0, spacing_mse=40.0, rms_jerk=1.0),
        _record("lstm", "headway", 0, anchor_spacing_mse=40.0, **{**GOOD, "sweep_rms_jerk_max": 1.6}),
    ]
    (line,) = [x for x in _lines(records)["Comfort and safety"] if x.startswith("Edit_LSTM")]
    assert line.startswith("Edit_LSTM (headway): jerk missed (max RMS over the sweep 1.6 m/s^3, 1.6x LSTM's;")
    records[1]["sweep_rms_jerk_max"] = 1.5
    (line,) = [x for x in _lines(records)["Comfort and safety"] if x.startswith("Edit_LSTM")]
    assert line.startswith("Edit_LSTM (headway): jerk met")
