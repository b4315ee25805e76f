"""Leak-free training (``anchor="history"``): the anchor is the calibrated psi of the window's own history, no
training input comes from the horizon, the factor-1 copy carries a baseline's loss, and the calibration maps
history psi onto horizon psi as fitted on the training split."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest
import torch

from editfollower.core.discourtesy import discourtesy, history_psi
from editfollower.core.errors import EditFollowerError
from editfollower.core.types import Event
from editfollower.data.windows import MIN_CALIBRATION_PAIRS, Normalization, PsiCalibration, make_windows
from editfollower.evaluation.metrics import sweep
from editfollower.experiments.evaluate import evaluate_checkpoint
from editfollower.models import ModelConfig, build_model
from editfollower.models.checkpoint import load_checkpoint
from editfollower.training.losses import (
    SAFETY_WEIGHT,
    batch_loss,
    masked_mse,
    psi_requests,
    request_anchor,
    safety_penalty,
)
from editfollower.training.train import TrainConfig, train, training_loss, validation_knob
from tests.ddp_worker import tiny_config, tiny_events, tiny_run

HISTORY_S, HORIZON_S = 1.0, 2.0  # [s]
H = round(HISTORY_S * 10)  # history samples at 10 Hz


@pytest.fixture(scope="module")
def events() -> list[Event]:
    return tiny_events(n_events=12, n_samples=40)


def windows_of(events: list[Event]):
    """Each event's first window: 1 s history, 2 s horizon (no stride, so no window's history overlaps another's
    horizon)."""
    return make_windows(events, history_s=HISTORY_S, horizon_s=HORIZON_S)


def with_new_horizon(event: Event, seed: int) -> Event:
    """``event`` with the follower's recorded speed changed after the history (and the gap that follows from it):
    the horizon the loss scores, and nothing an ACC could have observed."""
    rng = np.random.default_rng(seed)
    v = event.v_follower.copy()
    v[H:] += np.cumsum(rng.normal(0.0, 0.3, len(v) - H))
    gap = event.gap.copy()
    gap[H:] = event.gap[H - 1] + np.cumsum((event.v_leader[H:] - v[H:]) * event.dt)
    return dataclasses.replace(event, v_follower=v, gap=gap, a_follower=np.gradient(v, event.dt))


def edit_model(normalization: Normalization, metric: str = "speed", seed: int = 0):
    torch.manual_seed(seed)
    config = ModelConfig("lstm", conditioned=True, metric=metric, hidden=8)
    return build_model(config, normalization).eval()


class Recorder(torch.nn.Module):
    """The model, with every forward call's inputs kept (history, leader speed, psi): what the rollout is given."""

    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.module = model
        self.calls: list[tuple[torch.Tensor, ...]] = []

    def forward(self, history, leader_speed, dt, psi=None):
        self.calls.append((history.clone(), leader_speed.clone(), psi.clone()))
        return self.module(history, leader_speed, dt, psi)


def test_no_training_input_comes_from_the_horizon(events):
    before = windows_of(events)
    after = windows_of([with_new_horizon(e, i) for i, e in enumerate(events)])
    assert torch.equal(before.history, after.history) and torch.equal(before.leader_speed, after.leader_speed)
    assert not torch.allclose(before.speed, after.speed) and not torch.allclose(before.psi["speed"], after.psi["speed"])
    model = edit_model(Normalization.fit(before))
    config = TrainConfig(extra_requests=3, knob_weight=1.0, rank_weight=1.0)

    def inputs_and_loss(windows, anchor):
        recorder = Recorder(model)
        generator = torch.Generator().manual_seed(1)
        terms = training_loss(recorder, windows, dataclasses.replace(config, anchor=anchor), generator)
        (call,) = recorder.calls
        return request_anchor(model, windows, anchor), call, terms

    anchor_1, call_1, terms_1 = inputs_and_loss(before, "history")
    anchor_2, call_2, terms_2 = inputs_and_loss(after, "history")
    assert torch.equal(anchor_1, anchor_2)
    for x, y in zip(call_1, call_2, strict=True):  # history, leader speed and every request: bit for bit
        assert torch.equal(x, y)
    z_1, z_2 = (model.inputs(c[0], c[2]) for c in (call_1, call_2))  # standardized model inputs
    assert torch.equal(z_1, z_2)
    # only the targets differ: the trajectory loss changes, while the rollout it scores is the same
    assert terms_1.detached()["spacing"] != terms_2.detached()["spacing"]
    # the paper's recipe asks for the recorded psi: the same change reaches its requests
    _, recorded_1, _ = inputs_and_loss(before, "recorded")
    _, recorded_2, _ = inputs_and_loss(after, "recorded")
    assert not torch.equal(recorded_1[2], recorded_2[2])


