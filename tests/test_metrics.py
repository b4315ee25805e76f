"""What is defined once stays so: the TTC, the pooled RMS jerk, the names and labels, the warm-up, the layers."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from editfollower.control.sim.simulate import WARMUP_S
from editfollower.control.web.engine import Explorer, Trace
from editfollower.control.web.engine import min_ttc as page_min_ttc
from editfollower.core import names
from editfollower.core.physics import Rollout, mean_square_jerk
from editfollower.data.windows import WindowBatch
from editfollower.evaluation.metrics import (
    TTC_CAP,
    min_ttc,
    pooled_rms,
    rms_jerk,
    time_to_collision,
    window_rms_jerk,
)
from editfollower.experiments import evaluate
from editfollower.experiments.tables import ACCURACY_COLUMNS, ARCHITECTURES, SAFETY_COLUMNS
from editfollower.models import MODELS, ModelConfig


def _windows(mask: torch.Tensor, leader: torch.Tensor, dt: float = 0.1) -> WindowBatch:
    n, f = mask.shape
    nan = torch.full((n, f), math.nan, dtype=torch.float64)
    return WindowBatch(
        history=torch.zeros(n, 4, 4, dtype=torch.float64),
        leader_speed=leader,
        speed=nan,
        gap=nan,
        mask=mask,
        psi={},
        event_index=torch.arange(n),
        start=torch.zeros(n, dtype=torch.long),
        dt=dt,
    )


def test_time_to_collision_known_numbers_and_its_cap() -> None:
    gap = torch.tensor([36.0, 10.0, -1.0, 500.0, 20.0], dtype=torch.float64)
    v = torch.tensor([24.0, 10.0, 12.0, 25.0, 10.0], dtype=torch.float64)
    lead = torch.tensor([20.0, 10.0, 10.0, 20.0, 11.0], dtype=torch.float64)
    # 36 m / 4 m/s; not closing; a negative gap counts as 0; 100 s beyond the cap; opening
    assert time_to_collision(gap, v, lead).tolist() == [9.0, TTC_CAP, 0.0, TTC_CAP, TTC_CAP]
    assert math.isnan(float(time_to_collision(torch.tensor([math.nan]), torch.tensor([2.0]), torch.tensor([1.0]))))


def test_the_page_and_the_metrics_take_the_same_ttc() -> None:
    gap = np.array([40.0, 36.0, 30.0, 45.0])
    speed, lead = np.array([24.0, 24.0, 20.0, 20.0]), np.array([20.0, 20.0, 20.0, 25.0])
    rollout = Rollout(*(torch.as_tensor(x)[None] for x in (speed, gap, np.zeros(4), np.zeros(4))))
    windows = _windows(torch.tensor([[True, True, True, True]]), torch.as_tensor(lead)[None])
    n = len(gap)
    trace = Trace(None, None, 0.1, lead, speed, gap, np.zeros(n), np.zeros(n), np.zeros(n, bool), np.zeros(n, bool))
    assert min_ttc(rollout, windows) == page_min_ttc(trace) == 9.0
    masked = _windows(torch.tensor([[True, False, True, True]]), torch.as_tensor(lead)[None])
    assert min_ttc(rollout, masked) == 10.0  # 40 m / 4 m/s: the masked sample does not count


def test_every_rms_jerk_is_pooled_over_events_alike() -> None:
    """Two windows, the second padded after 3 samples: each event weighs the same, whatever its length."""
    acceleration = torch.tensor([[0.0, 1.0, 0.0, 1.0, 0.0, 1.0], [0.0, 2.0, 0.0, 9.0, 9.0, 9.0]], dtype=torch.float64)
    mask = torch.tensor([[True] * 6, [True, True, True, False, False, False]])
    windows = _windows(mask, torch.zeros(2, 6, dtype=torch.float64), dt=0.5)
    rollout = Rollout(torch.zeros(2, 6), torch.zeros(2, 6), acceleration, torch.zeros(2, 6))
    per_event = window_rms_jerk(rollout, windows)
    np.testing.assert_allclose(per_event, [2.0, 4.0])  # |jerk| 1 / 0.5 s on every step; 2 / 0.5 s on both steps
    assert rms_jerk(rollout, windows) == pytest.approx(math.sqrt((2.0**2 + 4.0**2) / 2))
    assert rms_jerk(rollout, windows) == float(pooled_rms(per_event))
    square = mean_square_jerk(acceleration, mask, 0.5).numpy()
    np.testing.assert_allclose(per_event**2, square)


def test_display_names_and_labels_have_one_home() -> None:
    assert list(ARCHITECTURES) == ["idm", "lstm", "lstm_idm", "transformer"] and set(ARCHITECTURES) == set(MODELS)
    for name in MODELS:
        for conditioned in (False, True):
            config = ModelConfig(name, conditioned=conditioned, metric="headway" if conditioned else None)
            assert config.display_name == names.display_name(name, conditioned)
    assert names.display_name("lstm_idm", True) == "Edit_LSTM_IDM" and names.display_name("new", False) == "new"
    assert evaluate.FIGURES is names.FIGURES and evaluate.CONTROL_FIGURES is names.CONTROL_FIGURES
    titles = {c.key: c.title for c in (*ACCURACY_COLUMNS, *SAFETY_COLUMNS)}
    for key, title in titles.items():
        label = names.FIGURES.get(key) or names.CONTROL_FIGURES.get(key)
        assert label is None or title == label, key
    assert titles["leak_free_spacing_mse"] == "Leak-free Spacing MSE [m^2]"
    assert titles["time_gap_change_s"] == "Time-gap change 0.5x->1.5x [s]"


def test_the_page_warms_up_as_the_simulator_does() -> None:
    assert Explorer([]).warmup_s == WARMUP_S == 60.0


@pytest.mark.parametrize(
    ("module", "forbidden"),
    [
        (
            "editfollower.control.follower",
            "editfollower.training.losses",
        ),  # the controller does not reach into training
        ("editfollower.experiments.report", "torch"),  # the report of a finished run reads records only
    ],
)
def test_no_import_runs_back_up_the_layers(module: str, forbidden: str) -> None:
    code = f"import sys, {module}; print({forbidden!r} in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_the_benchmark_and_the_verdict_name_runs_alike() -> None:
    """A record without its run id is found where the benchmark wrote it, under the benchmark's label."""
    from editfollower.experiments.plan import RunSpec
    from editfollower.experiments.verdict import _Model, _run_id

    for name, metric, seed in [("lstm_idm", "headway", 2), ("idm", None, 0), ("transformer", "jerk", 4)]:
        spec = RunSpec(name, metric, seed)
        record = {"name": name, "conditioned": metric is not None, "metric": metric, "seed": seed}
        assert _run_id(record) == spec.run_id
        assert _Model(name, metric, ()).label == spec.label
    assert RunSpec("lstm_idm", "headway", 2).run_id == "seed2/edit_lstm_idm_headway"
    assert RunSpec("lstm_idm", "headway", 2).label == "Edit_LSTM_IDM (headway)"
