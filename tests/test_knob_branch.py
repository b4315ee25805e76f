"""A knob branch beside a baseline's network: at factor 1 the model is its warm-start baseline whatever the branch
learned, the branch alone learns knob-only, and the fast paths leave it to the plain loop."""

from __future__ import annotations

import pytest
import torch

from editfollower.core import fastpath
from editfollower.core.physics import rollout
from editfollower.data.windows import Normalization, WindowBatch, make_windows
from editfollower.models import ModelConfig, build_model
from editfollower.training.warm_start import psi_weight_masks, warm_start
from tests.helpers import make_event

ARCHITECTURES = ("lstm", "lstm_idm", "transformer")


@pytest.fixture(scope="module")
def windows() -> WindowBatch:
    events = [make_event(f"test/rec/{i}-2/0", n=200, seed=i, follower=str(i)) for i in range(3)]
    return make_windows(events, stride_s=2.0)


def _branch_config(name: str, **options) -> ModelConfig:
    return ModelConfig(name, hidden=8, heads=2, conditioned=True, metric="acceleration", knob_branch=4, **options)


def _warm(name: str, windows: WindowBatch) -> tuple[torch.nn.Module, torch.nn.Module]:
    """A perturbed baseline and a knob-branch Edit_ model warm-started from it."""
    torch.manual_seed(0)
    baseline = build_model(ModelConfig(name, hidden=8, heads=2), Normalization.fit(windows))
    with torch.no_grad():
        for p in baseline.parameters():
            p.add_(0.05 * torch.randn_like(p))
    model = build_model(_branch_config(name), baseline.normalization)
    warm_start(model, baseline)
    return baseline.eval(), model.eval()


def test_a_knob_branch_reads_the_request_relative_and_is_not_built_for_idm_or_a_per_event_lstm_idm():
    assert _branch_config("lstm_idm").request == "relative" and _branch_config("lstm").request == "relative"
    assert ModelConfig("lstm", knob_branch=4).knob_branch == 0  # a baseline has no knob
    for name, wrong in (
        ("lstm", {"request": "absolute"}),
        ("lstm_idm", {"idm_per_step": False}),
        ("lstm_idm", {"idm_step_correction": False}),
    ):
        with pytest.raises(ValueError, match="knob branch"):
            _branch_config(name, **wrong)
    with pytest.raises(ValueError, match="knob branch"):
        ModelConfig("idm", conditioned=True, metric="speed", knob_branch=4)
    with pytest.raises(ValueError, match="width"):
        ModelConfig("lstm", conditioned=True, metric="speed", knob_branch=-1)


@pytest.mark.parametrize("name", ARCHITECTURES)
def test_a_warm_knob_branch_model_is_its_baseline_at_factor_1_whatever_the_branch_learned(name, windows):
    baseline, model = _warm(name, windows)
    assert model.knob.cell.weight_hh.abs().min() > 0  # the branch keeps its own start: a zero cell never learns
    assert not model.knob.step_head.weight.any() and not model.knob.event_head.weight.any()
    observed = model.observed_psi(windows.history)
    args = (windows.history, windows.leader_speed, windows.dt)
    with torch.no_grad(), fastpath.disabled():  # the branch model runs the plain loop: so does its baseline here
        want = rollout(baseline, *args).command
        for p in model.knob.parameters():  # as if trained: the branch now moves the command
            p.add_(0.3 * torch.randn_like(p))
        # to float32 rounding: the relative request reaches the branch as z(psi(z)) of up to about 1e-6, not
        # exactly 0, and the closed loop carries it on (measured: 2e-6 m/s^2 for the LSTMs, 1.5e-4 for the
        # Transformer's, here with a randomly perturbed branch)
        atol = 1e-3 if name == "transformer" else 1e-5
        torch.testing.assert_close(rollout(model, *args, observed).command, want, rtol=0, atol=atol)
        moved = rollout(model, *args, observed * 1.5).command
    assert (moved - want).abs().max() > 0.05


@pytest.mark.parametrize("name", ARCHITECTURES)
def test_knob_only_training_of_a_knob_branch_model_moves_the_branch_alone(name, windows):
    _, model = _warm(name, windows)
    masks = psi_weight_masks(model)
    branch = {n for n, _ in model.named_parameters() if n.startswith("knob.")}
    assert branch and {n for n, mask in masks.items() if mask.any()} == branch
    assert all(masks[n].all() for n in branch)


@pytest.mark.parametrize("name", ARCHITECTURES)
def test_the_lstm_fast_paths_leave_a_knob_branch_model_to_the_plain_loop(name, windows):
    """The Transformer's training fast path runs its own begin/step and takes a branch (its equivalence and
    memory: tests/test_physics_speed_equivalence.py); the LSTMs' fast paths are written for the plain cells."""
    _, model = _warm(name, windows)
    psi = model.observed_psi(windows.history) * 1.2
    assert fastpath.inference_step(model, windows.history, psi, 10) is None
    trained = fastpath.rollout(model, windows.history, windows.leader_speed, windows.dt, psi)
    assert (trained is None) == (name != "transformer")


def test_the_plain_loop_trains_a_knob_branch_through_the_closed_loop(windows):
    """The branch's gradients reach it through the frozen network's closed loop (the Transformer's, the deepest)."""
    _, model = _warm("transformer", windows)
    with torch.no_grad():
        for p in model.knob.parameters():
            p.add_(0.3 * torch.randn_like(p))
    psi = model.observed_psi(windows.history) * 1.3
    out = rollout(model, windows.history, windows.leader_speed, windows.dt, psi)
    out.gap.square().mean().backward()
    assert model.knob.step_head.weight.grad.abs().max() > 0 and model.knob.encoder.weight_hh_l0.grad.abs().max() > 0
