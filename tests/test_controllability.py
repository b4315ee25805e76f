"""Controllability experiment: the knob of a small Edit_LSTM_IDM measured on synthetic drivers (where the answer is
known), the files and figures it writes, the case-study rule, the KDE, the sine-wave lead and bad input."""

import json
import math
import shutil
import struct
import xml.etree.ElementTree as ET

import numpy as np
import pandas as pd
import pytest
import torch

from editfollower.core.errors import DataError, EditFollowerError
from editfollower.core.physics import (
    IDM_DEFAULTS,
    IDMParams,
    Rollout,
    idm_acceleration,
    idm_equilibrium_gap,
)
from editfollower.data.split import split_events
from editfollower.data.windows import Normalization, make_windows
from editfollower.evaluation.metrics import Sweep, collision_rate, pooled_rms, sweep
from editfollower.experiments.control_analysis import (
    SineLead,
    check_factors,
    density_factors,
    find_checkpoints,
    leader_speed_std,
    pick_case_events,
    sine_windows,
    slugify,
)
from editfollower.experiments.control_summary import SUMMARY_COLUMNS, read_control_summary
from editfollower.experiments.controllability import CSV_COLUMNS, format_summary, run_controllability
from editfollower.experiments.plots import gaussian_kde, scott_bandwidth
from editfollower.models import ModelConfig, build_model
from editfollower.models.checkpoint import checkpoint_payload, save_checkpoint
from tests.helpers import make_event

FACTORS = (0.5, 0.75, 1.0, 1.25, 1.5)
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def population(knob_run):
    _, events, k = knob_run
    return events, k


@pytest.fixture(scope="module")
def runs(tmp_path_factory, knob_run, population):
    """A benchmark-like tree: seed0/edit_lstm_idm_headway (tests/conftest.py's knob_run, the model
    tests/test_knob_synthetic.py checks) and seed0/lstm (an untrained baseline: enough to be found and skipped)."""
    events, _ = population
    root = tmp_path_factory.mktemp("runs")
    shutil.copytree(knob_run[0], root / "seed0" / "edit_lstm_idm_headway")
    baseline = build_model(ModelConfig("lstm", hidden=8), Normalization.fit(make_windows(events[:8])))
    save_checkpoint(root / "seed0" / "lstm" / "model.pt", checkpoint_payload(baseline, {}, ""))
    return root


@pytest.fixture(scope="module")
def result(runs, population, tmp_path_factory):
    """The same Edit_ model twice (a file, and found in a directory): two panels per figure, distinct labels."""
    events, _ = population
    copy = runs / "copy" / "model.pt"
    copy.parent.mkdir()
    shutil.copy(runs / "seed0" / "edit_lstm_idm_headway" / "model.pt", copy)
    return run_controllability([copy, runs / "seed0"], events, tmp_path_factory.mktemp("ctrl"), progress=False)


def test_knob_orders_behaved_psi_on_synthetic_drivers(result):
    assert len(result.models) == 2
    for model in result.models:
        summary = model.summary
        assert summary["sweep_spearman"] > 0.8
        assert summary["sweep_spearman"] == pytest.approx(np.nanmean(model.sweep.spearman))
        assert summary["wrong_way_fraction"] <= 0.1
        assert summary["behaved_ratio"] > 1.3
        # headway psi is an inverse time gap: more discourtesy, shorter time gaps, step by step
        assert summary["time_gap_change_s"] < 0
        assert summary["time_gap_monotone"] == 1.0
        assert summary["n_events"] == len(model.event_ids) > 5
        assert list(SUMMARY_COLUMNS) == list(summary)[: len(SUMMARY_COLUMNS)]
    a, b = result.models
    assert a.label != b.label and a.label.startswith("Edit_LSTM_IDM (headway) [")
    assert a.summary == b.summary  # the same weights give the same numbers


