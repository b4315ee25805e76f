"""Warm start: an Edit_ model started from its trained baseline drives as the baseline at every request (every
architecture, float64), a baseline of another architecture or other windows is refused, and training records it."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from editfollower.core.errors import EditFollowerError
from editfollower.data.windows import Normalization, make_windows
from editfollower.evaluation.metrics import baseline_rms_jerk
from editfollower.models import CarFollowingModel, ModelConfig, build_model
from editfollower.models.checkpoint import load_checkpoint, read_payload
from editfollower.training.train import TrainConfig, prepare_windows, train
from editfollower.training.warm_start import psi_weight_masks, warm_start
from tests.ddp_worker import TINY_WINDOWS, tiny_config, tiny_events, tiny_model, tiny_run

ARCHITECTURES = [
    ModelConfig("idm"),
    ModelConfig("lstm", hidden=8, layers=2),
    ModelConfig("lstm_idm", hidden=8),
    ModelConfig("lstm_idm", hidden=8, idm_per_step=False),
    ModelConfig("transformer", hidden=8, heads=2, layers=1, decoder_layers=2),
]
FACTORS = (0.25, 0.5, 1.0, 2.0, 4.0)  # requests around each window's recorded psi


@pytest.fixture(scope="module")
def windows():
    return make_windows(tiny_events(n_events=6, n_samples=40), history_s=1.0, horizon_s=2.0)


def edit_of(config: ModelConfig, metric: str = "headway") -> ModelConfig:
    return dataclasses.replace(config, conditioned=True, metric=metric)


def trained_like(config: ModelConfig, normalization: Normalization, seed: int) -> CarFollowingModel:
    """A float64 model whose weights are moved off their initialisation (a stand-in for a trained one)."""
    torch.manual_seed(seed)
    model = build_model(config, normalization).double().eval()
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.add_(0.05 * torch.randn_like(parameter))
    return model


@pytest.mark.parametrize("config", ARCHITECTURES, ids=lambda c: f"{c.name}-{c.idm_per_step}")
def test_warm_started_model_drives_as_the_baseline_at_every_request(config, windows):
    normalization = Normalization.fit(windows)
    baseline = trained_like(config, normalization, seed=1)
    model = trained_like(edit_of(config), normalization, seed=2)
    history, leader, dt = windows.history.double(), windows.leader_speed.double(), windows.dt
    expected = baseline(history, leader, dt)
    psi = windows.psi["headway"].double()
    before = model(history, leader, dt, psi)
    assert not torch.allclose(before.speed, expected.speed)  # the Edit_ model starts elsewhere
    warm_start(model, baseline)
    assert model.psi_mean == pytest.approx(normalization.psi_log_mean["headway"])  # its own psi standardization
    for factor in FACTORS:
        got = model(history, leader, dt, factor * psi)
        torch.testing.assert_close(got.speed, expected.speed, rtol=0, atol=1e-12)
        torch.testing.assert_close(got.gap, expected.gap, rtol=0, atol=1e-12)
        torch.testing.assert_close(got.command, expected.command, rtol=0, atol=1e-12)


def test_refuses_another_architecture_size_kind_or_training_windows(windows):
    normalization = Normalization.fit(windows)
    model = build_model(edit_of(ModelConfig("lstm", hidden=8)), normalization)
    others = {
        "another architecture": ModelConfig("lstm_idm", hidden=8),
        "hidden 8 there, 16 here": ModelConfig("lstm", hidden=16),
    }
    for text, config in others.items():
        target = build_model(edit_of(config), normalization) if "16 here" in text else model
        source = build_model(ModelConfig("lstm", hidden=8) if "16 here" in text else config, normalization)
        with pytest.raises(EditFollowerError, match=text):
            warm_start(target, source)
    with pytest.raises(EditFollowerError, match="copies a baseline into an Edit_ model"):
        warm_start(model, build_model(edit_of(ModelConfig("lstm", hidden=8)), normalization))
    with pytest.raises(EditFollowerError, match="copies a baseline into an Edit_ model"):
        warm_start(build_model(ModelConfig("lstm", hidden=8), normalization), model)
    other_windows = Normalization.fit(windows.select(slice(0, 3)))
    with pytest.raises(EditFollowerError, match="trained on other windows"):
        warm_start(model, build_model(ModelConfig("lstm", hidden=8), other_windows))


def test_training_warm_starts_from_the_baseline_file(tmp_path):
    events = tiny_events(n_events=12, n_samples=40)
    base = train(
        tiny_run(tiny_model("lstm", edit=False), tiny_config(epochs=1)), events, tmp_path / "base", progress=False
    )
    config = tiny_config(epochs=1, warm_start=str(base.checkpoint))
    edit = train(tiny_run(tiny_model("lstm"), config), events, tmp_path / "warm", progress=False)
    stored = load_checkpoint(edit.checkpoint)
    assert stored.run_config.train.warm_start == str(base.checkpoint)
    assert stored.run_config.train == config
    cold = train(tiny_run(tiny_model("lstm"), tiny_config(epochs=1)), events, tmp_path / "cold", progress=False)
    assert edit.best_val != cold.best_val  # the start decides the numbers
    # the comfort part of the selection judges a warm run against its baseline's jerk on the sweep windows
    state = lambda run: read_payload(run / "last.pt")["extra"]["resume"]["state"]  # noqa: E731
    sweep_windows = prepare_windows(events, config, TINY_WINDOWS)[2]
    expected = baseline_rms_jerk(load_checkpoint(base.checkpoint).model, sweep_windows)
    assert state(tmp_path / "warm")["comfort_reference"] == pytest.approx(expected) and expected > 0
    assert state(tmp_path / "cold")["comfort_reference"] is None
    with pytest.raises(EditFollowerError, match="a warm start is for Edit_ models"):
        train(tiny_run(tiny_model("lstm", edit=False), config), events, tmp_path / "b2", progress=False)
    with pytest.raises(EditFollowerError, match="trained on other events"):
        other = [*events[:-1], dataclasses.replace(events[-1], gap=events[-1].gap + 0.01)]
        train(tiny_run(tiny_model("lstm"), config), other, tmp_path / "other", progress=False)
    with pytest.raises(EditFollowerError, match="cannot warm-start"):
        missing = dataclasses.replace(config, warm_start=str(tmp_path / "none.pt"))
        train(tiny_run(tiny_model("lstm"), missing), events, tmp_path / "missing", progress=False)


def test_knob_only_training_moves_the_psi_weights_alone_and_a_relative_model_drives_as_its_baseline_at_factor_1(
    tmp_path,
):
    events = tiny_events(n_events=12, n_samples=40)
    base = train(
        tiny_run(tiny_model("lstm", edit=False), tiny_config(epochs=1)), events, tmp_path / "base", progress=False
    )
    config = tiny_config(epochs=2, warm_start=str(base.checkpoint), knob_only=True)
    relative = dataclasses.replace(tiny_model("lstm"), request="relative")
    edit = train(tiny_run(relative, config), events, tmp_path / "knob", progress=False)
    baseline, model = load_checkpoint(base.checkpoint).model, load_checkpoint(edit.checkpoint).model
    masks = psi_weight_masks(model)
    assert {name for name, mask in masks.items() if mask.any()} == {
        "encoder.weight_ih_l0",
        "decoder.weight_ih",
        "head.0.weight",
    }
    source = baseline.state_dict()
    for name, tensor in model.named_parameters():
        if masks[name].any():  # the psi input column, learned from zero
            assert torch.equal(tensor[:, :-1], source[name]) and tensor[:, -1].abs().max() > 0, name
        else:
            assert torch.equal(tensor, source[name]), name
    windows = prepare_windows(events, config, TINY_WINDOWS)[1]
    observed = model.observed_psi(windows.history)
    with torch.no_grad():
        own = model(windows.history, windows.leader_speed, windows.dt, observed)
        want = baseline(windows.history, windows.leader_speed, windows.dt)
        other = model(windows.history, windows.leader_speed, windows.dt, 1.5 * observed)
    torch.testing.assert_close(own.acceleration, want.acceleration, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(other.acceleration, want.acceleration)  # the knob is what training added
    assert TrainConfig.from_dict({k: v for k, v in config.to_dict().items() if k != "knob_only"}).knob_only is False
    with pytest.raises(EditFollowerError, match="knob_only trains the psi weights of a warm start"):
        train(tiny_run(relative, tiny_config(epochs=1, knob_only=True)), events, tmp_path / "cold", progress=False)
