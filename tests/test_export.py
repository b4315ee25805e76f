"""ONNX export: the exported step graph, driven in closed loop by onnxruntime with its own state fed back, gives
the torch model's accelerations at every step, at any batch size; metadata; the transformer's fixed-capacity
cache; refused checkpoints, options and a missing extra."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import torch

from editfollower import __version__
from editfollower.control.export import begin_path_for, export_checkpoint, export_model
from editfollower.core.errors import DataError, EditFollowerError, MissingDependencyError, SchemaError
from editfollower.core.physics import ACCEL_LIMIT, reference_rollout, spacing_update
from editfollower.data.windows import Normalization, WindowBatch, make_windows
from editfollower.models import ModelConfig, build_model
from editfollower.models.checkpoint import checkpoint_payload, save_checkpoint
from tests.helpers import make_event

STEPS = 20
TRAIN_CONFIG = {"hz": 10.0, "history_s": 4.0, "horizon_s": 11.0}

CONFIGS = {
    "LSTM": ModelConfig("lstm", hidden=8),
    "Edit_LSTM": ModelConfig("lstm", conditioned=True, metric="speed", hidden=8, layers=2),
    "LSTM_IDM-step": ModelConfig("lstm_idm", hidden=8),
    "Edit_LSTM_IDM-step": ModelConfig("lstm_idm", conditioned=True, metric="speed", hidden=8),
    # re-estimated at every step from h (checkpoints older than the correction): no idm_raw in the state
    "Edit_LSTM_IDM-step-reestimating": ModelConfig(
        "lstm_idm", conditioned=True, metric="speed", hidden=8, idm_step_correction=False
    ),
    "LSTM_IDM-event": ModelConfig("lstm_idm", hidden=8, idm_per_step=False),
    "Edit_LSTM_IDM-event": ModelConfig("lstm_idm", conditioned=True, metric="jerk", hidden=8, idm_per_step=False),
    "IDM": ModelConfig("idm"),
    "Edit_IDM-acc": ModelConfig("idm", conditioned=True, metric="headway", cah=True),
    "Edit_LSTM_IDM-event-acc": ModelConfig(
        "lstm_idm", conditioned=True, metric="headway", hidden=8, idm_per_step=False, cah=True
    ),
    "Transformer": ModelConfig("transformer", hidden=8, heads=2, decoder_layers=2),
    "Edit_Transformer": ModelConfig(
        "transformer", conditioned=True, metric="speed", hidden=8, heads=2, decoder_layers=2
    ),
    # relative: the step reads the psi begin derived from the history (the state's psi_input), not the request
    "Edit_LSTM-relative": ModelConfig("lstm", conditioned=True, metric="headway", hidden=8, request="relative"),
    "Edit_LSTM_IDM-step-relative": ModelConfig(
        "lstm_idm", conditioned=True, metric="headway", hidden=8, request="relative"
    ),
    "Edit_LSTM_IDM-event-relative": ModelConfig(
        "lstm_idm", conditioned=True, metric="headway", hidden=8, idm_per_step=False, request="relative"
    ),
    "Edit_Transformer-relative": ModelConfig(
        "transformer", conditioned=True, metric="headway", hidden=8, heads=2, decoder_layers=2, request="relative"
    ),
    # a knob branch: its cell state travels as knob_h, knob_c
    "Edit_LSTM-knob-branch": ModelConfig("lstm", conditioned=True, metric="acceleration", hidden=8, knob_branch=4),
    "Edit_Transformer-knob-branch": ModelConfig(
        "transformer", conditioned=True, metric="acceleration", hidden=8, heads=2, decoder_layers=2, knob_branch=4
    ),
    "Edit_LSTM_IDM-knob-branch": ModelConfig(
        "lstm_idm", conditioned=True, metric="acceleration", hidden=8, knob_branch=4
    ),
}


@pytest.fixture(scope="module")
def ort():
    pytest.importorskip("onnx")
    return pytest.importorskip("onnxruntime")


@pytest.fixture(scope="module")
def windows() -> WindowBatch:
    events = [make_event(f"test/rec/{i}-2/0", n=200, seed=i, follower=str(i)) for i in range(3)]
    return make_windows(events, stride_s=2.0)  # 40 history + 110 horizon steps at 10 Hz


def _model(config: ModelConfig, windows: WindowBatch) -> torch.nn.Module:
    """A tiny untrained model, perturbed so that no gate or bound sits at its initial value."""
    torch.manual_seed(0)
    model = build_model(config, Normalization.fit(windows))
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model.eval()


def _checkpoint(config: ModelConfig, windows: WindowBatch, tmp_path) -> tuple[torch.nn.Module, object]:
    model = _model(config, windows)
    return model, save_checkpoint(tmp_path / "model.pt", checkpoint_payload(model, TRAIN_CONFIG, "fp"))


def _onnx_closed_loop(ort, exported, history, leader, psi, dt, steps=STEPS) -> np.ndarray:
    """The closed loop of physics.rollout in numpy float32, the policy in onnxruntime: (B, steps) accelerations."""
    begin = ort.InferenceSession(str(exported.begin_path))
    step = ort.InferenceSession(str(exported.step_path))
    feeds = {"history": history}
    if "psi" in exported.begin_inputs:
        feeds["psi"] = psi
    state = dict(zip(exported.state, begin.run(None, feeds), strict=True))
    gap, v_leader, v = history[:, -1, 0], history[:, -1, 1], history[:, -1, 2]
    out = []
    for k in range(steps):
        observation = np.stack([gap, v_leader, v, v_leader - v], axis=-1).astype(np.float32)
        feeds = {"observation": observation, **state}
        if "psi" in exported.step_inputs:
            feeds["psi"] = psi
        acceleration, *next_state = step.run(None, feeds)
        state = dict(zip(exported.state, next_state, strict=True))  # the ONNX state, fed back
        v_next = np.maximum(v + np.float32(dt) * acceleration, np.float32(0.0))
        gap = spacing_update(gap, v_leader - v, leader[:, k] - v_next, dt)  # plain arithmetic: numpy works
        v, v_leader = v_next, leader[:, k]
        out.append(acceleration)
    return np.stack(out, axis=1)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_onnx_closed_loop_gives_torch_accelerations_at_every_step(name, windows, ort, tmp_path):
    config = CONFIGS[name]
    model, checkpoint = _checkpoint(config, windows, tmp_path)
    exported = export_checkpoint(checkpoint, tmp_path / "new" / "dir" / "follower.onnx")  # directories created
    assert exported.step_path.is_file() and exported.begin_path == tmp_path / "new" / "dir" / "follower.begin.onnx"
    assert exported.begin_path.is_file()
    step_uses_psi = config.conditioned and config.name != "idm" and config.idm_per_step  # else begin alone reads it
    # float32 rounding: where an untrained per-step Edit_LSTM_IDM brakes at the clamp, one ulp of its request
    # moves its torch commands by about 8e-5 m/s^2
    atol = 2e-4 if step_uses_psi and config.name == "lstm_idm" else 1e-5
    for batch in (1, 7):  # one file, any batch size
        history, leader = windows.history[:batch], windows.leader_speed[:batch, :STEPS]
        psi = windows.psi[config.metric][:batch] * torch.linspace(0.5, 1.5, batch) if config.conditioned else None
        with torch.no_grad():
            want = reference_rollout(model, history, leader, windows.dt, psi).command.numpy()
        psi_np = None if psi is None else psi.numpy().astype(np.float32)
        got = _onnx_closed_loop(ort, exported, history.numpy(), leader.numpy(), psi_np, windows.dt)
        assert got.shape == (batch, STEPS) and np.isfinite(got).all()
        assert np.abs(got).max() <= ACCEL_LIMIT
        assert np.ptp(want) > 0.01  # a loop that actually moves, not a constant command
        np.testing.assert_allclose(got, want, rtol=0, atol=atol)
    carried = step_uses_psi and config.request == "relative"
    assert ("psi_input" in exported.state) == carried
    assert ("knob_h" in exported.state and "knob_c" in exported.state) == bool(config.knob_branch)
    assert ("psi" in exported.step_inputs) == (step_uses_psi and not carried)
    assert ("idm_raw" in exported.state) == (
        config.name == "lstm_idm" and config.idm_per_step and config.idm_step_correction
    )


def test_metadata_names_model_knob_rate_and_graph_io(windows, ort, tmp_path):
    onnx = pytest.importorskip("onnx")
    config = CONFIGS["Edit_LSTM_IDM-step"]
    model, checkpoint = _checkpoint(config, windows, tmp_path)
    exported = export_checkpoint(checkpoint, tmp_path / "follower.onnx")
    for path, graph, inputs, outputs in (
        (
            exported.step_path,
            "step",
            ["observation", "h", "c", "idm_raw", "psi"],
            ["acceleration", "next_h", "next_c", "next_idm_raw"],
        ),
        (exported.begin_path, "begin", ["history", "psi"], ["h", "c", "idm_raw"]),
    ):
        meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
        assert meta["graph"] == graph
        assert (meta["model"], meta["display_name"], meta["metric"]) == ("lstm_idm", "Edit_LSTM_IDM", "speed")
        assert json.loads(meta["conditioned"]) is True
        assert float(meta["dt"]) == pytest.approx(0.1)
        assert int(meta["history_steps"]) == 40
        assert float(meta["psi_median"]) == pytest.approx(model.normalization.psi_median["speed"])
        assert meta["editfollower_version"] == __version__
        assert meta["dataset_fingerprint"] == "fp"
        assert json.loads(meta["state"]) == ["h", "c", "idm_raw"]
        assert json.loads(meta["inputs"]) == inputs and json.loads(meta["outputs"]) == outputs
        assert (meta["step_file"], meta["begin_file"]) == ("follower.onnx", "follower.begin.onnx")
        session = ort.InferenceSession(str(path))
        assert [i.name for i in session.get_inputs()] == inputs
        assert [o.name for o in session.get_outputs()] == outputs
        assert session.get_inputs()[0].shape[0] == "batch"  # dynamic batch axis
    baseline = {
        p.key: p.value
        for p in onnx.load(
            str(export_model(_model(CONFIGS["IDM"], windows), tmp_path / "idm.onnx").step_path)
        ).metadata_props
    }
    assert baseline["psi_median"] == "" and baseline["metric"] == "" and json.loads(baseline["conditioned"]) is False


def test_transformer_cache_has_a_fixed_capacity_then_gives_nan(windows, ort, tmp_path):
    config = CONFIGS["Edit_Transformer"]
    model, checkpoint = _checkpoint(config, windows, tmp_path)
    exported = export_checkpoint(checkpoint, tmp_path / "t.onnx", max_steps=STEPS)
    assert exported.metadata["max_steps"] == str(STEPS)
    # TransformerState's fields in order: the next token's position, then each decoder layer's cache
    layer_0 = ("key_0", "value_0", "memory_key_0", "memory_value_0")
    assert exported.state == ("position", *layer_0, *(name.replace("0", "1") for name in layer_0))
    assert exported.metadata["editfollower_format"] == "editfollower.onnx/2"
    history, leader = windows.history[:3], windows.leader_speed[:3, : STEPS + 2]
    psi = windows.psi["speed"][:3]
    got = _onnx_closed_loop(ort, exported, history.numpy(), leader.numpy(), psi.numpy(), windows.dt, STEPS + 2)
    with torch.no_grad():
        want = reference_rollout(model, history, leader[:, :STEPS], windows.dt, psi).command.numpy()
    np.testing.assert_allclose(got[:, :STEPS], want, rtol=0, atol=1e-5)  # within the capacity: torch's numbers
    assert np.isnan(got[:, STEPS:]).all()  # past it: NaN, never a silently wrong command
    with pytest.raises(EditFollowerError, match="max_steps must be 1 .. 984"):
        export_checkpoint(checkpoint, tmp_path / "t2.onnx", max_steps=1000)
    assert not (tmp_path / "t2.onnx").exists()
    with pytest.raises(EditFollowerError, match="max_steps is for the transformer"):
        export_model(_model(CONFIGS["LSTM"], windows), tmp_path / "l.onnx", max_steps=5)


def test_bad_checkpoints_are_refused_with_the_checkpoint_errors(ort, tmp_path):
    with pytest.raises(DataError, match="no such checkpoint file"):
        export_checkpoint(tmp_path / "nowhere.pt", tmp_path / "out.onnx")
    (tmp_path / "random.pt").write_bytes(np.random.default_rng(0).bytes(1024))
    with pytest.raises(DataError, match="random.pt: not a checkpoint"):
        export_checkpoint(tmp_path / "random.pt", tmp_path / "out.onnx")
    torch.save({"a": 1}, tmp_path / "foreign.pt")
    with pytest.raises(SchemaError, match="foreign.pt: not an editfollower checkpoint"):
        export_checkpoint(tmp_path / "foreign.pt", tmp_path / "out.onnx")
    assert not (tmp_path / "out.onnx").exists() and not (tmp_path / "out.begin.onnx").exists()


@pytest.mark.parametrize("missing", ["onnx", "onnxruntime"])
def test_a_missing_extra_names_the_package_and_the_install_command(missing, windows, tmp_path, monkeypatch):
    _, checkpoint = _checkpoint(CONFIGS["LSTM"], windows, tmp_path)
    monkeypatch.setitem(sys.modules, missing, None)  # import of it fails as if not installed
    with pytest.raises(
        MissingDependencyError, match=rf"{missing} is not installed.*pip install 'editfollower\[export\]'"
    ):
        export_checkpoint(checkpoint, tmp_path / "out.onnx")
    assert not (tmp_path / "out.onnx").exists()


def test_begin_file_name():
    assert begin_path_for("a/follower.onnx").as_posix() == "a/follower.begin.onnx"
    assert begin_path_for("model").as_posix() == "model.begin.onnx"