def test_figures_are_valid_png_and_svg(result):
    slugs = [m.slug for m in result.models]
    names = ["time_gap_density", "requested_vs_behaved", "spearman_histogram"]
    names += [f"case_{s}" for s in slugs] + [f"sine_{s}" for s in slugs]
    for name in names:
        png, svg = result.files[f"{name}_png"], result.files[f"{name}_svg"]
        assert png == result.out / "figures" / f"{name}.png" and png.is_file()
        data = png.read_bytes()
        assert data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR"
        width, height = struct.unpack(">II", data[16:24])
        assert width >= 700 and height >= 400, (name, width, height)
        assert len(data) > 10_000, name
        root = ET.parse(svg).getroot()
        assert root.tag.endswith("svg")
        assert svg.stat().st_size > 10_000
    # two panels of 4.6 in side by side at 110 dpi; the one-column sine figure is 9 in wide
    density = result.files["time_gap_density_png"].read_bytes()
    assert struct.unpack(">I", density[16:20])[0] == round(2 * 4.6 * 110)
    sine = result.files[f"sine_{slugs[0]}_png"].read_bytes()
    assert struct.unpack(">I", sine[16:20])[0] == round(9.0 * 110)
    assert not list((result.out / "figures").glob(".*tmp*"))  # atomic writes leave no temporary file


def test_csv_has_a_row_per_model_event_and_factor(result):
    frame = pd.read_csv(result.out / "controllability.csv")
    n_events = len(result.models[0].event_ids)
    assert list(frame.columns) == list(CSV_COLUMNS)
    assert len(frame) == 2 * n_events * len(FACTORS)
    assert sorted(frame["factor"].unique()) == list(FACTORS)
    assert set(frame["model"]) == {m.label for m in result.models}
    assert (frame["metric"] == "headway").all()
    # requested psi is the event's recorded psi times the factor
    recorded = frame[frame["factor"] == 1.0].set_index(["model", "event_id"])["requested_psi"]
    scaled = frame.set_index(["model", "event_id"])
    ratio = scaled["requested_psi"] / recorded.reindex(scaled.index)
    np.testing.assert_allclose(ratio.to_numpy(), scaled["factor"].to_numpy(), rtol=1e-5)
    numbers = frame[["behaved_psi", "time_gap_mean_s", "gap_mean_m", "speed_mean_mps", "rms_jerk"]].to_numpy()
    assert np.isfinite(numbers).all()


def test_json_summary_and_terminal_table(result):
    text = (result.out / "controllability.json").read_text()
    data = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    assert data["factors"] == list(FACTORS)
    assert [m["model"] for m in data["models"]] == [m.label for m in result.models]
    record = data["models"][0]
    assert record["summary"]["sweep_spearman"] == pytest.approx(result.models[0].summary["sweep_spearman"])
    assert len(record["events"]) == len(result.models[0].event_ids)
    assert len(record["per_factor"]["behaved_psi_mean"]) == len(FACTORS)
    # a factor's RMS jerk is pooled over the events as every RMS jerk is (metrics.pooled_rms)
    events_jerk = np.array([e["rms_jerk"] for e in record["events"]])
    np.testing.assert_allclose(record["per_factor"]["rms_jerk"], pooled_rms(events_jerk), rtol=1e-12)
    assert max(record["per_factor"]["rms_jerk"]) == pytest.approx(record["summary"]["sweep_rms_jerk_max"])
    assert [c["rule"] for c in record["case_events"]] == ["most varying leader", "median leader"]
    assert [s["checkpoint"].endswith("lstm/model.pt") for s in data["skipped"]] == [True]
    summary = pd.read_csv(result.out / "summary.csv")
    assert list(summary["model"]) == [m.label for m in result.models]
    assert summary["n_events"].tolist() == [len(m.event_ids) for m in result.models]
    markdown = (result.out / "summary.md").read_text()
    assert all(f"| {m.label} |" in markdown for m in result.models)
    # the report's reading of controllability.json gives summary.md back, character for character
    assert read_control_summary(result.out / "controllability.json").markdown() == markdown
    table = format_summary(result)
    assert all(m.label in table for m in result.models)
    assert "skipped" in table and "baseline" in table
    assert f"{result.models[0].summary['sweep_spearman']:.3g}" in table


