"""The ACC controller: its API (scalars or batches, reset, the knob), its invalid-input errors (hostile input
included: values beyond float32, implausible states, model faults, requests far outside the training range), and
the safety filter's guarantees (bounded, finite commands; no collision behind a leader braking within the stated
limit)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from editfollower.control.follower import (
    FACTOR_RANGE,
    LINEAR_PSI_SPREAD,
    MAX_GAP,
    MAX_SPEED,
    Follower,
    ObservationError,
    default_refresh_s,
)
from editfollower.control.safety import CONSTRAINTS, SafetyConfig, SafetyFilter, safe_speed
from editfollower.core import fastpath
from editfollower.core.errors import EditFollowerError
from editfollower.core.physics import ACCEL_LIMIT, advance, spacing_update
from editfollower.core.types import Feature
from editfollower.data.synthetic import idm_population
from editfollower.data.windows import Normalization, make_windows
from editfollower.models import ModelConfig, build_model
from editfollower.models.checkpoint import checkpoint_payload, save_checkpoint
from editfollower.models.transformer import MAX_POSITIONS

TRAIN = {"hz": 10.0, "history_s": 4.0, "horizon_s": 11.0}
EDIT_LSTM_IDM = ModelConfig("lstm_idm", conditioned=True, metric="headway", hidden=8)
CONFIGS = [
    EDIT_LSTM_IDM,
    ModelConfig("lstm", conditioned=True, metric="speed", hidden=8),
    ModelConfig("transformer", conditioned=True, metric="headway", hidden=8, heads=2),
    ModelConfig("lstm", hidden=8),
    ModelConfig("idm"),
]


@pytest.fixture(scope="module")
def normalization() -> Normalization:
    events, _ = idm_population(8, duration_s=16.0, seed=3)
    return Normalization.fit(make_windows(events))


def make_model(config: ModelConfig, normalization: Normalization, seed: int = 0):
    torch.manual_seed(seed)
    return build_model(config, normalization).eval()


@pytest.fixture(scope="module")
def checkpoints(normalization, tmp_path_factory) -> dict[str, object]:
    """Untrained checkpoints (random weights; an untrained lstm_idm is a typical IDM)."""
    out = tmp_path_factory.mktemp("followers")
    paths = {}
    for config in CONFIGS:
        payload = checkpoint_payload(make_model(config, normalization), TRAIN, "test")
        paths[config.display_name] = save_checkpoint(out / f"{config.display_name}.pt", payload)
    return paths


def scripted(n: int, steps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps, n) gaps [m], ego and leader speeds [m/s] of plausible, varied following states."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps)[:, None] * 0.1
    v_leader = 18 + 4 * np.sin(0.4 * t + rng.uniform(0, 6, n))
    v_follower = v_leader - 1.5 * np.cos(0.3 * t + rng.uniform(0, 6, n))
    gap = 25 + 8 * np.sin(0.2 * t + rng.uniform(0, 6, n))
    return gap, v_follower, v_leader


def test_load_reads_rate_history_and_horizon_from_the_checkpoint(checkpoints, normalization, tmp_path):
    follower = Follower.load(checkpoints["Edit_LSTM_IDM"])
    # a per-step LSTM_IDM's state runs on (re-begun only when psi changes); the transformer re-begins every horizon
    assert (follower.dt, follower.history_steps, follower.refresh_steps) == (0.1, 40, 10**9)
    assert Follower.load(checkpoints["Edit_Transformer"]).refresh_steps == 110
    assert math.isinf(default_refresh_s(ModelConfig("lstm"))) and default_refresh_s(ModelConfig("transformer")) == 11
    assert default_refresh_s(ModelConfig("lstm_idm", idm_per_step=False), horizon_s=8.0) == 8.0  # re-picks its IDM
    assert follower.psi == pytest.approx(normalization.psi_median["headway"])
    assert follower.psi_factor == 1.0
    payload = checkpoint_payload(make_model(EDIT_LSTM_IDM, normalization), {"hz": 25.0, "history_s": 2.0}, "x")
    fast = Follower.load(save_checkpoint(tmp_path / "fast.pt", payload), refresh_s=4.0)
    assert (fast.dt, fast.history_steps, fast.refresh_steps) == (0.04, 50, 100)


def test_scalars_give_a_float_and_arrays_give_an_array(checkpoints):
    follower = Follower.load(checkpoints["Edit_LSTM_IDM"])
    command = follower.step(30.0, 20.0, 20.0)
    assert isinstance(command, float) and math.isfinite(command)
    batch = Follower.load(checkpoints["Edit_LSTM_IDM"])
    commands = batch.step(np.array([30.0, 10.0, 60.0]), 20.0, np.array([20.0, 15.0, 25.0]))
    assert commands.shape == (3,) and commands.dtype == np.float64
    assert batch.n_vehicles == 3
    assert commands[0] == pytest.approx(command, abs=1e-6)  # the same state gives the same command


def test_the_former_keywords_v_ego_and_v_lead_warn_and_give_the_same_command(checkpoints):
    commands = {}
    for way in ("positional", "keywords", "former keywords"):
        follower = Follower.load(checkpoints["Edit_LSTM_IDM"])
        if way == "positional":
            commands[way] = [follower.step(25.0, 20.0, 19.5), follower.step(np.array([26.0]), 20.1, 19.4)]
        elif way == "keywords":
            commands[way] = [
                follower.step(gap=25.0, v_follower=20.0, v_leader=19.5),
                follower.step(gap=np.array([26.0]), v_follower=20.1, v_leader=19.4),
            ]
        else:
            with pytest.warns(DeprecationWarning) as record:
                first = follower.step(gap=25.0, v_ego=20.0, v_lead=19.5)
            assert [str(w.message) for w in record] == [
                "Follower.step(v_ego=...) is deprecated, use v_follower=...",
                "Follower.step(v_lead=...) is deprecated, use v_leader=...",
            ]
            assert record[0].filename == __file__  # the warning points at the caller
            with pytest.warns(DeprecationWarning, match="v_lead=.*deprecated, use v_leader"):
                commands[way] = [first, follower.step(np.array([26.0]), v_follower=20.1, v_lead=19.4)]
    assert commands["keywords"] == commands["positional"]
    np.testing.assert_array_equal(commands["former keywords"][1], commands["positional"][1])
    assert commands["former keywords"][0] == commands["positional"][0]
    follower = Follower.load(checkpoints["Edit_LSTM_IDM"])
    with pytest.raises(TypeError, match="both 'v_follower' and its former name 'v_ego'"):
        follower.step(25.0, 20.0, 19.5, v_ego=20.0)
    with pytest.raises(TypeError, match="needs gap, v_follower and v_leader"):
        follower.step(25.0, 20.0)


@pytest.mark.parametrize("name", [c.display_name for c in CONFIGS])
def test_a_batch_gives_the_numbers_of_a_loop_of_single_followers(checkpoints, name):
    factors = np.array([0.6, 1.0, 1.4])
    conditioned = name.startswith("Edit_")
    gap, v_follower, v_leader = scripted(3, 40, seed=1)
    # re-begin every 1.5 s so that the rolling history is exercised too
    batch = Follower.load(checkpoints[name], refresh_s=1.5)
    if conditioned:
        batch.set_discourtesy(factor=factors)
    batched = np.stack([batch.step(gap[k], v_follower[k], v_leader[k]) for k in range(len(gap))])
    for i in range(3):
        single = Follower.load(checkpoints[name], refresh_s=1.5)
        if conditioned:
            single.set_discourtesy(factor=float(factors[i]))
        alone = [single.step(float(gap[k, i]), float(v_follower[k, i]), float(v_leader[k, i])) for k in range(len(gap))]
        # float32 matrix products of 3 rows and of 1 row round differently (measured: up to 2.4e-6 m/s^2)
        np.testing.assert_allclose(batched[:, i], alone, rtol=0, atol=1e-5)
        for constraint in CONSTRAINTS:
            assert single.interventions[constraint][0] == batch.interventions[constraint][i]


def test_reset_restores_the_start(checkpoints):
    follower = Follower.load(checkpoints["Edit_Transformer"], refresh_s=2.0)
    follower.set_discourtesy(factor=np.array([0.7, 1.3]))
    gap, v_follower, v_leader = scripted(2, 45, seed=2)

    def run() -> np.ndarray:
        return np.stack([follower.step(gap[k], v_follower[k], v_leader[k]) for k in range(len(gap))])

    first = run()
    counts = follower.interventions
    follower.reset()
    assert np.array_equal(run(), first)
    assert all(np.array_equal(follower.interventions[k], counts[k]) for k in CONSTRAINTS)
    assert np.array_equal(follower.psi_factor, [0.7, 1.3])  # the request survives a reset


def test_set_discourtesy_changes_what_an_edit_model_does(checkpoints):
    gap, v_follower, v_leader = scripted(1, 30, seed=4)
    outputs = {}
    for factor in (0.5, 1.5):
        follower = Follower.load(checkpoints["Edit_LSTM_IDM"], safety=None)
        follower.set_discourtesy(factor=factor)
        outputs[factor] = np.array([follower.step(gap[k, 0], v_follower[k, 0], v_leader[k, 0]) for k in range(30)])
    assert np.abs(outputs[0.5] - outputs[1.5]).max() > 1e-3
    # a change in the middle of a run takes effect at the next step (the model is re-begun with the new psi)
    follower = Follower.load(checkpoints["Edit_LSTM_IDM"], safety=None)
    follower.set_discourtesy(factor=0.5)
    mixed = [follower.step(gap[k, 0], v_follower[k, 0], v_leader[k, 0]) for k in range(10)]
    follower.set_discourtesy(psi=1.5 * follower.psi_median)
    mixed.append(follower.step(gap[10, 0], v_follower[10, 0], v_leader[10, 0]))
    np.testing.assert_allclose(mixed[:10], outputs[0.5][:10], rtol=0, atol=0)
    assert mixed[10] != pytest.approx(outputs[0.5][10], abs=1e-4)
    assert follower.psi_factor == pytest.approx(1.5)


def test_a_baseline_refuses_the_knob_and_bad_requests_are_refused(checkpoints):
    baseline = Follower.load(checkpoints["LSTM"])
    assert baseline.psi_median is None and math.isnan(baseline.psi)
    with pytest.raises(EditFollowerError, match="baseline model without a discourtesy knob"):
        baseline.set_discourtesy(factor=1.2)
    edit = Follower.load(checkpoints["Edit_LSTM_IDM"])
    for kwargs in ({}, {"psi": 0.5, "factor": 1.0}, {"factor": -1.0}, {"factor": math.nan}, {"psi": 0.0}):
        with pytest.raises(EditFollowerError):
            edit.set_discourtesy(**kwargs)
    edit.step(np.ones(3) * 20, 10.0, 10.0)
    with pytest.raises(EditFollowerError, match="psi for 2 vehicles, but the follower drives 3"):
        edit.set_discourtesy(factor=[1.0, 1.2])


@pytest.mark.parametrize(
    ("gap", "v_follower", "v_leader", "message"),
    [
        (math.nan, 20.0, 20.0, "gap of vehicle 0 is NaN"),
        (-0.5, 20.0, 20.0, "gap of vehicle 0 is negative"),
        (np.array([10.0, -1.0]), 20.0, 20.0, "gap of vehicle 1 is negative"),
        (30.0, math.inf, 20.0, "v_follower of vehicle 0 is infinite"),
        (30.0, 20.0, -3.0, "v_leader of vehicle 0 is negative"),
        (np.ones((2, 2)), 20.0, 20.0, "shape"),
        (np.ones(2), np.ones(3), 20.0, "do not broadcast"),
        # beyond float32 (the model's precision) and physically implausible: refused by name, like NaN
        (1e39, 20.0, 20.0, "gap of vehicle 0 is 1e\\+39 m, above the 10000 m the follower accepts"),
        (30.0, 1e300, 20.0, "v_follower of vehicle 0 is 1e\\+300 m/s, above the 100 m/s"),
        (30.0, 20.0, 3.5e38, "v_leader of vehicle 0 is 3.5e\\+38 m/s, above"),
        (np.array([30.0, 2e4]), 20.0, 20.0, "gap of vehicle 1 is 20000 m, above"),
        (30.0, np.array([20.0, 100.5]), 20.0, "v_follower of vehicle 1 is 100.5 m/s, above"),
        (10**400, 20.0, 20.0, "gap must be a number"),
        (30.0, "fast", 20.0, "v_follower must be a number"),
    ],
)
def test_invalid_observations_raise_a_clear_error(checkpoints, gap, v_follower, v_leader, message):
    follower = Follower.load(checkpoints["Edit_LSTM_IDM"])
    with pytest.raises(ObservationError, match=message) as raised:
        follower.step(gap, v_follower, v_leader)
    assert isinstance(raised.value, ValueError) and isinstance(raised.value, EditFollowerError)


def test_a_fixed_batch_refuses_another_size(checkpoints):
    follower = Follower.load(checkpoints["IDM"])
    follower.step(np.full(4, 30.0), 20.0, 20.0)
    with pytest.raises(ObservationError, match="observations for 2 vehicles, but the follower drives 4"):
        follower.step(np.full(2, 30.0), 20.0, 20.0)
    assert follower.step(30.0, 20.0, 20.0).shape == (4,)  # scalars broadcast to the batch
    follower.reset()
    assert isinstance(follower.step(30.0, 20.0, 20.0), float)  # a reset forgets the batch size


@pytest.fixture(scope="module")
def models(normalization) -> dict[str, object]:
    return {config.display_name: make_model(config, normalization) for config in CONFIGS}


@pytest.fixture(scope="module")
def lstm_idm(models):
    return models["Edit_LSTM_IDM"]


finite_gap = st.floats(0.0, MAX_GAP, allow_nan=False)  # every gap and speed the follower accepts
finite_speed = st.floats(0.0, MAX_SPEED, allow_nan=False)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    states=st.lists(st.tuples(finite_gap, finite_speed, finite_speed), min_size=1, max_size=6),
    factor=st.floats(0.2, 5.0),
)
@pytest.mark.parametrize("name", [c.display_name for c in CONFIGS])
def test_any_finite_state_gives_a_finite_command_inside_the_limits(models, name, states, factor):
    config = SafetyConfig()
    follower = Follower(models[name], safety=config)
    if follower.conditioned:
        follower.set_discourtesy(factor=factor)
    previous = None
    for gap, v_follower, v_leader in states:
        before = {k: int(v.sum()) for k, v in follower.interventions.items()}  # no vehicles before the first step
        command = follower.step(gap, v_follower, v_leader)
        assert math.isfinite(command)
        assert -config.max_braking <= command <= config.max_acceleration
        safety_braked = any(follower.interventions[k][0] > before[k] for k in ("safe_speed", "infeasible"))
        if previous is not None and not safety_braked:  # only the safe speed may brake beyond the jerk bound
            assert abs(command - previous) <= config.max_jerk * follower.dt + 1e-9
        previous = command


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    gap=st.one_of(st.just(math.nan), st.floats(max_value=-1e-9, allow_nan=False, allow_infinity=False)),
    v=finite_speed,
)
def test_nan_or_negative_gaps_raise(lstm_idm, gap, v):
    follower = Follower(lstm_idm)
    with pytest.raises(ObservationError, match="gap of vehicle 0"):
        follower.step(gap, v, v)
    with pytest.raises(ObservationError, match="gap of vehicle 1"):
        follower.step(np.array([10.0, gap]), v, v)


def test_without_the_filter_the_command_is_only_bounded_by_the_vehicle(checkpoints):
    follower = Follower.load(checkpoints["Edit_LSTM"], safety=None)
    commands = [follower.step(2.0, 30.0, 0.0) for _ in range(5)]  # a wall 2 m ahead at 30 m/s
    assert all(-ACCEL_LIMIT <= c <= ACCEL_LIMIT for c in commands)
    assert follower.interventions == {}
    guarded = Follower.load(checkpoints["Edit_LSTM"])
    assert guarded.step(2.0, 30.0, 0.0) == -SafetyConfig().max_braking
    assert guarded.interventions["infeasible"][0] == 1 and guarded.last_intervened[0]


def test_a_recorded_history_starts_the_model_from_real_context(checkpoints):
    gap, v_follower, v_leader = scripted(1, 41, seed=5)
    history = np.stack(
        [gap[:40, 0], v_leader[:40, 0], v_follower[:40, 0], v_leader[:40, 0] - v_follower[:40, 0]], axis=-1
    )
    steady = Follower.load(checkpoints["Edit_LSTM"], safety=None)
    recorded = Follower.load(checkpoints["Edit_LSTM"], safety=None)
    recorded.reset(history=history)
    assert recorded.n_vehicles == 1
    a = steady.step(gap[39, 0], v_follower[39, 0], v_leader[39, 0])
    b = recorded.step(gap[39, 0], v_follower[39, 0], v_leader[39, 0])
    assert a != pytest.approx(b, abs=1e-6)
    short = Follower.load(checkpoints["Edit_LSTM"], safety=None)
    short.reset(history=history[-1:])  # one row, padded: the steady history of that state
    assert short.step(gap[39, 0], v_follower[39, 0], v_leader[39, 0]) == pytest.approx(a, abs=1e-6)
    with pytest.raises(ObservationError, match="history must be"):
        recorded.reset(history=np.ones((40, 3)))
    with pytest.raises(ObservationError, match="history gap of vehicle 0 is negative"):
        recorded.reset(history=-np.ones((40, 4)))


def test_a_re_begin_starts_from_the_last_h_observations_in_order(checkpoints):
    """Re-begun every 10 steps with a 4-step rolling history (it wraps between re-begins): the command at a
    re-begin is that of a fresh follower given those 4 observations as its recorded history."""
    gap, v_follower, v_leader = scripted(3, 31, seed=11)
    model = Follower.load(checkpoints["Edit_LSTM"]).model
    rolling = Follower(model, history_steps=4, refresh_steps=10, safety=None)
    commands = _run_follower(rolling, gap, v_follower, v_leader, scalars=False)
    for k in (10, 20, 30):  # the re-begins after the first
        window = slice(k - 3, k + 1)
        history = np.stack(
            [gap[window], v_leader[window], v_follower[window], v_leader[window] - v_follower[window]], -1
        )
        fresh = Follower(model, history_steps=4, refresh_steps=10, safety=None)
        fresh.reset(history=history.transpose(1, 0, 2))  # (N, H, 4)
        np.testing.assert_allclose(fresh.step(gap[k], v_follower[k], v_leader[k]), commands[k], rtol=0, atol=1e-6)
    assert np.abs(commands[10] - commands[9]).max() > 1e-4  # the model acts and the state was swapped


def test_the_transformer_runs_past_its_position_table(checkpoints):
    follower = Follower.load(checkpoints["Edit_Transformer"], refresh_s=math.inf)
    assert follower.refresh_steps == MAX_POSITIONS - follower.history_steps
    gap, v_follower, v_leader = scripted(2, MAX_POSITIONS + 100, seed=6)
    commands = np.stack([follower.step(gap[k], v_follower[k], v_leader[k]) for k in range(len(gap))])
    assert np.isfinite(commands).all()


# -- the filter on its own: the guarantee behind "zero collisions" ----------------------------------------------


def worst_case_stop(gap: float, v: float, v_leader: float, v_next: float, config: SafetyConfig, dt: float) -> float:
    """Smallest gap [m] when the follower reaches ``v_next`` at the next step and then brakes at
    min(max_braking, leader_max_braking) while the leader brakes at leader_max_braking from now on (the
    project's trapezoid gap update)."""
    b = min(config.max_braking, config.leader_max_braking)
    g, ego, lead = (torch.tensor([x], dtype=torch.float64) for x in (gap, v, v_leader))
    ego_next = torch.tensor([v_next], dtype=torch.float64)
    smallest = gap
    for _ in range(10_000):
        lead_next = (lead - config.leader_max_braking * dt).clamp_min(0.0)
        g = spacing_update(g, lead - ego, lead_next - ego_next, dt)
        smallest = min(smallest, float(g))
        if float(ego_next) == 0.0 and float(lead_next) == 0.0:
            break
        ego, lead, ego_next = ego_next, lead_next, (ego_next - b * dt).clamp_min(0.0)
    return smallest


@pytest.mark.parametrize(
    ("gap", "v_follower", "v_leader"), [(50.0, 20.0, 0.0), (30.0, 30.0, 30.0), (12.0, 25.0, 22.0), (5.0, 3.0, 6.0)]
)
@pytest.mark.parametrize("braking", [8.0, 6.0])
def test_the_safe_speed_is_exactly_the_fastest_safe_speed(gap, v_follower, v_leader, braking):
    config = SafetyConfig(max_braking=braking)
    dt = 0.1
    bound = float(safe_speed(np.array([gap]), np.array([v_follower]), np.array([v_leader]), dt, config)[0])
    assert bound > 0
    assert worst_case_stop(gap, v_follower, v_leader, bound, config, dt) >= config.standstill_gap - 1e-9
    # a little faster and the worst case ends inside the reserve: the bound is tight
    assert worst_case_stop(gap, v_follower, v_leader, bound + 0.05, config, dt) < config.standstill_gap
    # the same formula on plain floats (the batch-1 path)
    single = safe_speed(gap, v_follower, v_leader, dt, config)
    assert isinstance(single, float) and single == bound


@pytest.mark.parametrize(("braking", "leader_braking"), [(8.0, 8.0), (6.0, 8.0), (8.0, 5.0)])
def test_the_safe_speed_keeps_the_standstill_gap_at_the_next_step_of_the_trapezoid(braking, leader_braking):
    """The next-step condition is the physics' trapezoid gap update itself: reaching the safe speed while the
    leader brakes at its limit leaves at least the standstill gap, and exactly it where that condition binds."""
    config = SafetyConfig(max_braking=braking, leader_max_braking=leader_braking)
    dt = 0.1
    rng = np.random.default_rng(3)
    v_follower = rng.uniform(0.0, 40.0, 20_000)
    v_leader = np.clip(v_follower + rng.uniform(-3.0, 3.0, v_follower.size), 0.0, None)
    gap = config.standstill_gap + rng.uniform(0.0, 3.0, v_follower.size)
    bound = safe_speed(gap, v_follower, v_leader, dt, config)
    leader_next = np.maximum(v_leader - leader_braking * dt, 0.0)
    next_gap = spacing_update(gap, v_leader - v_follower, leader_next - bound, dt)
    feasible = bound >= 0
    assert (next_gap[feasible] >= config.standstill_gap - 1e-12).all()
    binding = np.abs(next_gap - config.standstill_gap) < 1e-9
    assert 10 < (binding & feasible).sum() < feasible.sum()  # it binds in some states, the stop in others


@settings(max_examples=40, deadline=None)
@given(
    v=st.floats(0.0, 40.0),
    v_leader=st.floats(0.0, 40.0),
    extra=st.floats(0.0, 30.0),
    braking=st.sampled_from([8.0, 6.0]),
    leader_braking=st.sampled_from([8.0, 5.0]),
    seed=st.integers(0, 2**31),
)
# both stopped at the smallest safe gap: the follower creeps, is stopped exactly on the reserve, and the next
# state's "standing still" check then sat 3.5e-15 m on the wrong side of it (counted infeasible)
@example(v=0.0, v_leader=0.0, extra=0.0, braking=8.0, leader_braking=8.0, seed=225)
def test_the_filter_never_lets_an_aggressive_controller_collide(v, v_leader, extra, braking, leader_braking, seed):
    """Whatever the controller asks for (here: random, mostly full throttle) and however the leader moves within
    its stated braking limit, a follower that starts in a safe state keeps at least the standstill gap."""
    config = SafetyConfig(max_braking=braking, leader_max_braking=leader_braking)
    dt = 0.1
    rng = np.random.default_rng(seed)
    # the smallest safe gap for this state (full braking just meets the bound), plus extra
    lo, hi = 0.0, 1e4
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        ok = safe_speed(np.array([mid]), np.array([v]), np.array([v_leader]), dt, config)[0] >= max(v - braking * dt, 0)
        lo, hi = (lo, mid) if ok else (mid, hi)
    gap = torch.tensor([hi + extra], dtype=torch.float64)
    ego, lead = torch.tensor([v], dtype=torch.float64), torch.tensor([v_leader], dtype=torch.float64)
    safety = SafetyFilter(config, dt)
    safety.reset(1)
    for _ in range(300):
        wish = np.array([config.max_acceleration if rng.random() < 0.7 else rng.uniform(-8, 3)])
        command = safety(gap.numpy(), ego.numpy(), lead.numpy(), wish)
        lead_next = (lead + dt * rng.choice([-leader_braking, -leader_braking, 0.0, 1.0])).clamp(0.0, 40.0)
        _, ego_next, _ = advance(gap, ego, lead, lead_next, torch.from_numpy(command), dt)
        gap = spacing_update(gap, lead - ego, lead_next - ego_next, dt)
        ego, lead = ego_next, lead_next
        assert float(gap) >= config.standstill_gap - 1e-6
    assert safety.counts["infeasible"][0] == 0


# -- the inference fast path: the commands of the model's own step -------------------------------------------------

FUSED_CONFIGS = [
    EDIT_LSTM_IDM,
    ModelConfig("lstm_idm", conditioned=True, metric="speed", hidden=8, idm_per_step=False),
    ModelConfig("lstm", conditioned=True, metric="headway", hidden=8),
    ModelConfig("lstm", hidden=8),
]


def _run_follower(follower: Follower, gap: np.ndarray, v_follower: np.ndarray, v_leader: np.ndarray, scalars: bool):
    """Commands (steps, N) of ``follower`` for scripted states; batch 1 through plain floats if ``scalars``."""
    if scalars:
        return np.array(
            [[follower.step(float(gap[k, 0]), float(v_follower[k, 0]), float(v_leader[k, 0]))] for k in range(len(gap))]
        )
    return np.stack([follower.step(gap[k], v_follower[k], v_leader[k]) for k in range(len(gap))])


@pytest.mark.parametrize("config", FUSED_CONFIGS, ids=lambda c: f"{c.display_name}{'' if c.idm_per_step else '_event'}")
@pytest.mark.parametrize("n", [1, 3])
def test_the_fast_path_gives_the_commands_of_the_plain_step(normalization, config, n):
    """Across re-begins (every 1.2 s, so the step index restarts several times) and a change of psi mid-run, with
    the filter off so that nothing masks a difference; batch 1 through the plain-float path, batch 3 as arrays."""
    model = make_model(config, normalization, seed=1)
    gap, v_follower, v_leader = scripted(n, 50, seed=7)
    runs = {}
    for fused in (True, False):
        with fastpath.enabled():  # whatever EDITFOLLOWER_FAST_PATHS says
            follower = Follower(model, refresh_steps=12, safety=None, fused=fused)
        assert follower.fused is fused
        if follower.conditioned:
            follower.set_discourtesy(factor=np.linspace(0.6, 1.4, n) if n > 1 else 0.7)
        with fastpath.enabled():
            first = _run_follower(follower, gap[:31], v_follower[:31], v_leader[:31], scalars=n == 1)
            if follower.conditioned:
                follower.set_discourtesy(factor=1.3)  # re-begins at the next step, mid-way between refreshes
            rest = _run_follower(follower, gap[31:], v_follower[31:], v_leader[31:], n == 1)
        runs[fused] = np.concatenate([first, rest])
    assert np.isfinite(runs[True]).all() and np.abs(np.diff(runs[True], axis=0)).max() > 1e-3  # the model acts
    np.testing.assert_allclose(runs[True], runs[False], rtol=0, atol=1e-5)


@pytest.mark.parametrize("config", FUSED_CONFIGS[:3], ids=["per_step", "per_event", "lstm"])
def test_an_inference_step_under_inference_mode_matches_model_step(normalization, config):
    """The fast step the follower drives gives the model's own commands (a per-event lstm_idm declines: its
    horizon is the IDM alone, the plain step)."""
    model = make_model(config, normalization, seed=2)
    gap, v_follower, v_leader = scripted(4, 30, seed=8)
    history = torch.tensor(
        np.stack([gap[:20], v_leader[:20], v_follower[:20], v_leader[:20] - v_follower[:20]], -1), dtype=torch.float32
    )
    history = history.transpose(0, 1).contiguous()  # (4, 20, 4)
    psi = torch.tensor([0.5, 0.8, 1.1, 1.6]) * float(normalization.psi_median[config.metric])
    with fastpath.enabled(), torch.inference_mode():
        step = fastpath.inference_step(model, history, psi, 10)
        if not config.idm_per_step:
            assert step is None
            return
        state = model.begin(history, psi)
        for k in range(10):
            i = 20 + k
            observation = torch.tensor(
                np.stack([gap[i], v_leader[i], v_follower[i], v_leader[i] - v_follower[i]], -1), dtype=torch.float32
            )
            fast = step.forward(k, observation)
            generic, state = model.step(state, observation)
            torch.testing.assert_close(fast, generic, rtol=0, atol=1e-5)
            assert not fast.requires_grad  # nothing kept for a backward


def test_models_without_a_fast_path_a_declining_one_or_fast_paths_off_take_the_plain_step(normalization, models):
    assert not Follower(models["Edit_Transformer"]).fused and not Follower(models["IDM"]).fused
    model = make_model(ModelConfig("lstm", hidden=8), normalization, seed=3)
    gap, v_follower, v_leader = scripted(2, 25, seed=9)
    generic = _run_follower(Follower(model, refresh_steps=10, fused=False), gap, v_follower, v_leader, scalars=False)
    with fastpath.disabled():
        switched_off = Follower(model, refresh_steps=10)
        assert not switched_off.fused
        np.testing.assert_array_equal(_run_follower(switched_off, gap, v_follower, v_leader, scalars=False), generic)
    with fastpath.enabled():
        registered = fastpath.find(model)
        assert registered is not None and registered.inference is not None
        # the fast path's protocol: None declines, and the caller steps model.step
        fastpath.register(type(model), inference=lambda model, history, psi, horizon: None, rollout=registered.rollout)
        try:
            declined = Follower(model, refresh_steps=10)
            assert declined.fused
            np.testing.assert_array_equal(_run_follower(declined, gap, v_follower, v_leader, scalars=False), generic)
        finally:
            fastpath.register(type(model), inference=registered.inference, rollout=registered.rollout)


# -- hostile input: refused observations leave no trace, model faults are braked, far requests refused --------------


def _accepted(gap: float, v_follower: float, v_leader: float) -> bool:
    """Whether the follower accepts the observation (the stated limits)."""
    return 0 <= gap <= MAX_GAP and 0 <= v_follower <= MAX_SPEED and 0 <= v_leader <= MAX_SPEED


any_number = st.floats(-1e300, 1e300, allow_nan=False)
observation = st.one_of(
    st.tuples(finite_gap, finite_speed, finite_speed),  # accepted
    st.tuples(any_number, finite_speed, finite_speed),
    st.tuples(finite_gap, any_number, any_number),
)


@settings(max_examples=25, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(observations=st.lists(observation, min_size=1, max_size=8))
@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("name", ["Edit_LSTM", "Edit_Transformer"])
def test_a_refused_observation_leaves_no_trace(models, name, n, observations):
    """For any finite numbers, a step refuses exactly what lies outside the limits, and otherwise commands a
    finite number within the filter's limits; the next accepted step gives what a twin that never saw the refused
    one commands (the recurrent LSTM state and the transformer's rolling history stay clean). Batch 1 through
    plain floats, batch 2 as arrays (a refused array refuses the whole batch)."""
    config = SafetyConfig()
    follower, twin = Follower(models[name], safety=config), Follower(models[name], safety=config)
    for k, (gap, v_follower, v_leader) in enumerate([(25.0, 20.0, 19.0), *observations]):
        args = (gap, v_follower, v_leader) if n == 1 else (np.full(n, gap), np.array([v_follower, 15.0]), v_leader)
        if not _accepted(gap, v_follower, v_leader):
            with pytest.raises(ObservationError, match=r"of vehicle 0 is .*(negative|above the)"):
                follower.step(*args)
            continue
        command = follower.step(*args)
        assert np.array_equal(command, twin.step(*args)), k
        assert np.isfinite(command).all()
        assert (-config.max_braking <= np.asarray(command)).all() and (
            np.asarray(command) <= config.max_acceleration
        ).all()


def test_a_refused_history_is_named_and_leaves_the_follower_as_it_was(checkpoints):
    follower = Follower.load(checkpoints["Edit_LSTM"])
    follower.step(np.full(2, 25.0), 20.0, 19.0)
    history = np.tile([30.0, 20.0, 20.0, 0.0], (2, 40, 1))
    history[1, 5, 2] = 1e39
    with pytest.raises(ObservationError, match="history v_follower of vehicle 1 is 1e\\+39 m/s, above"):
        follower.reset(history=history)
    assert follower.n_vehicles == 2
    twin = Follower.load(checkpoints["Edit_LSTM"])
    twin.step(np.full(2, 25.0), 20.0, 19.0)
    assert np.array_equal(follower.step(np.full(2, 26.0), 20.0, 19.0), twin.step(np.full(2, 26.0), 20.0, 19.0))


@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("safety", [None, SafetyConfig()], ids=["filter off", "filter on"])
def test_a_non_finite_model_command_is_braked_and_the_model_begun_again(normalization, n, safety):
    """A model whose state and command go NaN at one step (a model fault): that step brakes, counted as
    ``non_finite``, and the next begins the model again from the rolling history: the command of a follower
    started from that history."""
    model = make_model(ModelConfig("lstm", conditioned=True, metric="speed", hidden=8), normalization, seed=4)
    plain_step, calls = model.step, []

    def faulty(state, observation):
        command, state = plain_step(state, observation)
        calls.append(1)
        if len(calls) == 20:  # the 20th step poisons the recurrent state
            return command * math.nan, state._replace(h=state.h * math.nan, c=state.c * math.nan)
        return command, state

    model.step = faulty
    gap, v_follower, v_leader = scripted(n, 25, seed=10)
    follower = Follower(model, safety=safety, fused=False)

    def step(k: int) -> np.ndarray:
        return np.atleast_1d(follower.step(*((x[k, 0] if n == 1 else x[k]) for x in (gap, v_follower, v_leader))))

    commands = np.stack([step(k) for k in range(19)])
    fault = step(19)
    if safety is None:
        assert np.array_equal(fault, np.full(n, -ACCEL_LIMIT))
    else:  # full braking, reached at the jerk bound
        expected = np.maximum(commands[-1] - safety.max_jerk * follower.dt, -safety.max_braking)
        np.testing.assert_allclose(fault, expected, rtol=0, atol=1e-12)
        assert np.array_equal(follower.interventions["non_finite"], np.full(n, 1))
        assert follower.last_intervened.all()
    after = step(20)
    assert np.isfinite(after).all() and np.isfinite([step(k) for k in range(21, 25)]).all()
    if safety is not None:  # the model was begun again: no further fault
        assert np.array_equal(follower.interventions["non_finite"], np.full(n, 1))
    if safety is None:  # (with the filter, the jerk bound ties the command to the braking before)
        # the rolling history at step 20: the first observation held (steady start), then steps 1 ... 20
        rows = [0] * (follower.history_steps - 20) + list(range(1, 21))
        history = np.stack([gap[rows], v_leader[rows], v_follower[rows], v_leader[rows] - v_follower[rows]], -1)
        fresh = Follower(model, safety=None, fused=False)
        fresh.reset(history=history.transpose(1, 0, 2))
        np.testing.assert_array_equal(after, np.atleast_1d(fresh.step(gap[20], v_follower[20], v_leader[20])))


def test_the_filter_brakes_a_nan_or_infinite_command():
    config = SafetyConfig()
    safety = SafetyFilter(config, 0.1)
    safety.reset(3)
    state = (np.full(3, 50.0), np.full(3, 20.0), np.full(3, 20.0))
    assert np.array_equal(safety(*state, np.array([math.nan, math.inf, -math.inf])), np.full(3, -config.max_braking))
    ramp = safety(*state, np.array([math.nan, 0.0, 0.0]))  # from full braking: the jerk bound still holds
    assert ramp[0] == -config.max_braking and (ramp[1:] == -config.max_braking + config.max_jerk * 0.1).all()
    assert safety.counts["non_finite"].tolist() == [2, 1, 1]
    one = SafetyFilter(config, 0.1)
    one.reset(1)
    assert one.one(50.0, 20.0, 20.0, 0.5) == 0.5
    assert one.one(50.0, 20.0, 20.0, math.nan) == 0.5 - config.max_jerk * 0.1  # braking at the jerk bound
    assert one.counts["non_finite"][0] == 1 and one.last_intervened[0]


def test_discourtesy_far_outside_the_training_range_is_refused(checkpoints, normalization):
    follower = Follower.load(checkpoints["Edit_LSTM_IDM"])
    median = normalization.psi_median["headway"]
    assert follower.psi_range == pytest.approx((FACTOR_RANGE[0] * median, FACTOR_RANGE[1] * median))
    follower.set_discourtesy(factor=0.8)
    for kwargs in (
        {"factor": 1e9},
        {"factor": 1e-9},
        {"psi": 1e9},
        {"psi": 1e-9 * median},
        {"factor": [1.0, 1e9]},
    ):
        with pytest.raises(EditFollowerError, match="far outside the training range; the follower accepts psi in"):
            follower.set_discourtesy(**kwargs)
    assert follower.psi_factor == pytest.approx(0.8)  # a refused request changes nothing
    for factor in (*FACTOR_RANGE, 0.05, 3.0):  # the edges, and the page's slider ends
        follower.set_discourtesy(factor=factor)
        assert math.isfinite(follower.step(25.0, 20.0, 19.0))
    follower.set_discourtesy(psi=FACTOR_RANGE[1] * median)
    assert Follower.load(checkpoints["LSTM"]).psi_range is None
    # a linear-scale model (psi may be <= 0): the median +- LINEAR_PSI_SPREAD training standard deviations
    linear = Follower(
        make_model(ModelConfig("lstm", conditioned=True, metric="headway", hidden=8, psi_scale="linear"), normalization)
    )
    spread = LINEAR_PSI_SPREAD * normalization.psi_std["headway"]
    assert linear.psi_range == pytest.approx((median - spread, median + spread))
    linear.set_discourtesy(psi=median - 0.9 * spread)
    with pytest.raises(EditFollowerError, match="20 std of the median"):
        linear.set_discourtesy(psi=median + 1.1 * spread)


# -- the driver's style: a factor of the recorded history's psi, held while the ACC drives ------------------------


def recorded_history(n: int, seed: int = 5) -> np.ndarray:
    """(n, 40, 4) raw ``[gap, v_leader, v_follower, dv]`` of varied following: a driver's last 4 s."""
    gap, v_follower, v_leader = scripted(n, 40, seed)
    return np.stack([gap.T, v_leader.T, v_follower.T, (v_leader - v_follower).T], axis=-1)


@pytest.fixture(scope="module")
def anchored(normalization, tmp_path_factory):
    """An Edit_LSTM_IDM headway checkpoint trained with ``anchor="history"`` (requests: factors of the history psi)."""
    train = {**TRAIN, "anchor": "history", "courtesy_mode": "magnitude", "smooth": 1}
    payload = checkpoint_payload(make_model(EDIT_LSTM_IDM, normalization), train, "test")
    return save_checkpoint(tmp_path_factory.mktemp("anchored") / "history.pt", payload)


def test_the_style_is_the_anchor_psi_of_the_recorded_history(anchored):
    follower = Follower.load(anchored)
    median = follower.psi_median
    assert follower.anchor == "history" and follower.style_source == "training median"
    assert follower.style_psi == pytest.approx(median)
    history = recorded_history(3)
    follower.reset(history)
    expected = follower.model.normalization.anchor_psi(
        torch.from_numpy(history), follower.dt, "headway", mode="magnitude", smooth=1
    ).numpy()
    assert follower.style_source == "history" and follower.style_psi.shape == (3,)
    np.testing.assert_allclose(follower.style_psi, expected, rtol=1e-12)
    assert np.abs(expected / median - 1).min() > 0.05  # an estimate, not the median fallback
    follower.set_discourtesy(factor=1.2)
    np.testing.assert_allclose(follower.psi, 1.2 * expected, rtol=1e-12)
    np.testing.assert_allclose(follower.psi_factor, 1.2)
    follower.set_discourtesy(psi=0.5)  # an absolute psi is absolute, its factor of the style reported
    np.testing.assert_allclose(follower.psi_factor, 0.5 / expected)
    # a history without a psi (the follower never above the time-gap speed): that vehicle takes the median
    standing = history.copy()
    standing[1, :, Feature.V_FOLLOWER] = 0.5
    follower.reset(standing)
    assert follower.style_psi[1] == pytest.approx(median) and follower.style_psi[0] == pytest.approx(expected[0])
    # no recorded history: the training median
    follower.reset()
    assert follower.style_source == "training median" and follower.style_psi == pytest.approx(median)


def test_the_style_is_held_while_the_acc_drives(anchored, monkeypatch):
    follower = Follower.load(anchored, refresh_s=2.0, fused=False)  # a re-begin every 20 steps
    begun: list[np.ndarray] = []
    begin = follower.model.begin

    def spy(history: torch.Tensor, psi: torch.Tensor | None):
        begun.append(psi.numpy().copy())
        return begin(history, psi)

    monkeypatch.setattr(follower.model, "begin", spy)
    follower.set_discourtesy(factor=1.3)
    follower.reset(recorded_history(2))
    style = follower.style_psi
    gap, v_follower, v_leader = scripted(2, 200, seed=7)
    for k in range(200):  # its own driving, much closer than the recorded driver's: not the style
        follower.step(0.5 * gap[k], v_follower[k], v_leader[k])
    assert len(begun) == 10
    assert np.array_equal(follower.style_psi, style) and follower.style_source == "history"
    for psi in begun:
        np.testing.assert_allclose(psi, (1.3 * style).astype(np.float32), rtol=0, atol=0)


def test_a_factor_set_before_reset_is_applied_to_the_new_style(anchored):
    follower = Follower.load(anchored)
    median = follower.psi_median
    follower.set_discourtesy(factor=np.array([0.8, 1.4]))
    assert follower.psi == pytest.approx([0.8 * median, 1.4 * median])
    follower.reset(recorded_history(2))
    np.testing.assert_allclose(follower.psi, [0.8, 1.4] * follower.style_psi, rtol=1e-12)
    np.testing.assert_allclose(follower.psi_factor, [0.8, 1.4])
    follower.reset()  # back to the median, the factor still a factor
    assert follower.psi == pytest.approx([0.8 * median, 1.4 * median])
    follower.set_discourtesy(psi=0.4)  # an absolute psi stays absolute
    follower.reset(recorded_history(2))
    assert follower.psi == pytest.approx(0.4)
    np.testing.assert_allclose(follower.psi_factor, 0.4 / follower.style_psi)
    with pytest.raises(EditFollowerError, match="a request for 2 vehicles, but the style is of 3"):
        follower.set_discourtesy(factor=np.array([1.0, 1.0]))
        follower.reset(recorded_history(3))
    assert follower.psi_factor == pytest.approx([1.0, 1.0])  # a refused reset leaves the follower as it was


def test_set_time_gap_is_an_absolute_headway_psi(checkpoints, anchored):
    follower = Follower.load(anchored)
    follower.reset(recorded_history(1))
    follower.set_time_gap(2.0)
    assert follower.psi == pytest.approx(0.5)  # the headway psi is the mean inverse time gap [1/s]
    np.testing.assert_allclose(follower.psi_factor, 0.5 / follower.style_psi)
    follower.set_time_gap(np.array([1.5]))
    assert follower.psi == pytest.approx([1 / 1.5])
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(EditFollowerError, match="time gap must be finite and positive"):
            follower.set_time_gap(bad)
    with pytest.raises(EditFollowerError, match="far outside the training range"):
        follower.set_time_gap(1e-4)
    with pytest.raises(EditFollowerError, match="needs a headway model"):
        Follower.load(checkpoints["Edit_LSTM"]).set_time_gap(2.0)
    with pytest.raises(EditFollowerError, match="baseline"):
        Follower.load(checkpoints["LSTM"]).set_time_gap(2.0)


def test_recorded_anchor_checkpoints_keep_the_median_as_the_style(checkpoints, normalization):
    old = Follower.load(checkpoints["Edit_LSTM_IDM"])  # a train_config without "anchor": from before it
    assert old.anchor == "recorded"
    old.set_discourtesy(factor=1.5)
    old.reset(recorded_history(2))
    assert old.style_source == "training median"
    np.testing.assert_allclose(old.style_psi, [old.psi_median] * 2)
    assert old.psi == pytest.approx(1.5 * old.psi_median)
    model = make_model(EDIT_LSTM_IDM, normalization)
    explicit = Follower(model, anchor="recorded")
    explicit.reset(recorded_history(1))
    assert explicit.style_source == "training median"
    with pytest.raises(EditFollowerError, match="unknown psi anchor"):
        Follower(model, anchor="horizon")
