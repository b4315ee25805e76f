"""The fast training paths give the numbers of the plain step-by-step path.

Fast paths: ``physics.rollout`` (its stepped loop, and the fused path that runs a policy's hand-differentiated
step as one autograd node), the LSTM's fused encoder and decoder, and the transformer's preallocated KV cache with
hand-written attention backward. References: ``physics.reference_rollout`` (the original loop) driving the plain
modules (nn.LSTM, nn.LSTMCell; for the transformer, the original torch.cat cache with
scaled_dot_product_attention, re-implemented here on the same weights). Outputs and every parameter gradient are
compared in float64 (where only rounding can differ) and in float32 at ~1e-5.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
import torch.nn.functional as F

import editfollower.models.lstm as lstm_module
from editfollower.models import ModelConfig, build_model
from editfollower.models.base import bounded_acceleration
from editfollower.physics import ACCEL_LIMIT, MAX_SPEED_RATIO, MIN_GAP, IDMParams, Rollout, reference_rollout, rollout
from editfollower.windows import Normalization, WindowBatch, make_windows
from tests.helpers import make_event

MODELS = ("idm", "lstm", "lstm_idm", "transformer")


@pytest.fixture(scope="module")
def windows() -> WindowBatch:
    events = [make_event(f"test/rec/{i}-2/0", n=200, seed=i, follower=str(i)) for i in range(3)]
    return make_windows(events, stride_s=2.0)  # a few windows of 40 + 110 steps


def _model(name: str, conditioned: bool, windows: WindowBatch, dtype: torch.dtype, **options) -> torch.nn.Module:
    config = ModelConfig(name=name, conditioned=conditioned, metric="speed" if conditioned else None, **options)
    torch.manual_seed(0)
    model = build_model(config, Normalization.fit(windows)).to(dtype)
    with torch.no_grad():  # move away from the initial values so that no gate or bound sits at a special point
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model


def _split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:  # (B, T, D) -> (B, heads, T, D / heads)
    b, t, d = x.shape
    return x.view(b, t, heads, d // heads).transpose(1, 2)


class _OriginalTransformerDecoding:
    """The transformer's first decoding, on the same modules: the KV cache grows by torch.cat, attention is
    scaled_dot_product_attention, autograd does the rest."""

    def __init__(self, model: torch.nn.Module) -> None:
        self.model = model

    def begin(self, history: torch.Tensor, psi: torch.Tensor | None) -> dict:
        m = self.model
        n = history.shape[1]
        memory = m.encoder_norm(m.encoder(m.embed_history(m.inputs(history, psi)) + m.positions[:n]))
        caches = []
        for layer in m.decoder:
            k, v = layer.cross_kv(memory).chunk(2, dim=-1)
            caches.append({"memory_k": _split_heads(k, layer.heads), "memory_v": _split_heads(v, layer.heads)})
        return {"caches": caches, "position": n, "psi": psi}

    @staticmethod
    def _layer(layer: torch.nn.Module, x: torch.Tensor, cache: dict) -> torch.Tensor:
        heads = layer.heads
        q, k, v = layer.qkv(layer.norm_self(x)).chunk(3, dim=-1)
        cache["k"] = torch.cat([cache["k"], _split_heads(k, heads)], 2) if "k" in cache else _split_heads(k, heads)
        cache["v"] = torch.cat([cache["v"], _split_heads(v, heads)], 2) if "v" in cache else _split_heads(v, heads)
        attended = F.scaled_dot_product_attention(_split_heads(q, heads), cache["k"], cache["v"])
        x = x + layer.self_out(attended.transpose(1, 2).reshape(x.shape))
        q = _split_heads(layer.cross_q(layer.norm_cross(x)), heads)
        attended = F.scaled_dot_product_attention(q, cache["memory_k"], cache["memory_v"])
        x = x + layer.cross_out(attended.transpose(1, 2).reshape(x.shape))
        return x + layer.mlp(layer.norm_mlp(x))

    def step(self, state: dict, observation: torch.Tensor) -> tuple[torch.Tensor, dict]:
        m = self.model
        x_in = m.inputs(observation, state["psi"])
        x = (m.embed_step(x_in) + m.positions[state["position"]]).unsqueeze(1)
        for layer, cache in zip(m.decoder, state["caches"], strict=True):
            x = self._layer(layer, x, cache)
        h = m.decoder_norm(x.squeeze(1))
        state["position"] += 1
        return bounded_acceleration(m.head(torch.cat([h, x_in], dim=-1)).squeeze(-1)), state


def _run(model, windows: WindowBatch, path: str, dtype: torch.dtype, monkeypatch) -> tuple[Rollout, dict]:
    """Rollout by ``path`` ('fast' or 'reference') and the gradients of a loss using all four outputs."""
    model.zero_grad()
    history, leader = windows.history.to(dtype), windows.leader_speed.to(dtype)
    psi = windows.psi["speed"].to(dtype) if model.config.conditioned else None
    if path == "fast":
        monkeypatch.setattr(lstm_module, "FUSED_ENCODER", True)
        out = rollout(model, history, leader, windows.dt, psi)
    else:
        monkeypatch.setattr(lstm_module, "FUSED_ENCODER", False)
        policy = _OriginalTransformerDecoding(model) if model.config.name == "transformer" else model
        out = reference_rollout(policy, history, leader, windows.dt, psi)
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


def _compare(fast: tuple[Rollout, dict], reference: tuple[Rollout, dict], rtol: float, atol: float) -> None:
    for field in ("speed", "gap", "acceleration", "command"):
        torch.testing.assert_close(getattr(fast[0], field), getattr(reference[0], field), rtol=rtol, atol=atol)
    assert fast[1].keys() == reference[1].keys()
    for name, grad in reference[1].items():
        scale = grad.abs().max().clamp_min(1e-12)
        torch.testing.assert_close(fast[1][name] / scale, grad / scale, rtol=0, atol=10 * rtol, msg=name)


@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("conditioned", [False, True])
def test_fast_path_equals_reference_float64(name, conditioned, windows, monkeypatch):
    if name == "idm" and conditioned:
        pytest.skip("idm is a baseline only")
    model = _model(name, conditioned, windows, torch.float64, hidden=8, heads=2)
    reference = _run(model, windows, "reference", torch.float64, monkeypatch)
    fast = _run(model, windows, "fast", torch.float64, monkeypatch)
    _compare(fast, reference, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("name", ["lstm", "transformer"])
def test_fast_path_equals_reference_float32_default_size(name, windows, monkeypatch):
    model = _model(name, True, windows, torch.float32)  # ModelConfig's default sizes
    reference = _run(model, windows, "reference", torch.float32, monkeypatch)
    fast = _run(model, windows, "fast", torch.float32, monkeypatch)
    # acceleration is (v[k+1] - v[k]) / dt: one float32 ulp of a 20 m/s speed is 2e-6 m/s, i.e. 2e-5 m/s^2
    _compare(fast, reference, rtol=1e-5, atol=1e-4)


def test_transformer_two_layers_and_cache_growth(monkeypatch):
    """Two decoder layers, and a horizon longer than the preallocated cache (128 slots) so that it grows."""
    events = [make_event(f"test/rec/{i}-2/0", n=220, seed=i, follower=str(i)) for i in range(2)]
    long = make_windows(events, horizon_s=14.0)  # 140 horizon steps
    model = _model("transformer", True, long, torch.float64, hidden=8, heads=2, decoder_layers=2)
    _compare(
        _run(model, long, "fast", torch.float64, monkeypatch),
        _run(model, long, "reference", torch.float64, monkeypatch),
        rtol=1e-10,
        atol=1e-10,
    )


@pytest.mark.parametrize("name", ["lstm", "transformer"])
def test_fast_path_is_deterministic_and_no_grad_gives_the_same(name, windows, monkeypatch):
    model = _model(name, True, windows, torch.float32, hidden=8, heads=2)
    first, second = (_run(model, windows, "fast", torch.float32, monkeypatch) for _ in range(2))
    for field in ("speed", "gap", "acceleration", "command"):
        assert torch.equal(getattr(first[0], field), getattr(second[0], field))
    for key, grad in first[1].items():
        assert torch.equal(grad, second[1][key]), key
    with torch.no_grad():  # evaluation keeps nothing for a backward
        out = rollout(model, windows.history, windows.leader_speed, windows.dt, windows.psi["speed"])
    if name == "lstm":  # the forward-only inference step: the same arithmetic regrouped, equal to float rounding
        torch.testing.assert_close(out.speed, first[0].speed, rtol=0, atol=1e-5)
    else:
        assert torch.equal(out.speed, first[0].speed)


def test_lstm_gradient_with_respect_to_data_takes_the_stepped_path(windows):
    """A gradient with respect to the history is asked for: the fused path steps aside and autograd gives it."""
    model = _model("lstm", True, windows, torch.float64, hidden=8)
    history = windows.history.double().requires_grad_()
    out = rollout(model, history, windows.leader_speed.double(), windows.dt, windows.psi["speed"].double())
    out.gap.sum().backward()
    assert history.grad is not None and history.grad[:, -1, 0].abs().min() > 0  # the start gap moves every gap


def test_fused_lstm_encoder_equals_nn_lstm_including_input_gradient():
    torch.manual_seed(0)
    lstm = torch.nn.LSTM(5, 7, batch_first=True).double()
    x = torch.randn(4, 9, 5, dtype=torch.float64, requires_grad=True)
    h, c = lstm_module.lstm_final_state(lstm, x)
    (h.sum() + 2 * c.sum()).backward()
    fused = [x.grad.clone()] + [p.grad.clone() for p in lstm.parameters()]
    x.grad = None
    lstm.zero_grad()
    _, (h_ref, c_ref) = lstm(x)
    (h_ref[-1].sum() + 2 * c_ref[-1].sum()).backward()
    torch.testing.assert_close(h, h_ref[-1], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(c, c_ref[-1], rtol=1e-12, atol=1e-12)
    for got, want in zip(fused, [x.grad] + [p.grad for p in lstm.parameters()], strict=True):
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)


def test_two_layer_lstm_encoder_falls_back_to_nn_lstm():
    torch.manual_seed(0)
    lstm = torch.nn.LSTM(5, 7, num_layers=2, batch_first=True)
    x = torch.randn(3, 6, 5)
    h, c = lstm_module.lstm_final_state(lstm, x)
    _, (h_ref, c_ref) = lstm(x)
    assert torch.equal(h, h_ref[-1]) and torch.equal(c, c_ref[-1])


def test_second_backward_through_a_transformer_rollout_is_refused(windows):
    model = _model("transformer", True, windows, torch.float32, hidden=8, heads=2)
    out = rollout(model, windows.history, windows.leader_speed, windows.dt, windows.psi["speed"])
    out.speed.sum().backward(retain_graph=True)
    with pytest.raises(RuntimeError, match="transformer.py: the cached attention is differentiated once"):
        out.speed.sum().backward()


# --- lstm_idm: the fused decoder (per step) and the fused per-event IDM, where the IDM's guards act ---


def _guard_windows(windows: WindowBatch) -> WindowBatch:
    """The windows five times over, four copies moved to where idm_acceleration's guards act: closing in at
    gaps below MIN_GAP (the output clamp, the gap floor, speeds reaching 0), near standstill with a leader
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


