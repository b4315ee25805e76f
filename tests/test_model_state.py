"""Each architecture's typed state: what ``begin`` returns and ``step`` takes and returns, field by field; the
transformer's fixed-capacity cache in the model's own PyTorch step; and the one-way dependency of the fast paths
on the models."""

from __future__ import annotations

import math

import pytest
import torch

from editfollower.core import fastpath
from editfollower.core.physics import IDMParams
from editfollower.data.windows import Normalization, WindowBatch, make_windows
from editfollower.models import ModelConfig, build_model
from editfollower.models.idm import IDMState
from editfollower.models.lstm import LSTMFollower, LSTMState
from editfollower.models.lstm_idm import LSTMIDMFollower, LSTMIDMState
from editfollower.models.transformer import KVCache, SlotCache, TransformerFollower, TransformerState
from tests.helpers import make_event

B, HIDDEN, KNOB = 3, 8, 4


@pytest.fixture(scope="module")
def windows() -> WindowBatch:
    events = [make_event(f"test/rec/{i}-2/0", n=200, seed=i, follower=str(i)) for i in range(2)]
    return make_windows(events, stride_s=2.0).select(torch.arange(B))


def _model(config: ModelConfig, windows: WindowBatch) -> torch.nn.Module:
    torch.manual_seed(0)
    model = build_model(config, Normalization.fit(windows))
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model.eval()


def _begin_and_step(model, windows: WindowBatch):
    psi = windows.psi[model.config.metric] if model.config.conditioned else None
    with torch.no_grad():
        state = model.begin(windows.history, psi)
        command, after = model.step(state, windows.history[:, -1])
    assert command.shape == (B,) and type(after) is type(state)
    return state, after


def _shapes(state) -> dict[str, tuple[int, ...] | None]:
    return {f: None if v is None else tuple(v.shape) for f, v in zip(state._fields, state, strict=True)}


@pytest.mark.parametrize("knob, request_", [(0, "absolute"), (0, "relative"), (KNOB, "relative")])
def test_lstm_state(windows, knob, request_):
    config = ModelConfig(
        "lstm", conditioned=True, metric="acceleration", hidden=HIDDEN, knob_branch=knob, request=request_
    )
    state, after = _begin_and_step(_model(config, windows), windows)
    assert isinstance(state, LSTMState)
    branch = (B, KNOB) if knob else None
    assert _shapes(state) == {
        "h": (B, HIDDEN),
        "c": (B, HIDDEN),
        "knob_h": branch,
        "knob_c": branch,
        "knob_event": (B, 1) if knob else None,
        "psi": (B,),
    }
    assert not torch.equal(after.h, state.h) and torch.equal(after.psi, state.psi)
    if knob:  # the event's offset is constant, the branch's cell moves
        assert torch.equal(after.knob_event, state.knob_event) and not torch.equal(after.knob_h, state.knob_h)
    baseline, _ = _begin_and_step(_model(ModelConfig("lstm", hidden=HIDDEN), windows), windows)
    assert baseline.psi is None and baseline.knob_h is None


@pytest.mark.parametrize(
    "options, used",
    [
        ({}, {"h", "c", "idm_raw", "psi"}),  # per step, correcting
        ({"idm_step_correction": False}, {"h", "c", "psi"}),  # re-estimating: no event parameters to correct
        ({"idm_per_step": False}, {"idm_params"}),  # per event: the parameters begin chose
        ({"knob_branch": KNOB}, {"h", "c", "idm_raw", "knob_h", "knob_c", "psi"}),
    ],
)
def test_lstm_idm_state_holds_what_its_configuration_uses(windows, options, used):
    config = ModelConfig("lstm_idm", conditioned=True, metric="acceleration", hidden=HIDDEN, **options)
    model = _model(config, windows)
    state, after = _begin_and_step(model, windows)
    assert isinstance(state, LSTMIDMState)
    assert {f for f, v in zip(state._fields, state, strict=True) if v is not None} == used
    if "idm_params" in used:
        assert isinstance(state.idm_params, IDMParams) and state.idm_params.T.shape == (B,)
        assert after is state  # nothing changes per event
    else:
        assert state.idm_raw is None or (state.idm_raw.shape == (B, 6) and torch.equal(after.idm_raw, state.idm_raw))
    psi = windows.psi["acceleration"]
    with torch.no_grad():  # the event's parameters, whichever form the state keeps them in
        got = model.idm_parameters(windows.history, psi)
        if state.idm_params is not None:
            want = state.idm_params
        elif state.idm_raw is not None:
            want = IDMParams.from_raw(state.idm_raw)
        else:  # re-estimated from the cell's state by the event's heads
            want = IDMParams.from_raw(model.raw_params(state.h, state.psi))
    assert all(torch.equal(got.as_dict()[k], v) for k, v in want.as_dict().items())


