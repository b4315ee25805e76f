"""The knob on data where the answer is known: IDM drivers whose parameters follow an aggressiveness level."""

import numpy as np
import pytest

from editfollower.core.stats import spearman
from editfollower.data.labels import label_events
from editfollower.data.split import split_events
from editfollower.data.synthetic import idm_population
from editfollower.data.windows import make_windows
from editfollower.evaluation.metrics import behaved, run, sweep
from editfollower.models.checkpoint import load_checkpoint


def test_population_headway_psi_follows_aggressiveness():
    events, k = idm_population(48, seed=1)
    psi = label_events(events, ["headway"])["psi_headway"].to_numpy()
    assert spearman(k, psi) > 0.8  # aggressive drivers keep shorter time gaps


@pytest.fixture(scope="module")
def trained(knob_run):
    out, events, k = knob_run  # tests/conftest.py: trained once per session
    return load_checkpoint(out / "last.pt"), events, k


def test_edit_lstm_idm_learns_a_knob_that_orders_drivers(trained):
    checkpoint, events, k = trained
    parts = split_events(events, 0)
    held_out = parts["val"] + parts["test"]
    windows = make_windows(held_out)
    requested = windows.psi["headway"]
    behaved_psi = behaved(run(checkpoint.model, windows, requested), windows, "headway").numpy()
    index = {e.event_id: i for i, e in enumerate(events)}
    k_held = np.array([k[index[e.event_id]] for e in held_out])
    # asked for each held-out driver's own psi, the model orders them as their aggressiveness does
    assert spearman(requested.numpy(), behaved_psi) > 0.8
    assert spearman(k_held, behaved_psi) > 0.7
    summary = sweep(checkpoint.model, windows, requested, "headway").summary()
    assert summary["sweep_spearman"] > 0.8
    assert summary["wrong_way_fraction"] <= 0.1
    assert summary["behaved_ratio"] > 1.3
    assert summary["time_gap_change_s"] < 0  # more discourtesy, shorter time gaps
