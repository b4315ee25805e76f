"""The shipped reference models: in the package, trained on the bundled data as bundled, loadable by name
wherever a checkpoint is taken, and the page's choice on a fresh install."""

from __future__ import annotations

import json

import pytest

from editfollower.bundled import bundled, reference
from editfollower.cli import main
from editfollower.control.follower import Follower
from editfollower.control.web.engine import find_checkpoints
from editfollower.core.errors import DataError
from editfollower.data import load_events
from editfollower.models.checkpoint import dataset_fingerprint, load_checkpoint


def test_the_default_is_the_headway_knob_and_every_model_is_what_its_index_says():
    models = reference.reference_models()
    assert reference.default_name() in models and len(models) >= 2
    default = load_checkpoint("default")
    assert default.config.conditioned and default.config.metric == "headway"
    fingerprint = dataset_fingerprint(load_events("fhwa", bundled("fhwa").path, progress=False))
    for name, model in models.items():
        checkpoint = load_checkpoint(name)
        assert checkpoint.path == model.path and model.path.stat().st_size < 400_000  # a few hundred kB
        assert model.fingerprint == checkpoint.fingerprint == fingerprint  # trained on the bundled data as shipped
        assert model.command.startswith("editfollower train bundled ")
        assert {"spacing_mse", "rms_jerk", "collision_rate"} <= model.figures.keys()
        if checkpoint.config.conditioned:
            assert {"anchor_spacing_mse", "sweep_spearman", "behaved_ratio"} <= model.figures.keys()


def test_follower_load_default_drives_behind_a_leader():
    follower = Follower.load("default")
    assert follower.conditioned
    follower.reset()
    commands = [float(follower.step(30.0, 25.0, 25.0)) for _ in range(20)]
    assert all(-8.0 <= c <= 8.0 for c in commands)


def test_a_path_is_a_path_and_an_unknown_name_is_a_missing_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert reference.resolve("default") == reference.reference_models()[reference.default_name()].path
    (tmp_path / "default").write_bytes(b"not a checkpoint")  # an existing file wins over the shipped name
    assert str(reference.resolve("default")) == "default"
    with pytest.raises(DataError, match="default"):
        load_checkpoint("default")
    assert reference.resolve("sub/default").as_posix() == "sub/default"  # folders: never a shipped name
    with pytest.raises(DataError, match="no such checkpoint file"):
        load_checkpoint("no_such_model")


def test_the_page_offers_the_shipped_models_on_a_fresh_install(tmp_path):
    found = find_checkpoints(None, cwd=tmp_path)  # no runs/fhwa here
    assert found[0] == reference.reference_models()[reference.default_name()].path
    assert sorted(found) == sorted(m.path for m in reference.reference_models().values())
    assert find_checkpoints("default", cwd=tmp_path) == [found[0]]


def test_simulate_takes_the_shipped_default(tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(["simulate", "default", "--lead", "cut-in", "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary and (out / "trajectories.parquet").is_file()
