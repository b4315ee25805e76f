"""Checkpoints: a round trip rebuilds the same model, the file holds everything docs/design.md lists, damaged or
foreign files and non-finite weights are refused with an error naming them, and a failed write never harms the
file that was there."""

from __future__ import annotations

import argparse
import dataclasses
import math
import zipfile

import numpy as np
import pytest
import torch

import editfollower.models.checkpoint as checkpoint_module
from editfollower import __version__
from editfollower.config import TrainConfig
from editfollower.control.follower import Follower
from editfollower.core.errors import DataError, EditFollowerError, SchemaError
from editfollower.data.windows import Normalization, make_windows
from editfollower.models import ModelConfig, build_model
from editfollower.models.checkpoint import (
    checkpoint_payload,
    dataset_fingerprint,
    load_checkpoint,
    read_payload,
    save_checkpoint,
)
from tests.helpers import make_event

TRAIN_CONFIG = {"epochs": 3, "lr": 1e-3, "request_range": [0.5, 1.5], "budget_minutes": None}


@pytest.fixture(scope="module")
def events():
    return [make_event(f"test/r{i}/{i}-x/0", n=60, recording=f"r{i}", follower=str(i), seed=i) for i in range(4)]


@pytest.fixture(scope="module")
def windows(events):
    return make_windows(events, history_s=1.0, horizon_s=2.0, stride_s=1.0)


def random_model(config: ModelConfig, windows) -> torch.nn.Module:
    """A model whose every weight is random (not the deterministic initial values a rebuild would also give)."""
    model = build_model(config, Normalization.fit(windows))
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.add_(0.1 * torch.randn_like(parameter))
    return model.eval()


