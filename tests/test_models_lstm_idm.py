"""Per-step ``lstm_idm`` corrects the event's IDM parameters; checkpoints of the earlier re-estimating form still
load and drive as they were trained."""

from __future__ import annotations

import pytest
import torch

from editfollower.core import fastpath
from editfollower.core.physics import reference_rollout, rollout
from editfollower.data.windows import Normalization, WindowBatch, make_windows
from editfollower.models import ModelConfig, build_model
from editfollower.models.checkpoint import checkpoint_payload, load_checkpoint, save_checkpoint
from editfollower.training.warm_start import warm_start
from tests.helpers import make_event


@pytest.fixture(scope="module")
def windows() -> WindowBatch:
    events = [make_event(f"test/rec/{i}-2/0", n=200, seed=i, follower=str(i)) for i in range(3)]
    return make_windows(events, stride_s=2.0)


def _perturbed(config: ModelConfig, windows: WindowBatch) -> torch.nn.Module:
    torch.manual_seed(0)
    model = build_model(config, Normalization.fit(windows))
    with torch.no_grad():
        for name, p in model.named_parameters():
            if not name.startswith("step_"):  # an untrained correction (and its slope in psi) is zero
                p.add_(0.05 * torch.randn_like(p))
    return model.eval()


@pytest.mark.parametrize("conditioned", [False, True])
def test_an_untrained_per_step_model_drives_as_the_per_event_one_then_its_correction_moves_it(conditioned, windows):
    options = {"conditioned": conditioned, "metric": "speed" if conditioned else None, "hidden": 8}
    per_step = _perturbed(ModelConfig(name="lstm_idm", **options), windows)
    per_event = build_model(ModelConfig(name="lstm_idm", idm_per_step=False, **options), per_step.normalization)
    shared = {k: v for k, v in per_step.state_dict().items() if k in per_event.state_dict()}
    per_event.load_state_dict(shared)
    psi = windows.psi["speed"] * torch.linspace(0.5, 1.5, len(windows)) if conditioned else None
    args = (windows.history, windows.leader_speed, windows.dt, psi)
    with torch.no_grad():
        event = rollout(per_event, *args).speed
        torch.testing.assert_close(rollout(per_step, *args).speed, event, rtol=0, atol=1e-5)
        per_step.step_head.bias.add_(0.5)  # a correction of every raw parameter
        assert (rollout(per_step, *args).speed - event).abs().max() > 0.1


def test_a_warm_started_per_step_edit_model_starts_without_a_knob_slope(windows):
    baseline = _perturbed(ModelConfig(name="lstm_idm", hidden=8), windows)
    model = build_model(
        ModelConfig(name="lstm_idm", hidden=8, conditioned=True, metric="speed"), baseline.normalization
    )
    warm_start(model, baseline)
    assert not model.step_slope_head.weight.any() and not model.step_slope_head.bias.any()
    torch.testing.assert_close(model.step_head.weight, baseline.step_head.weight)


@pytest.mark.parametrize("conditioned", [False, True])
def test_a_checkpoint_of_the_re_estimating_form_loads_as_trained_and_runs_the_plain_loop(
    conditioned, windows, tmp_path
):
    metric = "speed" if conditioned else None
    old = _perturbed(
        ModelConfig(name="lstm_idm", hidden=8, conditioned=conditioned, metric=metric, idm_step_correction=False),
        windows,
    )
    assert old.step_head is None and old.step_slope_head is None
    payload = checkpoint_payload(old, {}, "fp")
    del payload["run_config"]["model"]["idm_step_correction"]  # as written before the field existed
    loaded = load_checkpoint(save_checkpoint(tmp_path / "old.pt", payload)).model
    assert loaded.config.idm_step_correction is False and loaded.step_head is None
    psi = windows.psi["speed"] if conditioned else None
    history, leader = windows.history, windows.leader_speed
    with torch.no_grad():
        assert fastpath.rollout(loaded, history, leader, windows.dt, psi) is None  # the fast path declines
        assert fastpath.inference_step(loaded, history, psi, leader.shape[1]) is None
        want = reference_rollout(old, history, leader, windows.dt, psi).speed
        torch.testing.assert_close(rollout(loaded, history, leader, windows.dt, psi).speed, want)


def test_the_correction_field_has_one_value_where_no_model_reads_it():
    stored = ModelConfig(name="lstm_idm", idm_per_step=False).to_dict()
    del stored["idm_step_correction"]  # a per-event checkpoint from before the field
    assert ModelConfig.from_dict(stored) == ModelConfig(name="lstm_idm", idm_per_step=False)
    assert ModelConfig(name="lstm", idm_step_correction=False).idm_step_correction is True
