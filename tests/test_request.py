"""How an Edit_ network reads its request (``ModelConfig.request``): ``relative`` to the style its history shows
(the network sees ``z(psi) - z(psi_observed)``, so asked for the driver's own style it sees the same input for
every driver) or ``absolute``; the per-architecture default, the legacy default of stored configs, and the CLI."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from editfollower.cli import build_parser
from editfollower.cli_config import settings_from_args
from editfollower.data.windows import Normalization, make_windows
from editfollower.models import ModelConfig, build_model
from editfollower.models.base import DEFAULT_REQUEST
from tests.ddp_worker import tiny_events

ARCHITECTURES = {
    "lstm": dict(name="lstm", hidden=8),
    "lstm_idm-step": dict(name="lstm_idm", hidden=8),
    "lstm_idm-event": dict(name="lstm_idm", hidden=8, idm_per_step=False),
    "transformer": dict(name="transformer", hidden=8, heads=2),
}


@pytest.fixture(scope="module")
def windows():
    return make_windows(tiny_events(n_events=8, n_samples=40), history_s=1.0, horizon_s=2.0)


def _twins(options: dict, windows) -> tuple[torch.nn.Module, torch.nn.Module]:
    """A relative Edit_ model (headway) and its absolute twin with the same (perturbed) weights, float64."""
    normalization = Normalization.fit(windows)
    torch.manual_seed(0)
    relative = build_model(
        ModelConfig(conditioned=True, metric="headway", request="relative", **options), normalization
    )
    with torch.no_grad():
        for p in relative.parameters():
            p.add_(0.05 * torch.randn_like(p))
    absolute = build_model(dataclasses.replace(relative.config, request="absolute"), normalization)
    absolute.load_state_dict(relative.state_dict())
    return relative.double().eval(), absolute.double().eval()


@pytest.mark.parametrize("key", list(ARCHITECTURES))
def test_a_relative_network_reads_the_requests_departure_from_the_observed_style(key, windows):
    relative, absolute = _twins(ARCHITECTURES[key], windows)
    history, leader = windows.history.double(), windows.leader_speed.double()
    observed = relative.observed_psi(history)
    assert observed is not None and torch.isfinite(observed).all() and observed.std() > 0  # drivers differ
    assert absolute.observed_psi(history) is None
    # asked for its own style, every driver's network reads the same (standardized 0) request
    own = relative.standardize_psi(relative.request_input(history, observed))
    torch.testing.assert_close(own, torch.zeros_like(own), atol=1e-9, rtol=0)
    # asked for 1.5x, each reads log(1.5) / std of the training log psi, whatever its style
    moved = relative.standardize_psi(relative.request_input(history, 1.5 * observed))
    torch.testing.assert_close(moved, torch.full_like(moved, math.log(1.5) / float(relative.psi_std)))
    # the relative model is its absolute twin told that departure, step for step
    psi = observed * torch.linspace(0.5, 1.5, len(windows), dtype=torch.float64)
    with torch.no_grad():
        got = relative(history, leader, windows.dt, psi)
        want = absolute(history, leader, windows.dt, relative.request_input(history, psi))
        told = absolute(history, leader, windows.dt, psi)
    torch.testing.assert_close(got.acceleration, want.acceleration, rtol=1e-10, atol=1e-10)
    assert not torch.allclose(got.acceleration, told.acceleration)  # and not the absolute model told the request


def test_defaults_per_architecture_legacy_configs_and_baselines():
    assert ModelConfig("idm", conditioned=True, metric="headway").request == DEFAULT_REQUEST["idm"] == "relative"
    for name in ("lstm", "lstm_idm", "transformer"):
        assert ModelConfig(name, conditioned=True, metric="headway").request == DEFAULT_REQUEST[name]
        stored = {"name": name, "conditioned": True, "metric": "speed"}  # a checkpoint of before the field
        assert ModelConfig.from_dict(stored).request == "absolute"
    # a baseline reads no request: one canonical value whatever it was given, so configs compare equal
    assert ModelConfig("lstm", request="relative") == ModelConfig("lstm")
    with pytest.raises(ValueError, match="request must be one of relative, absolute"):
        ModelConfig("lstm", conditioned=True, metric="speed", request="sideways")


def test_the_cli_passes_the_request(tmp_path):
    parser = build_parser()
    args = parser.parse_args(["train", "bundled", "--model", "transformer", "--courtesy", "headway", "--out", "x"])
    assert settings_from_args(args) == {}
    args = parser.parse_args(["benchmark", "bundled", "--out", "x", "--request", "relative"])
    assert settings_from_args(args) == {"model": {"request": "relative"}}
    with pytest.raises(SystemExit):
        parser.parse_args(["benchmark", "bundled", "--out", "x", "--request", "sideways"])