def _lstm_idm(windows: WindowBatch, conditioned: bool, per_step: bool, low_v0: bool, dtype: torch.dtype):
    model = _model("lstm_idm", conditioned, windows, dtype, hidden=8, idm_per_step=per_step)
    if low_v0:  # v0 ~ 12 m/s, delta ~ 1.3, s0 ~ 0.15 m: the speed-ratio cap and the gap floor act without the
        # output clamp hiding them
        values = {"v0": 12.0, "T": 1.0, "a": 0.8, "b": 1.5, "delta": 1.3, "s0": 0.15}
        with torch.no_grad():
            model.param_head.bias.copy_(IDMParams.raw_from_values(values))
    return model


LSTM_IDM_CASES = [(c, s, v) for c in (False, True) for s in (True, False) for v in (False, True)]


def _case_id(case: tuple[bool, bool, bool]) -> str:
    conditioned, per_step, low_v0 = case
    return f"{'Edit_' if conditioned else ''}lstm_idm-{'step' if per_step else 'event'}{'-low_v0' if low_v0 else ''}"


@pytest.mark.parametrize("case", LSTM_IDM_CASES, ids=_case_id)
def test_fused_lstm_idm_equals_reference_where_the_guards_act(case, windows, monkeypatch):
    conditioned, per_step, low_v0 = case
    guard = _guard_windows(windows)
    model = _lstm_idm(guard, conditioned, per_step, low_v0, torch.float64)
    calls = []
    fused_begin = model.fused_begin
    monkeypatch.setattr(model, "fused_begin", lambda *args: calls.append(1) or fused_begin(*args))
    reference = _run(model, guard, "reference", torch.float64, monkeypatch)
    fast = _run(model, guard, "fast", torch.float64, monkeypatch)
    assert calls == [1]  # the fused path ran
    out = reference[0]
    n = len(windows)
    # the guards do act: gap below the floor, a stop, the output clamp, a relu at 0, the speed-ratio cap
    assert (out.gap[n : 2 * n] < MIN_GAP).any() and (out.speed == 0).any()
    assert (out.command.abs() == ACCEL_LIMIT).any() and (out.command.abs() < ACCEL_LIMIT).all(dim=1).any()
    with torch.no_grad():
        v0 = model.idm_parameters(guard.history.double(), guard.psi["speed"].double()).v0
    assert (out.speed[3 * n : 4 * n] > MAX_SPEED_RATIO * v0[3 * n : 4 * n, None]).any()
    _compare(fast, reference, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("case", LSTM_IDM_CASES, ids=_case_id)
def test_fused_lstm_idm_step_observation_gradient(case, windows):
    """One fused step's backward against autograd through ``step``: the gradient with respect to all four
    observation columns (through the LSTM input and the IDM's own gap, v, v_leader)."""
    conditioned, per_step, low_v0 = case
    guard = _guard_windows(windows)
    model = _lstm_idm(guard, conditioned, per_step, low_v0, torch.float64)
    history, psi = guard.history.double(), guard.psi["speed"].double() if conditioned else None
    observation = history[:, -1].clone()
    observation[::7, 1] = -0.2  # a leader speed below 0
    observation[3::11, 2] = -0.1  # a recorded follower speed below 0
    observation[5::13, :3] = torch.tensor([0.05, 0.1, 0.0])  # stopped at a gap below MIN_GAP
    d_command = torch.randn(len(observation), generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    step = model.fused_begin(history, psi, 1)
    with torch.no_grad():
        command = step.forward(0, observation)
    d_observation = step.backward(0, d_command)
    x = observation.clone().requires_grad_()
    reference, _ = model.step(model.begin(history, psi), x)
    (reference * d_command).sum().backward()
    torch.testing.assert_close(command, reference.detach(), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(d_observation, x.grad, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("name", ["lstm", "lstm_idm", "lstm_idm-event"])
@pytest.mark.parametrize("conditioned", [False, True])
def test_inference_path_equals_reference_float64_where_the_guards_act(name, conditioned, windows, monkeypatch):
    """Without gradients the encoder and ``fused_begin``'s decoder are forward-only inference cells (transposed
    layout, biases in the products): the reference's numbers to float64 rounding, through a stop, the gap floor
    and the clamps."""
    guard = _guard_windows(windows)
    if name == "lstm":
        model = _model("lstm", conditioned, guard, torch.float64, hidden=8)
    else:
        model = _lstm_idm(guard, conditioned, per_step=name == "lstm_idm", low_v0=True, dtype=torch.float64)
    reference = _run(model, guard, "reference", torch.float64, monkeypatch)[0]
    history, leader = guard.history.double(), guard.leader_speed.double()
    psi = guard.psi["speed"].double() if conditioned else None
    with torch.no_grad():
        step = model.fused_begin(history, psi, leader.shape[1])
        out = rollout(model, history, leader, guard.dt, psi)
    assert not step.need_grad
    if name != "lstm_idm-event":  # the per-event horizon is the IDM alone, already forward-only here
        assert type(step).__name__.startswith("_Inference")
        with pytest.raises(RuntimeError, match="no backward"):
            step.backward(0, torch.zeros(len(history), dtype=torch.float64))
    if name.startswith("lstm_idm"):
        assert (reference.gap < MIN_GAP).any() and (reference.speed == 0).any()
    for field in ("speed", "gap", "acceleration", "command"):
        torch.testing.assert_close(getattr(out, field), getattr(reference, field), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("per_step", [True, False])
def test_fused_lstm_idm_float32_default_size_and_no_grad(per_step, windows, monkeypatch):
    guard = _guard_windows(windows)
    model = _model("lstm_idm", True, guard, torch.float32, idm_per_step=per_step)  # default sizes
    reference = _run(model, guard, "reference", torch.float32, monkeypatch)
    fast = _run(model, guard, "fast", torch.float32, monkeypatch)
    _compare(fast, reference, rtol=1e-5, atol=1e-4)
    with torch.no_grad():  # evaluation keeps nothing for a backward
        out = rollout(model, guard.history, guard.leader_speed, guard.dt, guard.psi["speed"])
    # the forward-only inference cells (encoder, and the per-step decoder): the same arithmetic regrouped
    for field in ("speed", "gap", "acceleration", "command"):
        torch.testing.assert_close(getattr(out, field), getattr(reference[0], field), rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("name", ["lstm", "lstm_idm"])
@pytest.mark.parametrize("conditioned", [False, True])
def test_fused_gradients_do_not_share_memory(name, conditioned, windows):
    """bias_ih and bias_hh get the same gradient; as one tensor, an in-place update of one .grad (gradient
    clipping) would change the other too (the fused lstm decoder did that until this test)."""
    model = _model(name, conditioned, windows, torch.float32, hidden=8)
    psi = windows.psi["speed"] if conditioned else None
    rollout(model, windows.history, windows.leader_speed, windows.dt, psi).speed.sum().backward()
    pointers = [p.grad.data_ptr() for p in model.parameters()]
    assert len(set(pointers)) == len(pointers)