def test_case_events_follow_the_documented_rule(result):
    for model in result.models:
        w = model.windows
        std = np.array([np.std(w.leader_speed[i][w.mask[i]].double().numpy()) for i in range(len(w))])
        most, typical = model.case_events
        assert most.index == int(np.argmax(std)) and most.rule == "most varying leader"
        others = np.abs(std - np.median(std))
        others[most.index] = np.inf
        assert typical.index == int(np.argmin(others)) and typical.rule == "median leader"
        assert most.event_id == model.event_ids[most.index]


def test_case_rule_on_a_handmade_set():
    t = np.arange(40) * 0.1  # four whole periods of 1 s: std of a sine of amplitude A is A / sqrt(2)
    amplitudes = np.array([0.0, 2.0, 1.0, 5.0, 0.5])
    speed = 20 + amplitudes[:, None] * np.sin(2 * np.pi * t)[None, :]
    mask = np.ones_like(speed, dtype=bool)
    speed[0, -5:] = 100.0  # a spike in the padding: would make row 0 the most varying if the mask were ignored
    mask[0, -5:] = False
    np.testing.assert_allclose(leader_speed_std(speed, mask), amplitudes / math.sqrt(2), atol=1e-9)
    picks = pick_case_events(speed, mask)
    assert [(i, rule) for i, rule, _ in picks] == [(3, "most varying leader"), (2, "median leader")]
    assert picks[0][2] == pytest.approx(5 / math.sqrt(2))
    # ties go to the first row; one row gives only the most varying one
    assert [i for i, _, _ in pick_case_events(np.stack([speed[1], speed[1], speed[2]]), np.ones((3, 40), bool))] == [
        0,
        1,
    ]
    assert [i for i, _, _ in pick_case_events(speed[1:2], mask[1:2])] == [0]
    with pytest.raises(DataError, match="valid horizon"):
        pick_case_events(speed[:1], np.zeros((1, 40), bool))


def test_gaussian_kde_scott_bandwidth_and_known_values():
    rng = np.random.default_rng(0)
    x = rng.normal(size=20_000)
    assert scott_bandwidth(x) == pytest.approx(x.std(ddof=1) * 20_000 ** (-0.2))
    grid = np.linspace(-6, 6, 1201)
    density = gaussian_kde(x, grid)
    assert np.trapezoid(density, grid) == pytest.approx(1.0, abs=1e-3)
    assert density[600] == pytest.approx(1 / math.sqrt(2 * math.pi), abs=0.02)  # standard normal at 0
    # two samples at 0 and 2, unit kernels: at 1 the density is the normal pdf at 1
    assert gaussian_kde(np.array([0.0, 2.0]), np.array([1.0]), bandwidth=1.0)[0] == pytest.approx(0.2419707, rel=1e-6)
    assert gaussian_kde(np.array([np.nan]), grid).sum() == 0
    assert np.isfinite(gaussian_kde(np.array([1.5, 1.5]), grid)).all()  # degenerate spread still draws