def test_history_psi_is_the_psi_of_the_history_columns_and_nan_where_it_gives_none(events):
    windows = windows_of(events)
    v, gap = windows.history[..., 2].double(), windows.history[..., 0].double()
    for metric in ("speed", "acceleration", "jerk", "headway"):
        expected = discourtesy(v, windows.dt, metric, gap=gap)
        torch.testing.assert_close(history_psi(windows.history, windows.dt, metric), expected)
    stopped = windows.history.clone()
    stopped[0, :, 2] = 0.5  # never faster than 1 m/s: no time gap, so no headway psi
    psi = history_psi(stopped, windows.dt, "headway")
    assert math.isnan(psi[0]) and torch.isfinite(psi[1:]).all()
    # the anchor falls back to the training median there; elsewhere it is the calibrated history psi
    normalization = Normalization.fit(windows)
    anchor = normalization.anchor_psi(stopped, windows.dt, "headway")
    assert anchor[0] == pytest.approx(normalization.psi_median["headway"], rel=1e-6)
    calibrated = normalization.calibration("headway").apply(psi[1:]).float()
    torch.testing.assert_close(anchor[1:], calibrated)


def test_calibration_recovers_a_known_map():
    g = torch.Generator().manual_seed(0)
    history = torch.exp(torch.randn(200, generator=g, dtype=torch.float64) * 0.5 - 3.0)
    horizon = 2.5 * history**0.6  # log horizon = log 2.5 + 0.6 log history, exactly
    history[:7] = math.nan  # histories that give no psi are left out of the fit
    fitted = PsiCalibration.fit(history, horizon)
    assert (fitted.scale, fitted.pairs) == ("log", 193)
    assert fitted.intercept == pytest.approx(math.log(2.5), rel=1e-9)
    assert fitted.slope == pytest.approx(0.6, rel=1e-9)
    torch.testing.assert_close(fitted.apply(history[7:]), horizon[7:])
    assert torch.isnan(fitted.apply(history[:7])).all()
    # a horizon psi that is not always positive (paper-mode labels): a line in raw units
    signed = history - 0.05  # some of them negative
    assert (signed < 0).any()
    linear = PsiCalibration.fit(history, signed)
    assert linear.scale == "linear" and (linear.intercept, linear.slope) == pytest.approx((-0.05, 1.0))
    # too few pairs, or a history psi that does not vary: the identity
    assert PsiCalibration.fit(history[7 : 6 + MIN_CALIBRATION_PAIRS], horizon[7 : 6 + MIN_CALIBRATION_PAIRS]).pairs == 0
    assert PsiCalibration.fit(torch.ones(50, dtype=torch.float64), horizon[7:57]) == PsiCalibration()
    # anti-correlated pairs never give a decreasing map: the slope is kept at 0 or above
    assert PsiCalibration.fit(history[7:], 1.0 / history[7:]).slope == 0.0
    with pytest.raises(ValueError, match="calibration scale"):
        PsiCalibration(scale="quantile")