def test_idm_state(windows):
    state, after = _begin_and_step(_model(ModelConfig("idm"), windows), windows)
    assert isinstance(state, IDMState) and after is state and state.idm_params.T.dim() == 0  # global parameters
    edit, _ = _begin_and_step(_model(ModelConfig("idm", conditioned=True, metric="headway"), windows), windows)
    assert edit.idm_params.T.shape == (B,)


@pytest.mark.parametrize("knob", [0, KNOB])
def test_transformer_state_and_its_caches(windows, knob):
    config = ModelConfig(
        "transformer", conditioned=True, metric="speed", hidden=HIDDEN, heads=2, decoder_layers=2, knob_branch=knob
    )
    state, after = _begin_and_step(_model(config, windows), windows)
    assert isinstance(state, TransformerState) and state.position == windows.history.shape[1]
    assert after.position == state.position + 1 and len(state.caches) == 2
    assert all(isinstance(cache, KVCache) for cache in state.caches)
    assert (state.knob_h is not None) == bool(knob) and (state.knob_event is not None) == bool(knob)


def _observations(windows: WindowBatch, steps: int) -> list[torch.Tensor]:
    """The recorded (B, 4) ``[gap, v_leader, v_follower, dv]`` of the first horizon steps: a known loop."""
    v_leader, v_follower = windows.leader_speed[:, :steps], windows.speed[:, :steps]
    rows = torch.stack([windows.gap[:, :steps], v_leader, v_follower, v_leader - v_follower], -1)
    return list(rows.unbind(1))


@pytest.mark.parametrize("knob", [0, KNOB])
def test_the_slot_cache_gives_the_growing_cache_numbers_in_the_model_own_step(windows, knob):
    """SlotCache (the ONNX export's state) in the model's own PyTorch step: the KVCache commands to float
    rounding within its capacity, then NaN."""
    config = ModelConfig(
        "transformer", conditioned=True, metric="speed", hidden=HIDDEN, heads=2, decoder_layers=2, knob_branch=knob
    )
    model = _model(config, windows)
    psi, steps, capacity = windows.psi["speed"], 12, 10
    commands: dict[str, list[torch.Tensor]] = {"slot": [], "grown": []}
    with torch.no_grad():
        for kind, cache in (("slot", SlotCache.empty(capacity)), ("grown", KVCache)):
            state = model.begin(windows.history, psi, cache=cache)
            for observation in _observations(windows, steps):
                command, state = model.step(state, observation)
                commands[kind].append(command)
            if kind == "slot":
                assert all(isinstance(c, SlotCache) for c in state.caches)
                assert bool((state.caches[0].slot == steps).all())
    slot, grown = torch.stack(commands["slot"], 1), torch.stack(commands["grown"], 1)
    assert float(grown.std()) > 0.01  # commands that move
    torch.testing.assert_close(slot[:, :capacity], grown[:, :capacity], rtol=0, atol=1e-6)
    assert torch.isnan(slot[:, capacity:]).all()  # no slot left: NaN, never a silently wrong command


def test_fast_paths_are_registered_by_the_model_modules_and_never_import_a_model():
    for cls in (LSTMFollower, LSTMIDMFollower, TransformerFollower):
        with fastpath.enabled():
            assert fastpath.find(object.__new__(cls)) is not None, cls
    from tests.test_layers import package_arrows

    into_models = [
        str(a)
        for a in package_arrows()
        if a.source.startswith("models.fastpath") and a.target.startswith("models")
        if not a.target.startswith("models.fastpath")
    ]
    assert not into_models, into_models


def test_the_slot_cache_position_resumes_its_slot():
    k = torch.zeros(2, 2, 5, 4)
    memory = torch.zeros(2, 2, 7, 4)
    cache = SlotCache.resume(k, k.clone(), memory, memory.clone(), torch.tensor([9, 11]))
    assert cache.slot.tolist() == [2, 4] and math.isclose(cache.scale, 0.5)