def test_sine_windows_start_in_idm_equilibrium():
    lead = SineLead(mean_speed=20.0, amplitude=3.0, period_s=15.0, duration_s=30.0)
    w = sine_windows(3, lead, dt=0.1, history_s=4.0)
    assert w.history.shape == (3, 40, 4) and w.leader_speed.shape == (3, 300)
    assert bool(w.mask.all()) and bool(torch.isnan(w.speed).all()) and w.psi == {}
    gap = float(idm_equilibrium_gap(20.0))
    assert gap == pytest.approx(34.405, abs=0.001)  # (2 + 20 * 1.5) / sqrt(1 - (20 / 33)^4)
    np.testing.assert_allclose(w.history[0].numpy(), np.tile([gap, 20.0, 20.0, 0.0], (40, 1)), rtol=1e-6)
    params = IDMParams(**{k: torch.tensor(v, dtype=torch.float64) for k, v in IDM_DEFAULTS.items()})
    v = torch.tensor(20.0, dtype=torch.float64)
    assert abs(float(idm_acceleration(torch.tensor(gap, dtype=torch.float64), v, v, params))) < 1e-9
    leader = w.leader_speed[0].double().numpy()
    assert leader.mean() == pytest.approx(20.0, abs=1e-3)  # two whole periods
    assert leader.max() == pytest.approx(23.0, abs=1e-3) and leader.min() == pytest.approx(17.0, abs=1e-3)
    assert leader[0] == pytest.approx(20 + 3 * math.sin(2 * math.pi * 0.1 / 15), rel=1e-6)


def test_sine_followers_obey_the_knob(result):
    sine = result.models[0].sine
    np.testing.assert_allclose(sine.requested, np.array(FACTORS) * result.models[0].psi_median, rtol=1e-6)
    assert (np.diff(sine.behaved) > 0).all()  # more headway psi asked, more behaved
    assert (np.diff(sine.time_gap_mean) < 0).all()  # and shorter time gaps
    assert sine.rollout.speed.shape == (len(FACTORS), 300)


def test_directory_finds_edit_checkpoints_and_skips_baselines(runs):
    found, skipped = find_checkpoints([runs / "seed0"])
    assert [c.path for c in found] == [runs / "seed0" / "edit_lstm_idm_headway" / "model.pt"]
    assert [(p, "baseline" in why) for p, why in skipped] == [(runs / "seed0" / "lstm" / "model.pt", True)]
    found, skipped = find_checkpoints([runs / "seed0", runs / "seed0" / "edit_lstm_idm_headway" / "model.pt"])
    assert len(found) == 1 and skipped[-1][1] == "listed twice"