def test_normalization_stores_the_calibration_and_old_statistics_load_as_the_identity(events):
    normalization = Normalization.fit(windows_of(events))
    assert set(normalization.psi_calibration) == {"speed", "acceleration", "jerk", "headway"}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert Normalization.from_dict(normalization.to_dict()) == normalization
    old = {k: v for k, v in normalization.to_dict().items() if k != "psi_calibration"}
    with pytest.warns(UserWarning, match="predate the psi calibration"):
        loaded = Normalization.from_dict(old)
    assert loaded.psi_calibration is None and loaded.calibration("speed") == PsiCalibration()
    psi = torch.tensor([0.02, 0.05], dtype=torch.float64)
    assert torch.equal(loaded.calibration("speed").apply(psi), psi)
    broken = {**normalization.to_dict(), "psi_calibration": {"speed": {"scale": "log", "slope": 1.0}}}
    with pytest.raises(KeyError):
        Normalization.from_dict(broken)


def test_normalization_stores_how_history_psi_is_computed(events):
    windows = windows_of(events)
    normalization = Normalization.fit(windows, mode="paper", smooth=3)
    assert (normalization.psi_dt, normalization.psi_mode, normalization.psi_smooth) == (windows.dt, "paper", 3)
    for metric in ("speed", "headway"):
        observed = normalization.observed_psi(windows.history, metric)
        expected = normalization.anchor_psi(windows.history, windows.dt, metric, mode="paper", smooth=3)
        assert torch.equal(observed, expected)
    options = ("psi_dt", "psi_mode", "psi_smooth")
    old = {k: v for k, v in normalization.to_dict().items() if k not in options}  # statistics older than them
    loaded = Normalization.from_dict(old)
    assert loaded.psi_dt is None
    with pytest.raises(ValueError, match="predate the stored psi options"):
        loaded.observed_psi(windows.history, "headway")
    for key, value, match in (
        ("psi_dt", -0.1, "psi_dt must be"),
        ("psi_dt", "nan", "psi_dt must be"),
        ("psi_mode", "x", "psi_mode must be"),
        ("psi_smooth", 2, "psi_smooth must be"),
        ("psi_smooth", 1.5, "psi_smooth must be"),
    ):
        with pytest.raises(ValueError, match=match):
            Normalization.from_dict({**normalization.to_dict(), key: value})


def test_factor_one_carries_exactly_a_baselines_loss(events):
    windows = windows_of(events)
    model = edit_model(Normalization.fit(windows), metric="acceleration")
    anchor = request_anchor(model, windows, "history")
    with torch.no_grad():
        out = model(windows.history, windows.leader_speed, windows.dt, anchor)
        terms = batch_loss(model, windows, alpha=10.0, extra_requests=0, anchor="history")
    speed = masked_mse(out.speed, windows.speed, windows.mask)
    spacing = masked_mse(out.gap, windows.gap, windows.mask)
    expected = speed + spacing + SAFETY_WEIGHT * safety_penalty(out, windows.mask)
    assert float(terms.total) == pytest.approx(float(expected), rel=1e-6)
    assert (float(terms.speed), float(terms.spacing)) == pytest.approx((float(speed), float(spacing)), rel=1e-6)
    assert terms.courtesy > 0  # measured against the recorded psi, for the log, but not minimised
    # with extras and no knob terms: the trajectory loss of the factor-1 copy and the safety of every copy
    generator = torch.Generator().manual_seed(5)
    requests = psi_requests(anchor, 2, (0.5, 1.5), generator)
    with torch.no_grad():
        every = model(windows.history.repeat(3, 1, 1), windows.leader_speed.repeat(3, 1), windows.dt, requests)
        extra = batch_loss(
            model, windows, alpha=10.0, extra_requests=2, generator=torch.Generator().manual_seed(5), anchor="history"
        )
    safety = safety_penalty(every, windows.mask.repeat(3, 1))
    assert float(extra.total) == pytest.approx(float(speed + spacing + SAFETY_WEIGHT * safety), rel=1e-6)
    assert torch.equal(requests[: len(windows)], anchor)
    factors = requests[len(windows) :] / anchor.repeat(2)
    assert float(factors.min()) >= 0.5 and float(factors.max()) <= 1.5


