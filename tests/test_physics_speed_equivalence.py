"""The fast paths give the numbers of the plain modules, and the switch turns them off.

Fast paths (:mod:`editfollower.core.fastpath`): the forward-only inference steps of ``lstm`` and per-step
``lstm_idm``, which :func:`~editfollower.core.physics.rollout` runs without gradients, and the training rollouts of
per-step ``lstm_idm`` and the ``transformer``, which it runs with them. Reference:
:func:`~editfollower.core.physics.reference_rollout` driving the plain models (nn.LSTM, nn.LSTMCell, the IDM). Compared
in float64 (where only rounding can differ) and in float32 at the default sizes; where the IDM's guards act
(closing in below the gap floor, stops, the clamps, the speed-ratio cap). The plain closed loop itself,
gradients included, is compared with the reference for every model.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from editfollower.core import fastpath
from editfollower.core.definitions import GAP_FLOOR
from editfollower.core.physics import ACCEL_LIMIT, MAX_SPEED_RATIO, IDMParams, Rollout, reference_rollout, rollout
from editfollower.data.windows import Normalization, WindowBatch, make_windows
from editfollower.models import ModelConfig, build_model
from editfollower.models.fastpath import lstm_idm as fast_lstm_idm
from editfollower.models.fastpath.lstm import LSTMInference
from editfollower.models.fastpath.lstm_idm import LSTMIDMInference
from editfollower.models.lstm import LSTMFollower
from tests.helpers import make_event

MODELS = ("idm", "lstm", "lstm_idm", "transformer")
FIELDS = ("speed", "gap", "acceleration", "command")


@pytest.fixture(scope="module")
def windows() -> WindowBatch:
    events = [make_event(f"test/rec/{i}-2/0", n=200, seed=i, follower=str(i)) for i in range(3)]
    return make_windows(events, stride_s=2.0)  # a few windows of 40 + 110 steps


def _model(name: str, conditioned: bool | str, windows: WindowBatch, dtype: torch.dtype, **options) -> torch.nn.Module:
    """conditioned: False, True (the architecture's default request) or a request (``relative``, ``absolute``)."""
    if isinstance(conditioned, str):
        conditioned, options = True, {**options, "request": conditioned}
    config = ModelConfig(name=name, conditioned=conditioned, metric="speed" if conditioned else None, **options)
    torch.manual_seed(0)
    model = build_model(config, Normalization.fit(windows)).to(dtype)
    with torch.no_grad():  # move away from the initial values so that no gate or bound sits at a special point
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model


def _inputs(model, windows: WindowBatch, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    psi = windows.psi["speed"].to(dtype) if model.config.conditioned else None
    return windows.history.to(dtype), windows.leader_speed.to(dtype), psi


def _run(model, windows: WindowBatch, path: str, dtype: torch.dtype) -> tuple[Rollout, dict]:
    """Rollout by ``path`` ('rollout' or 'reference') and the gradients of a loss using all four outputs."""
    model.zero_grad()
    history, leader, psi = _inputs(model, windows, dtype)
    run = rollout if path == "rollout" else reference_rollout
    out = run(model, history, leader, windows.dt, psi)
    weights = torch.Generator().manual_seed(1)
    terms = [torch.rand(windows.speed.shape, generator=weights, dtype=dtype) for _ in range(4)]
    loss = (
        (terms[0] * (out.speed - windows.speed.to(dtype)) ** 2).mean()
        + (terms[1] * (out.gap - windows.gap.to(dtype)) ** 2).mean()
        + (terms[2] * out.acceleration**2).mean()
        + (terms[3] * out.command).mean()
    )
    loss.backward()
    return out, {k: p.grad.clone() for k, p in model.named_parameters() if p.grad is not None}


def _no_grad(model, windows: WindowBatch, dtype: torch.dtype, fast: bool) -> Rollout:
    """``rollout`` without gradients, its fast path on or off."""
    history, leader, psi = _inputs(model, windows, dtype)
    with torch.no_grad(), fastpath.enabled() if fast else fastpath.disabled():
        return rollout(model, history, leader, windows.dt, psi)


def _assert_close(got: Rollout, want: Rollout, rtol: float, atol: float) -> None:
    for field in FIELDS:
        torch.testing.assert_close(getattr(got, field), getattr(want, field), rtol=rtol, atol=atol, msg=field)


@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("conditioned", [False, "absolute", "relative"])
def test_rollout_equals_reference_with_gradients_float64(name, conditioned, windows):
    """The training path (autograd through the plain modules) is the reference loop: outputs and every gradient."""
    model = _model(name, conditioned, windows, torch.float64, hidden=8, heads=2)
    got, want = _run(model, windows, "rollout", torch.float64), _run(model, windows, "reference", torch.float64)
    _assert_close(got[0], want[0], rtol=1e-12, atol=1e-12)
    assert got[1].keys() == want[1].keys() and len(want[1]) == len(list(model.parameters()))
    for key, grad in want[1].items():
        torch.testing.assert_close(got[1][key], grad, rtol=1e-10, atol=1e-12, msg=key)


def test_rollout_passes_a_gradient_with_respect_to_the_data(windows):
    model = _model("lstm", True, windows, torch.float64, hidden=8)
    history = windows.history.double().requires_grad_()
    out = rollout(model, history, windows.leader_speed.double(), windows.dt, windows.psi["speed"].double())
    out.gap.sum().backward()
    assert history.grad is not None and history.grad[:, -1, 0].abs().min() > 0  # the start gap moves every gap


def _guard_windows(windows: WindowBatch) -> WindowBatch:
    """The windows five times over, four copies moved to where idm_acceleration's guards act: closing in at
    gaps below GAP_FLOOR (the output clamp, the gap floor, speeds reaching 0), near standstill with a leader
    speed dipping below 0, far above v0 (the speed-ratio cap), and a leader pulling away fast (s* below s0,
    the relu at 0)."""
    copies = [windows.map(lambda x: x.clone()) for _ in range(5)]
    n = len(windows)
    closing, standstill, fast, pulling = copies[1:]
    h = closing.history
    h[:, :, 0] = torch.linspace(0.05, 1.5, n, dtype=h.dtype).unsqueeze(1)
    h[:, :, 2] = h[:, :, 1] + 3.0
    for batch, scale in ((standstill, 0.02), (fast, 1.0), (pulling, 0.5)):
        batch.history[:, :, 1:3] *= scale
        batch.leader_speed.mul_(scale)
    standstill.history[:, :, 0] = torch.linspace(0.05, 1.0, n, dtype=h.dtype).unsqueeze(1)  # brakes to a stop
    standstill.leader_speed.sub_(0.35)  # some leader speeds below 0
    fast.history[:, :, 1:3] += 52.0
    fast.leader_speed.add_(52.0)
    fast.history[:, :, 0] = 120.0
    pulling.history[:, :, 1] += 15.0
    pulling.leader_speed.add_(15.0)
    pulling.history[:, :, 0] = 40.0
    for batch in copies:
        batch.history[:, :, 3] = batch.history[:, :, 1] - batch.history[:, :, 2]
    return WindowBatch(
        **{
            f.name: torch.cat([getattr(b, f.name) for b in copies])
            for f in dataclasses.fields(WindowBatch)
            if f.name not in ("psi", "dt")
        },
        psi={k: torch.cat([b.psi[k] for b in copies]) for k in windows.psi},
        dt=windows.dt,
    )


def _lstm_idm(windows: WindowBatch, conditioned: bool, per_step: bool, low_v0: bool, dtype: torch.dtype, **sizes):
    model = _model("lstm_idm", conditioned, windows, dtype, idm_per_step=per_step, **sizes)
    if low_v0:  # v0 ~ 12 m/s, delta ~ 1.3, s0 ~ 0.15 m: the speed-ratio cap and the gap floor act without the
        # output clamp hiding them
        values = {"v0": 12.0, "T": 1.0, "a": 0.8, "b": 1.5, "delta": 1.3, "s0": 0.15}
        with torch.no_grad():
            model.param_head.bias.copy_(IDMParams.raw_from_values(values))
    return model


def _guarded_model(name: str, conditioned: bool, windows: WindowBatch, dtype: torch.dtype, **sizes):
    """``lstm``, or ``lstm_idm`` (per step) with parameters where the IDM's guards act (see :func:`_lstm_idm`)."""
    if name == "lstm":
        return _model("lstm", conditioned, windows, dtype, **sizes)
    return _lstm_idm(windows, conditioned, per_step=True, low_v0=True, dtype=dtype, **sizes)


@pytest.mark.parametrize("name", ["lstm", "lstm_idm"])
@pytest.mark.parametrize("conditioned", [False, "absolute", "relative"])
def test_inference_fast_path_equals_reference_float64_where_the_guards_act(name, conditioned, windows):
    guard = _guard_windows(windows)
    model = _guarded_model(name, conditioned, guard, torch.float64, hidden=8)
    history, leader, psi = _inputs(model, guard, torch.float64)
    with torch.no_grad():
        want = reference_rollout(model, history, leader, guard.dt, psi)
        step = fastpath.inference_step(model, history, psi, leader.shape[1])
    assert isinstance(step, LSTMInference if name == "lstm" else LSTMIDMInference)  # the fast path runs
    if name == "lstm_idm":  # the guards do act: gap below the floor, a stop, the output clamp, the speed-ratio cap
        assert (want.gap < GAP_FLOOR).any() and (want.speed == 0).any()
        assert (want.command.abs() == ACCEL_LIMIT).any() and (want.command.abs() < ACCEL_LIMIT).all(dim=1).any()
        n = len(windows)
        v0 = model.idm_parameters(history, psi).v0
        assert (want.speed[3 * n : 4 * n] > MAX_SPEED_RATIO * v0[3 * n : 4 * n, None]).any()
    _assert_close(_no_grad(model, guard, torch.float64, fast=True), want, rtol=1e-10, atol=1e-10)


def _count_made(monkeypatch, cls: type) -> list:
    """Record every instance of ``cls`` made from now on (a fast path's object: the fast path ran)."""
    made = []
    original = cls.__init__

    def counted(self, *args):
        made.append(self)
        original(self, *args)

    monkeypatch.setattr(cls, "__init__", counted)
    return made


@pytest.mark.parametrize("conditioned", [False, "absolute", "relative"])
@pytest.mark.parametrize("guarded", [False, "absolute", "relative"])
@pytest.mark.parametrize("cah", [False, True])
def test_lstm_idm_training_fast_path_equals_reference_float64(conditioned, guarded, cah, windows, monkeypatch):
    """Per-step ``lstm_idm``'s training rollout (one autograd node, IDM derivatives by autograd through
    idm_acceleration) gives the plain loop's outputs and every gradient, also where the IDM's guards act and
    with the ACC model (``cah``); switched off or per event, the plain loop runs."""
    made = _count_made(monkeypatch, fast_lstm_idm.DecoderStep)
    batch = _guard_windows(windows) if guarded else windows
    model = _lstm_idm(batch, conditioned, per_step=True, low_v0=guarded, dtype=torch.float64, hidden=8, cah=cah)
    got = _run(model, batch, "rollout", torch.float64)
    assert len(made) == 1  # the fast path ran
    want = _run(model, batch, "reference", torch.float64)
    if guarded:  # the clamps and the stop act inside the loop whose adjoint is hand-written
        assert (want[0].command.abs() == ACCEL_LIMIT).any() and (want[0].speed == 0).any()
    _assert_close(got[0], want[0], rtol=1e-12, atol=1e-12)
    assert got[1].keys() == want[1].keys() and len(want[1]) == len(list(model.parameters()))
    for key, grad in want[1].items():
        torch.testing.assert_close(got[1][key], grad, rtol=1e-9, atol=1e-11, msg=key)
    with fastpath.disabled():
        _run(model, batch, "rollout", torch.float64)
    per_event = _lstm_idm(batch, conditioned, per_step=False, low_v0=guarded, dtype=torch.float64, hidden=8)
    _run(per_event, batch, "rollout", torch.float64)
    assert len(made) == 1


@pytest.mark.parametrize("name", ["lstm", "lstm_idm"])
def test_inference_fast_path_equals_reference_float32_default_size(name, windows):
    guard = _guard_windows(windows)
    model = _guarded_model(name, True, guard, torch.float32)  # ModelConfig's default sizes
    history, leader, psi = _inputs(model, guard, torch.float32)
    with torch.no_grad():
        want = reference_rollout(model, history, leader, guard.dt, psi)
    # acceleration is (v[k+1] - v[k]) / dt: one float32 ulp of a 20 m/s speed is 2e-6 m/s, i.e. 2e-5 m/s^2
    _assert_close(_no_grad(model, guard, torch.float32, fast=True), want, rtol=1e-5, atol=1e-4)


def test_the_switch_turns_every_fast_path_off(windows, monkeypatch):
    """``EDITFOLLOWER_FAST_PATHS=0`` (read at call time) and ``fastpath.disabled()`` give the plain modules' exact
    numbers; ``fastpath.enabled()`` overrides the variable; models without a fast path get none."""
    model = _model("lstm", True, windows, torch.float32, hidden=8)
    history, leader, psi = _inputs(model, windows, torch.float32)
    with torch.no_grad():
        plain = reference_rollout(model, history, leader, windows.dt, psi)
        assert fastpath.is_enabled() and fastpath.inference_step(model, history, psi, 5) is not None
        monkeypatch.setenv(fastpath.ENV, "0")
        assert not fastpath.is_enabled() and fastpath.inference_step(model, history, psi, 5) is None
        off = rollout(model, history, leader, windows.dt, psi)
        with fastpath.enabled():
            assert fastpath.has_inference(model)
        monkeypatch.delenv(fastpath.ENV)
        with fastpath.disabled():
            assert not fastpath.has_inference(model)
            disabled = rollout(model, history, leader, windows.dt, psi)
        assert fastpath.has_inference(model)
    for field in FIELDS:
        assert torch.equal(getattr(off, field), getattr(plain, field))
        assert torch.equal(getattr(disabled, field), getattr(plain, field))
    for name in ("transformer", "idm"):
        assert not fastpath.has_inference(_model(name, False, windows, torch.float32, hidden=8, heads=2))
    per_event = _model("lstm_idm", True, windows, torch.float32, hidden=8, idm_per_step=False)
    assert fastpath.inference_step(per_event, history, psi, 5) is None  # its horizon is the IDM alone

    class ChangedLSTM(LSTMFollower):  # a changed architecture: registered per exact class, so no fast path
        pass

    changed = ChangedLSTM(model.config, model.normalization)
    assert not fastpath.has_inference(changed)


def test_a_registered_training_rollout_runs_with_gradients_unless_switched_off(windows):
    """The training kind: :func:`~editfollower.core.physics.rollout` hands a registered class's rollout over (with
    gradients only), takes the plain loop where it declines or the switch is off."""

    class Accelerated(LSTMFollower):
        pass

    model = _model("lstm", False, windows, torch.float64, hidden=8)
    accelerated = Accelerated(model.config, model.normalization).double()
    accelerated.load_state_dict(model.state_dict())
    calls = []

    def fast_rollout(policy, history, leader_speed, dt, psi):
        calls.append(policy)
        return None if len(calls) > 1 else reference_rollout(policy, history, leader_speed, dt, psi)

    fastpath.register(Accelerated, rollout=fast_rollout)
    history, leader, _ = _inputs(model, windows, torch.float64)
    want = reference_rollout(model, history, leader, windows.dt)
    _assert_close(rollout(accelerated, history, leader, windows.dt), want, rtol=0, atol=0)  # the fast rollout
    _assert_close(rollout(accelerated, history, leader, windows.dt), want, rtol=1e-12, atol=1e-12)  # declined
    with fastpath.disabled():
        rollout(accelerated, history, leader, windows.dt)
    with torch.no_grad():  # no inference kind registered for the class: the plain loop
        rollout(accelerated, history, leader, windows.dt)
    assert calls == [accelerated, accelerated]


@pytest.mark.parametrize("conditioned", [False, "absolute", "relative"])
def test_transformer_training_cache_equals_the_plain_cache_float64(conditioned, windows, monkeypatch):
    """The Transformer's training fast path (preallocated cache, hand-written attention backward) runs under
    rollout with gradients and gives the plain KVCache's outputs and gradients; switched off, the plain cache."""
    from editfollower.models.fastpath import transformer as fast_transformer

    model = _model("transformer", conditioned, windows, torch.float64, hidden=8, heads=2)
    caches = _count_made(monkeypatch, fast_transformer.TrainingCache)
    got = _run(model, windows, "rollout", torch.float64)
    assert len(caches) == model.config.decoder_layers  # the fast path ran
    want = _run(model, windows, "reference", torch.float64)
    _assert_close(got[0], want[0], rtol=1e-12, atol=1e-12)
    for key, grad in want[1].items():
        torch.testing.assert_close(got[1][key], grad, rtol=1e-10, atol=1e-12, msg=key)
    with fastpath.disabled():
        _run(model, windows, "rollout", torch.float64)
    assert len(caches) == model.config.decoder_layers  # switched off: the plain cache


def test_transformer_training_cache_trains_a_frozen_network_s_knob_branch_and_frees_its_caches(windows, monkeypatch):
    """Knob-only, the encoder wants no gradient and no sink backward collects the cross-attention's: the fast path
    still gives the plain loop's outputs and branch gradients, and after the backward no layer cache stays alive
    (before, the saved queries' graph held its cache in a cycle: about 0.17 GB a batch)."""
    import gc

    from editfollower.models.fastpath import transformer as fast_transformer

    model = _model("transformer", "relative", windows, torch.float64, hidden=8, heads=2, knob_branch=4)
    for name, p in model.named_parameters():
        p.requires_grad_(name.startswith("knob."))
    got = _run(model, windows, "rollout", torch.float64)
    want = _run(model, windows, "reference", torch.float64)
    _assert_close(got[0], want[0], rtol=1e-12, atol=1e-12)
    assert want[1] and set(got[1]) == set(want[1])
    for key, grad in want[1].items():
        torch.testing.assert_close(got[1][key], grad, rtol=1e-10, atol=1e-12, msg=key)
    del got
    gc.collect()
    # type(), not isinstance(): isinstance reads __class__, which warns on torch.distributed's deprecated aliases
    assert not [o for o in gc.get_objects() if type(o) is fast_transformer.LayerCache]
    caches = _count_made(monkeypatch, fast_transformer.TrainingCache)
    _run(model, windows, "rollout", torch.float64)
    assert len(caches) == model.config.decoder_layers  # the fast path ran