CONFIGS = [
    ModelConfig("lstm", hidden=8),
    ModelConfig("lstm_idm", conditioned=True, metric="headway", hidden=8),
    ModelConfig("lstm_idm", hidden=8, idm_per_step=True),
    ModelConfig("transformer", conditioned=True, metric="jerk", hidden=8, heads=2, decoder_layers=2),
    ModelConfig("idm"),
]


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: f"{c.display_name}{'-step' if c.idm_per_step else ''}")
def test_round_trip_rebuilds_the_same_model(config, windows, events, tmp_path):
    torch.manual_seed(1)
    model = random_model(config, windows)
    fingerprint = dataset_fingerprint(events)
    path = save_checkpoint(tmp_path / "model.pt", checkpoint_payload(model, TRAIN_CONFIG, fingerprint, {"note": 1}))
    loaded = load_checkpoint(path)
    assert loaded.config == config
    assert loaded.normalization == model.normalization
    assert (loaded.run_config.train, loaded.fingerprint, loaded.version, loaded.extra) == (
        TrainConfig.from_dict(TRAIN_CONFIG),
        fingerprint,
        __version__,
        {"note": 1},
    )
    assert not loaded.model.training
    psi = windows.psi[config.metric] if config.conditioned else None
    with torch.no_grad():
        a = model(windows.history, windows.leader_speed, windows.dt, psi)
        b = loaded.model(windows.history, windows.leader_speed, windows.dt, psi)
    for name in ("speed", "gap", "acceleration", "command"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


def test_a_checkpoint_holds_weights_config_statistics_fingerprint_and_version(windows, events, tmp_path):
    config = ModelConfig("lstm", conditioned=True, metric="speed", hidden=8, dropout=0.1, layers=2)
    model = random_model(config, windows)
    path = save_checkpoint(tmp_path / "model.pt", checkpoint_payload(model, TRAIN_CONFIG, dataset_fingerprint(events)))
    payload = read_payload(path)
    assert payload["package_version"] == __version__
    assert payload["run_config"]["model"] == dataclasses.asdict(config)  # every field, not only the non-defaults
    assert payload["run_config"]["train"] == TrainConfig.from_dict(TRAIN_CONFIG).to_dict()
    assert payload["dataset_fingerprint"] == dataset_fingerprint(events)
    assert payload["state_dict"].keys() == model.state_dict().keys()
    normalization = payload["normalization"]
    assert len(normalization["state_mean"]) == len(normalization["state_std"]) == 4
    for key in ("psi_mean", "psi_std", "psi_median", "psi_log_mean", "psi_log_std"):
        assert set(normalization[key]) == set(windows.psi), key  # the psi statistics of every metric
    assert normalization["psi_median"]["speed"] == pytest.approx(float(windows.psi["speed"].double().median()))


@pytest.fixture
def good_file(windows, events, tmp_path):
    model = random_model(ModelConfig("lstm", hidden=8), windows)
    return save_checkpoint(tmp_path / "good.pt", checkpoint_payload(model, TRAIN_CONFIG, dataset_fingerprint(events)))


def _refused(path, error=DataError, match=""):
    with pytest.raises(error, match=match) as raised:
        load_checkpoint(path)
    assert str(path) in str(raised.value)  # the message names the file
    assert raised.value.path == path


def test_missing_empty_random_and_truncated_files_are_refused(good_file, tmp_path):
    _refused(tmp_path / "nowhere.pt", match="no such checkpoint file")
    (tmp_path / "empty.pt").write_bytes(b"")
    _refused(tmp_path / "empty.pt", match="empty")
    (tmp_path / "random.pt").write_bytes(np.random.default_rng(0).bytes(4096))
    _refused(tmp_path / "random.pt", match="not a torch zip archive")
    data = good_file.read_bytes()
    for name, cut in (("half.pt", len(data) // 2), ("tail.pt", len(data) - 10)):
        (tmp_path / name).write_bytes(data[:cut])
        _refused(tmp_path / name, match="truncated or corrupt")
    # one flipped bit inside the largest tensor: torch.load alone would load it as another number
    with zipfile.ZipFile(good_file) as archive:
        tensors = [info for info in archive.infolist() if "/data/" in info.filename]
        member = max(tensors, key=lambda info: info.file_size)
        offset = data.index(archive.read(member)) + member.file_size // 2
    flipped = bytearray(data)
    flipped[offset] ^= 0x10
    (tmp_path / "flipped.pt").write_bytes(bytes(flipped))
    _refused(tmp_path / "flipped.pt", match="corrupt \\(checksum mismatch in .*data/")


def test_foreign_torch_files_are_refused(good_file, tmp_path):
    torch.save({"a": 1}, tmp_path / "foreign.pt")
    _refused(tmp_path / "foreign.pt", SchemaError, "not an editfollower checkpoint")
    torch.save(torch.zeros(3), tmp_path / "tensor.pt")
    _refused(tmp_path / "tensor.pt", SchemaError, "not an editfollower checkpoint")
    torch.save({"a": argparse.Namespace(x=1)}, tmp_path / "pickled.pt")  # weights_only refuses to build it
    _refused(tmp_path / "pickled.pt", SchemaError, "Python objects")
    payload = read_payload(good_file)
    torch.save({**payload, "format_version": 99}, tmp_path / "future.pt")
    _refused(tmp_path / "future.pt", SchemaError, "format version 99")
    torch.save({k: v for k, v in payload.items() if k != "normalization"}, tmp_path / "partial.pt")
    _refused(tmp_path / "partial.pt", SchemaError, "lacks normalization")
    run = payload["run_config"]
    torch.save({**payload, "run_config": {**run, "model": {**run["model"], "hidden": 16}}}, tmp_path / "misfit.pt")
    _refused(tmp_path / "misfit.pt", SchemaError, "does not rebuild a model")


@pytest.mark.parametrize(
    ("tensor", "value"), [("decoder.weight_ih", math.nan), ("head.2.bias", math.inf), ("state_std", -math.inf)]
)
def test_non_finite_weights_are_refused_at_load_naming_the_file(good_file, tensor, value, tmp_path):
    # the real tiny checkpoint with one number set to NaN or infinity (state_std: a standardization buffer),
    # written by the project's own writer
    model = load_checkpoint(good_file).model
    with torch.no_grad():
        model.state_dict()[tensor].view(-1)[0] = value  # the state dict shares the model's memory
    bad = save_checkpoint(tmp_path / "diverged.pt", checkpoint_payload(model, TRAIN_CONFIG, "test"))
    numel = model.state_dict()[tensor].numel()
    _refused(bad, match=f"NaN or infinite values \\({tensor}: 1 of {numel}\\)")
    with pytest.raises(DataError, match="NaN or infinite") as raised:
        Follower.load(bad)
    assert str(bad) in str(raised.value)
    with pytest.raises(EditFollowerError, match=f"NaN or infinite weights \\({tensor}\\)"):
        Follower(model)  # the same model handed over directly


def test_a_non_finite_psi_median_is_refused(windows, tmp_path):
    model = random_model(ModelConfig("lstm_idm", conditioned=True, metric="headway", hidden=8), windows)
    payload = checkpoint_payload(model, TRAIN_CONFIG, "test")
    payload["normalization"]["psi_median"]["headway"] = math.nan
    _refused(save_checkpoint(tmp_path / "median.pt", payload), match="training median of headway psi is nan")


def test_a_failed_write_leaves_the_old_checkpoint_whole(good_file, windows, events, monkeypatch):
    before = good_file.read_bytes()
    other = random_model(ModelConfig("lstm", hidden=8), windows)

    def dies_half_way(payload, handle):
        handle.write(before[: len(before) // 3])
        raise OSError("disk full")

    monkeypatch.setattr(checkpoint_module.torch, "save", dies_half_way)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(good_file, checkpoint_payload(other, TRAIN_CONFIG, dataset_fingerprint(events)))
    assert good_file.read_bytes() == before
    assert [p.name for p in good_file.parent.iterdir()] == [good_file.name]  # no temporary file left
    load_checkpoint(good_file)


def test_the_fingerprint_changes_with_any_value_id_or_rate(events):
    base = dataset_fingerprint(events)
    assert dataset_fingerprint(list(events)) == base
    assert dataset_fingerprint([dataclasses.replace(e) for e in events]) == base  # equal data, new objects
    gap = events[2].gap.copy()
    gap[17] += 1e-9
    variants = [
        [*events[:2], dataclasses.replace(events[2], gap=gap), *events[3:]],
        [*events[:2], dataclasses.replace(events[2], event_id="test/other"), *events[3:]],
        [*events[:2], dataclasses.replace(events[2], dt=0.04), *events[3:]],
        events[:3],
        events[::-1],
    ]
    prints = [dataset_fingerprint(v) for v in variants]
    assert base not in prints and len(set(prints)) == len(prints)