def test_losses_and_training_with_a_history_anchor_are_reproducible(events):
    windows = windows_of(events)
    model = edit_model(Normalization.fit(windows))
    config = TrainConfig(extra_requests=2)
    first = training_loss(model, windows, config, torch.Generator().manual_seed(9)).detached()
    again = training_loss(model, windows, config, torch.Generator().manual_seed(9)).detached()
    other = training_loss(model, windows, config, torch.Generator().manual_seed(10)).detached()
    assert first == again and first != other
    with pytest.raises(ValueError, match="unknown psi anchor 'future'"):
        batch_loss(model, windows, alpha=1.0, anchor="future")


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """A tiny Edit_LSTM (hidden 8) trained 2 epochs on 32 windows with each anchor."""
    events = tiny_events()
    root = tmp_path_factory.mktemp("anchors")
    model = ModelConfig("lstm", conditioned=True, metric="speed", hidden=8)
    results = {
        anchor: train(tiny_run(model, tiny_config(epochs=2, anchor=anchor)), events, root / anchor, progress=False)
        for anchor in ("history", "recorded")
    }
    return events, results


def test_a_tiny_model_trains_with_both_anchors(tiny_runs, tmp_path):
    events, results = tiny_runs
    logs = {}
    for anchor, result in results.items():
        assert result.epochs_run == 2 and math.isfinite(result.best_val)
        checkpoint = load_checkpoint(result.checkpoint)
        assert checkpoint.run_config.train.anchor == anchor
        assert checkpoint.normalization.calibration("speed").pairs == 32  # fitted on the 32 training windows
        logs[anchor] = result.best_val
    assert logs["history"] != logs["recorded"]
    with pytest.raises(EditFollowerError, match="unknown psi anchor 'future'"):
        train(
            tiny_run(ModelConfig("lstm", hidden=8), tiny_config(anchor="future")),
            events,
            tmp_path / "run",
            progress=False,
        )
    assert not (tmp_path / "run").exists()


def test_validation_sweeps_and_evaluation_use_the_anchor_of_the_training(tiny_runs):
    events, results = tiny_runs
    history = load_checkpoint(results["history"].checkpoint)
    config = history.run_config.train
    windows = make_windows(events[:6], history_s=HISTORY_S, horizon_s=HORIZON_S, stride_s=1.0)
    anchor = history.normalization.anchor_psi(windows.history, windows.dt, "speed")
    for base, choice in ((anchor, "history"), (windows.psi["speed"], "recorded")):
        knob = validation_knob(history.model, windows, dataclasses.replace(config, anchor=choice))
        expected = sweep(history.model, windows, base, "speed").summary()
        assert knob["behaved_ratio"] == pytest.approx(expected["behaved_ratio"], rel=1e-12), choice
    evaluation = evaluate_checkpoint(history, events, split="all")
    row, control = evaluation["psi_anchor"], evaluation["controllability"]
    assert evaluation["anchor"] == control["base"] == "history"
    assert row["calibrated"] and row["calibration"]["pairs"] == 32
    assert all(math.isfinite(row[k]) for k in ("spacing_mse", "speed_mse", "psi_mean"))
    # the sweep is factors of the calibrated history psi: its factor-1 requests are the factor-1 row's
    assert control["requested_psi_mean"][control["factors"].index(1.0)] == pytest.approx(row["psi_mean"], rel=1e-6)
    recorded = evaluate_checkpoint(results["recorded"].checkpoint, events, split="all")
    assert recorded["psi_anchor"] is None and recorded["controllability"]["base"] == "recorded"


def test_a_stored_config_without_an_anchor_was_trained_on_the_recorded_psi():
    stored = {k: v for k, v in TrainConfig().to_dict().items() if k != "anchor"}
    assert TrainConfig.from_dict(stored).anchor == "recorded"
    assert TrainConfig().anchor == "history" and "anchor" in TrainConfig.EDIT_ONLY
