"""Test setup: a fixed, small torch thread count (the default made small recurrent models up to 20x slower), and
the files and the trained model that several modules share."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def knob_run(tmp_path_factory):
    """A headway Edit_LSTM_IDM trained for a few seconds on 64 synthetic IDM drivers whose parameters follow an
    aggressiveness level k (tests/test_knob_synthetic.py checks that its knob orders them), trained once per
    session: (its run directory, read-only, the events, their (64,) k)."""
    from editfollower.config import RunConfig
    from editfollower.data.synthetic import idm_population
    from editfollower.models import ModelConfig
    from editfollower.training.train import TrainConfig, train

    events, k = idm_population(64, seed=0)
    out = tmp_path_factory.mktemp("knob") / "edit_lstm_idm_headway"
    config = TrainConfig(epochs=10, batch_size=64, alpha=1.0, patience=100, seed=0)
    train(
        RunConfig(ModelConfig("lstm_idm", conditioned=True, metric="headway", hidden=16), config),
        events,
        out,
        progress=False,
    )
    return out, events, k


@pytest.fixture(scope="session")
def highd_files(tmp_path_factory) -> dict[str, bytes]:
    """The three files of the simulated highD recording of tests/test_data_highd.py, by name."""
    from tests.test_data_highd import write_recording

    folder = tmp_path_factory.mktemp("highd")
    write_recording(folder)
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}