def test_bad_checkpoints_are_refused_with_their_name(runs, tmp_path):
    baseline = runs / "seed0" / "lstm" / "model.pt"
    with pytest.raises(EditFollowerError, match="baseline") as error:
        find_checkpoints([baseline])
    assert str(baseline) in str(error.value)
    corrupt = tmp_path / "run" / "model.pt"
    corrupt.parent.mkdir()
    corrupt.write_bytes(b"PK\x03\x04 this is not a whole checkpoint")
    for argument in (corrupt, tmp_path):
        with pytest.raises(DataError) as error:
            find_checkpoints([argument])
        assert str(corrupt) in str(error.value) and "corrupt" in str(error.value)
    with pytest.raises(DataError, match="no such checkpoint"):
        find_checkpoints([tmp_path / "missing.pt"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no model.pt"):
        find_checkpoints([tmp_path / "empty"])
    with pytest.raises(EditFollowerError, match="no Edit_ checkpoint"):
        find_checkpoints([runs / "seed0" / "lstm"])


def test_bad_settings_are_refused(runs, population, tmp_path):
    events, _ = population
    edit = runs / "seed0" / "edit_lstm_idm_headway" / "model.pt"
    with pytest.raises(EditFollowerError, match="factors"):
        check_factors([1.0, 1.0])
    with pytest.raises(EditFollowerError, match="factors"):
        check_factors([0.5, -1.0])
    with pytest.raises(EditFollowerError, match="unknown split"):
        run_controllability([edit], events, tmp_path, split="holdout", progress=False)
    train_only = split_events(events, 0)["train"]
    with pytest.raises(DataError, match="test split .* is empty"):
        run_controllability([edit], train_only, tmp_path, progress=False)
    assert not list(tmp_path.iterdir())  # nothing written on failure


def test_unusable_summary_json_is_refused_naming_it(tmp_path):
    path = tmp_path / "controllability.json"
    for text, message in [
        ("{", "not valid JSON"),
        ('{"factors": [1], "split": "test", "models": []}', "at least two positive numbers"),
        ('{"factors": [0.5, 1.5], "split": "test", "models": [{"model": "m"}]}', "model 0 needs a 'summary'"),
    ]:
        path.write_text(text)
        with pytest.raises(DataError, match=message) as err:
            read_control_summary(path)
        assert err.value.path == path


def test_small_helpers():
    assert slugify("Edit_LSTM_IDM (speed)") == "edit_lstm_idm_speed"
    assert slugify("Edit_LSTM (jerk) [seed0/run]") == "edit_lstm_jerk_seed0_run"
    assert density_factors(FACTORS) == [0, 2, 4]
    assert density_factors((0.8, 1.2)) == [0, 1]


# ---------------------------------------------------------------------------------------------------------------
# Comfort and collisions at every factor of the sweep


def _hand_made_sweep(rms_jerk: np.ndarray, collisions: np.ndarray) -> Sweep:
    n, k = rms_jerk.shape
    factors = np.linspace(0.5, 1.5, k)
    behaved = np.tile(factors, (n, 1))
    full = np.ones((n, k))
    return Sweep(
        factors=factors,
        requested=behaved,
        behaved=behaved,
        time_gap_mean=2 - behaved,
        gap_mean=full,
        speed_mean=full,
        rms_jerk=rms_jerk,
        collision_rate=collisions,
        spearman=np.ones(n),
        rollouts=(),
    )


def test_sweep_summary_worst_factor_jerk_and_collisions():
    """Pooled RMS jerk per factor: factor 0.5 sqrt((1 + 9) / 2) = sqrt(5), factor 1.5 sqrt(4) = 2 (NaN events
    left out): the max is sqrt(5); collisions in one factor only: its rate."""
    jerk = np.array([[1.0, 2.0], [3.0, np.nan], [np.nan, np.nan]])
    summary = _hand_made_sweep(jerk, np.array([0.0, 0.25])).summary()
    assert summary["sweep_rms_jerk_max"] == pytest.approx(math.sqrt(5))
    assert summary["sweep_collision_rate_max"] == 0.25
    empty = _hand_made_sweep(np.full((2, 2), np.nan), np.array([np.nan, np.nan])).summary()
    assert math.isnan(empty["sweep_rms_jerk_max"]) and math.isnan(empty["sweep_collision_rate_max"])


class _PsiDriver(torch.nn.Module):
    """A stand-in model whose rollout is set by psi (N,): gap 1.2 - psi [m] (a collision where psi >= 1.2) and
    acceleration alternating +-psi (RMS jerk 2 psi / dt)."""

    def forward(self, history, leader_speed, dt, psi):
        steps = leader_speed.shape[1]
        sign = torch.tensor([(-1.0) ** t for t in range(steps)], dtype=leader_speed.dtype)
        acceleration = psi[:, None] * sign
        gap = (1.2 - psi)[:, None].expand(-1, steps)
        return Rollout(leader_speed + 0.1 * psi[:, None], gap, acceleration, acceleration)


def test_sweep_records_the_collision_rate_and_jerk_of_every_factor():
    windows = make_windows([make_event(f"test/rec/{i}-9/0", follower=str(i), seed=i) for i in range(4)])
    base = torch.tensor([0.2, 0.5, 1.0, 0.3], dtype=windows.gap.dtype)
    s = sweep(_PsiDriver(), windows, base, "speed", factors=(0.5, 1.0, 1.5))
    # only event 2 at factor 1.5 (psi 1.5 >= 1.2) reaches a gap of 0
    assert s.collision_rate.shape == (3,) and list(s.collision_rate) == [0.0, 0.0, 0.25]
    assert list(s.collision_rate) == [collision_rate(r, windows) for r in s.rollouts]
    summary = s.summary()
    assert summary["sweep_collision_rate_max"] == 0.25
    expected = 2 * 1.5 * float(np.sqrt(np.mean(base.double().numpy() ** 2))) / windows.dt
    assert summary["sweep_rms_jerk_max"] == pytest.approx(expected, rel=1e-5)
