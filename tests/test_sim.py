"""Closed-loop simulation: lead profiles, followers behind an emergency brake and a cut-in, platoons and string
stability, the size bounds and the progress bar, and the files `simulate` writes."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

import editfollower.control.sim.simulate as simulate_module
from editfollower.config import RunConfig
from editfollower.control.follower import MAX_GAP, MAX_SPEED, Follower
from editfollower.control.safety import SafetyConfig
from editfollower.control.sim.profiles import (
    LeadProfile,
    cut_in,
    emergency_brake,
    from_event,
    make_profile,
    parse_lead,
    sine,
    stop_and_go,
)
from editfollower.control.sim.simulate import (
    MAX_PLATOON,
    MAX_VEHICLES,
    amplification,
    check_fleet,
    simulate,
    string_stability,
)
from editfollower.control.sim.simulate_output import simulate_command, summarize
from editfollower.control.web.engine import trace_summary, traces_of
from editfollower.core.definitions import MIN_SPEED_FOR_TIME_GAP
from editfollower.core.discourtesy import discourtesy
from editfollower.core.errors import EditFollowerError
from editfollower.core.physics import Rollout, advance
from editfollower.data.store import write_events
from editfollower.data.synthetic import idm_population
from editfollower.data.windows import Normalization, WindowBatch, make_windows
from editfollower.evaluation.metrics import time_gaps
from editfollower.models import ModelConfig, build_model
from editfollower.models.checkpoint import checkpoint_payload, load_checkpoint, save_checkpoint
from editfollower.training.train import TrainConfig, train
from tests.helpers import make_event

FACTORS = (0.5, 0.75, 1.0, 1.25, 1.5)
DT = 0.1


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny Edit_LSTM_IDM trained for a few seconds on IDM drivers (headway knob)."""
    events, _ = idm_population(32, seed=0)
    out = tmp_path_factory.mktemp("trained")
    # the paper's recipe: its 3-epoch model settles well within the warm-up at every factor; these tests are about
    # the simulator (settling, a gap per psi), not about the training recipe
    config = TrainConfig(epochs=3, batch_size=64, alpha=1.0, patience=100, seed=0, anchor="recorded")
    train(
        RunConfig(ModelConfig("lstm_idm", conditioned=True, metric="headway", hidden=8), config),
        events,
        out,
        progress=False,
    )
    return out / "model.pt"


@pytest.fixture(scope="module")
def untrained(tmp_path_factory):
    """Random-weight checkpoints: an Edit_LSTM that ignores its leader (the filter must save it), and the IDM."""
    events, _ = idm_population(8, duration_s=16.0, seed=1)
    normalization = Normalization.fit(make_windows(events))
    out = tmp_path_factory.mktemp("untrained")
    paths = {}
    torch.manual_seed(0)
    for config in (ModelConfig("lstm", conditioned=True, metric="headway", hidden=8), ModelConfig("idm")):
        model = build_model(config, normalization).eval()
        payload = checkpoint_payload(model, {"hz": 10.0, "history_s": 4.0, "horizon_s": 11.0}, "test")
        paths[config.display_name] = save_checkpoint(out / f"{config.name}.pt", payload)
    return paths


# -- profiles -------------------------------------------------------------------------------------------------


def test_profiles_do_what_their_names_say():
    brake = emergency_brake(DT, speed=30.0, decel=8.0, at_s=5.0)
    assert brake.speed[0] == 30.0 and brake.speed[-1] == 0.0
    assert brake.max_deceleration == pytest.approx(8.0)
    assert brake.speed[round(5.0 / DT)] == 30.0 and brake.speed[round(5.0 / DT) + 10] == pytest.approx(22.0)
    assert brake.n_steps == round((5.0 + 30.0 / 8.0 + 10.0) / DT)
    wave = sine(DT, mean=20.0, amplitude=3.0, period_s=10.0, duration_s=100.0)
    assert wave.speed.mean() == pytest.approx(20.0, abs=1e-6) and wave.speed.max() == pytest.approx(23.0, abs=1e-3)
    waves = stop_and_go(DT, high=15.0, low=0.0, decel=2.0, accel=1.5)
    assert (waves.speed.min(), waves.speed.max()) == (0.0, 15.0)
    assert waves.max_deceleration == pytest.approx(2.0)
    merge = cut_in(DT, speed=25.0, at_s=10.0, gap_factor=0.5, speed_drop=2.0)
    (jump,) = np.flatnonzero(merge.gap_scale != 1.0)
    assert jump == 100 and merge.gap_scale[jump] == 0.5
    assert merge.speed[jump - 1] == 25.0 and merge.speed[jump] == 23.0
    event = make_event(n=250, dt=0.04)  # 25 Hz, 10 s
    recorded = from_event(event, DT)
    assert recorded.n_steps == 100 and recorded.speed[0] == pytest.approx(event.v_leader[0])
    np.testing.assert_allclose(recorded.speed[10], np.interp(1.0, np.arange(250) * 0.04, event.v_leader))


def test_lead_specs_parse_and_bad_specs_are_refused(tmp_path):
    wave = parse_lead("sine:mean=18,amplitude=4,period_s=12,duration_s=30", DT)
    assert wave.n_steps == 300 and wave.speed.max() == pytest.approx(22.0, abs=1e-3)
    assert parse_lead("constant", DT).speed[0] == 25.0
    events = [make_event(f"test/r/{i}-2/0", n=120, seed=i) for i in range(2)]
    store = write_events(tmp_path / "events.parquet", events)
    chosen = parse_lead(f"event:{store}#test/r/1-2/0", DT)
    np.testing.assert_allclose(chosen.speed, events[1].v_leader)
    assert parse_lead(f"event:{store}", DT).name == "event test/r/0-2/0"
    for spec, message in [
        ("warp", "unknown lead profile 'warp'"),
        ("sine:mean", "expected key=value"),
        ("sine:mean=fast", "expected key=value"),
        ("sine:colour=3", "lead profile sine"),
        (f"event:{store}#nope", "no event 'nope'"),
        ("cut_in:gap_factor=2", "gap_factor must be in"),
    ]:
        with pytest.raises(EditFollowerError, match=message):
            parse_lead(spec, DT)
    with pytest.raises(EditFollowerError, match="profile duration must be a positive number"):
        make_profile("constant", DT, duration_s=-1.0)


# -- closed loop ----------------------------------------------------------------------------------------------


def test_followers_start_at_their_own_equilibrium(trained):
    follower = Follower.load(trained)
    result = simulate(follower, make_profile("constant", DT, speed=25.0, duration_s=5.0), factors=FACTORS)
    assert np.abs(result.warmup_drift).max() < 0.5  # settled: the gap moved < 0.5 m in the warm-up's last 5 s
    assert np.abs(result.gap[:, -1] - result.gap[:, 0]).max() < 0.5  # and it stays there
    start = result.gap[:, 0]
    assert start.max() - start.min() > 1.0  # each psi keeps its own gap
    assert np.allclose(result.speed[:, 0], 25.0, atol=0.1)  # within 0.3 %: the per-step correction settles last


@pytest.mark.parametrize("name", ["trained Edit_LSTM_IDM", "untrained Edit_LSTM"])
def test_no_follower_collides_with_an_emergency_braking_leader(trained, untrained, name):
    path = trained if name.startswith("trained") else untrained["Edit_LSTM"]
    profile = emergency_brake(DT, speed=30.0, decel=8.0, at_s=5.0)
    guarded = simulate(Follower.load(path), profile, factors=FACTORS)
    assert not guarded.collisions.any()
    assert np.nanmin(guarded.gap) >= SafetyConfig().standstill_gap - 1e-6
    assert np.nanmin(guarded.command) >= -SafetyConfig().max_braking
    unguarded = simulate(Follower.load(path, safety=None), profile, factors=FACTORS)
    crashed = int(unguarded.collisions.sum())
    # measured, not asserted (the numbers for the report): how many collide without the filter
    print(f"\n{name}, emergency brake 30 m/s at 8 m/s^2: collisions without the filter {crashed}/{len(FACTORS)}")


def test_a_cut_in_that_halves_the_gap_is_survived_with_bounded_braking(trained):
    config = SafetyConfig()
    profile = cut_in(DT, speed=25.0, at_s=5.0, gap_factor=0.5, speed_drop=2.0, duration_s=30.0)
    result = simulate(Follower.load(trained, safety=config), profile, factors=FACTORS)
    k = 50
    dv = result.lead_speed - result.speed
    moved = result.gap[:, k - 1] + 0.5 * DT * (dv[:, k - 1] + dv[:, k])  # the trapezoid step, then the jump
    np.testing.assert_allclose(result.gap[:, k], 0.5 * moved, rtol=1e-12)  # the gap halved in one step
    assert not result.collisions.any()
    assert np.nanmin(result.gap) >= config.standstill_gap - 1e-6
    assert result.command.min() >= -config.max_braking
    assert np.nanmin(result.acceleration) >= -config.max_braking - 1e-9
    assert result.command.max() <= config.max_acceleration


def test_platoon_vehicles_follow_the_vehicle_ahead(untrained):
    follower = Follower.load(untrained["IDM"])
    profile = sine(DT, mean=20.0, amplitude=3.0, period_s=15.0, duration_s=60.0)
    result = simulate(follower, profile, platoon_size=4, warmup_s=30.0)
    assert result.n_vehicles == 4 and list(result.position) == [0, 1, 2, 3]
    np.testing.assert_array_equal(result.lead_speed[0], profile.speed)
    np.testing.assert_array_equal(result.lead_speed[1:], result.speed[:-1])
    ratios = string_stability(result, skip_s=0.0)
    assert ratios.shape == (1, 4) and np.isfinite(ratios).all() and (ratios > 0).all()
    np.testing.assert_allclose(ratios[0, 0], result.speed[0].std() / profile.speed.std())
    later = string_stability(result, "max_dev")  # the first quarter (15 s) left out by default
    v = result.speed[:2, 150:]
    np.testing.assert_allclose(later[0, 1], np.abs(v[1] - v[1].mean()).max() / np.abs(v[0] - v[0].mean()).max())


def test_every_vehicle_moves_by_physics_advance(untrained):
    """Each recorded step is advance's (speed and gap), a platoon vehicle's leader at t + dt the vehicle ahead."""
    follower = Follower.load(untrained["IDM"])
    profile = sine(DT, mean=20.0, amplitude=3.0, period_s=15.0, duration_s=20.0)
    result = simulate(follower, profile, platoon_size=3, warmup_s=5.0)
    as_t = lambda x: torch.from_numpy(np.ascontiguousarray(x))  # noqa: E731
    command, v_next, gap_next = advance(
        *(as_t(x[:, :-1]) for x in (result.gap, result.speed, result.lead_speed)),
        as_t(result.lead_speed[:, 1:]),
        as_t(result.command[:, :-1]),
        DT,
    )
    np.testing.assert_array_equal(v_next.numpy(), result.speed[:, 1:])
    np.testing.assert_array_equal(gap_next.numpy(), result.gap[:, 1:])
    np.testing.assert_array_equal(command.numpy(), result.command[:, :-1])


def test_amplification_is_the_ratio_of_speed_variations():
    t = np.arange(1000) * DT
    speeds = np.stack([20 + a * np.sin(2 * np.pi * t / 10.0) for a in (2.0, 3.0, 1.5)])
    np.testing.assert_allclose(amplification(speeds, "std"), [1.5, 0.5], rtol=1e-3)
    np.testing.assert_allclose(amplification(speeds, "max_dev"), [1.5, 0.5], rtol=1e-3)
    assert np.isnan(amplification(np.stack([np.full(10, 5.0), np.arange(10.0)]))).all()  # nothing to amplify
    with pytest.raises(EditFollowerError, match="unknown string-stability measure"):
        amplification(speeds, "peak")


def test_a_crashed_vehicle_stops_and_its_rows_say_so(untrained):
    """The untrained Edit_LSTM barely reacts to its leader: without the filter it drives into it."""
    profile = emergency_brake(DT, speed=30.0, decel=8.0, at_s=2.0)
    result = simulate(Follower.load(untrained["Edit_LSTM"], safety=None), profile, factors=(1.0,), warmup_s=0.0)
    assert result.collisions[0]
    first = int(np.flatnonzero(result.collided[0])[0])
    assert result.gap[0, first] <= 0  # the crash row keeps its gap
    assert np.isnan(result.gap[0, first + 1 :]).all() and (result.speed[0, first + 1 :] == 0).all()
    assert np.isnan(result.acceleration[0, first:]).all()
    assert summarize(result)["collisions"] == 1


def test_simulate_command_writes_trajectories_figures_and_a_summary(trained, untrained, tmp_path):
    paths = simulate_command(trained, "cut_in:duration_s=15,at_s=5", (0.5, 1.5), tmp_path / "run", warmup_s=20.0)
    assert set(paths) == {"trajectories", "figure", "summary"}
    table = pq.read_table(paths["trajectories"])
    assert table.column_names == [
        "time_s",
        "vehicle",
        "group",
        "position",
        "psi",
        "psi_factor",
        "gap_m",
        "speed_mps",
        "lead_speed_mps",
        "acceleration_mps2",
        "command_mps2",
        "time_gap_s",
        "filter_intervened",
        "collided",
    ]
    frame = table.to_pandas()
    assert len(frame) == 2 * 150
    assert frame.groupby("vehicle")["psi_factor"].first().tolist() == [0.5, 1.5]
    median = load_checkpoint(trained).normalization.psi_median["headway"]
    np.testing.assert_allclose(frame.groupby("vehicle")["psi"].first(), [0.5 * median, 1.5 * median], rtol=1e-6)
    np.testing.assert_allclose(frame["time_gap_s"], frame["gap_m"] / frame["speed_mps"])
    meta = json.loads(table.schema.metadata[b"editfollower"])
    assert meta["model"] == "Edit_LSTM_IDM" and meta["safety"]["max_braking"] == 8.0
    assert paths["figure"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads(paths["summary"].read_text())
    assert summary["collisions"] == 0 and len(summary["vehicles"]) == 2 and summary["psi_metric"] == "headway"

    platoon = simulate_command(untrained["IDM"], "sine:duration_s=30", None, tmp_path / "platoon", platoon=3)
    assert {"string_stability", "platoon_speed"} <= set(platoon)
    assert len(json.loads(platoon["summary"].read_text())["string_stability_std"][0]) == 3
    with pytest.raises(EditFollowerError, match="baseline without a discourtesy knob"):
        simulate_command(untrained["IDM"], "constant", (1.0,), tmp_path / "x")
    assert not (tmp_path / "x" / "trajectories.parquet").exists()


def test_too_many_vehicles_are_refused_before_any_work(untrained, tmp_path):
    nowhere = tmp_path / "no-such-checkpoint.pt"  # the size is refused before the checkpoint is read
    with pytest.raises(EditFollowerError, match=f"platoon_size must be a whole number from 1 to {MAX_PLATOON}"):
        simulate_command(nowhere, "constant", None, tmp_path / "out", platoon=MAX_PLATOON + 1)
    many = MAX_VEHICLES // MAX_PLATOON + 1
    with pytest.raises(EditFollowerError, match=f"= {many * MAX_PLATOON} vehicles; simulate drives at most"):
        simulate_command(nowhere, "constant", [1.0] * many, tmp_path / "out", platoon=MAX_PLATOON)
    assert not (tmp_path / "out").exists()
    assert check_fleet(MAX_VEHICLES // MAX_PLATOON, MAX_PLATOON) == MAX_VEHICLES  # the bounds themselves pass
    follower = Follower.load(untrained["IDM"])
    profile = make_profile("constant", DT, speed=20.0, duration_s=2.0)
    for size in (0, 2.5, 10**6):
        with pytest.raises(EditFollowerError, match="platoon_size must be a whole number"):
            simulate(follower, profile, platoon_size=size)
    with pytest.raises(EditFollowerError, match="a speed above the follower's 100 m/s"):
        simulate(follower, LeadProfile("fast", DT, np.full(10, MAX_SPEED + 1.0)))
    assert follower.n_vehicles is None  # nothing was driven


def test_long_runs_show_a_progress_bar_unless_quiet(untrained, monkeypatch, capsys):
    follower = Follower.load(untrained["IDM"])
    profile = make_profile("constant", DT, speed=20.0, duration_s=3.0)
    simulate(follower, profile, platoon_size=2, warmup_s=1.0)
    assert "simulate 2 vehicles" not in capsys.readouterr().err  # a short run: no bar
    monkeypatch.setattr(simulate_module, "PROGRESS_MIN_VEHICLE_STEPS", 100)
    simulate(follower, profile, platoon_size=2, warmup_s=1.0, progress=False)
    assert "simulate 2 vehicles" not in capsys.readouterr().err
    result = simulate(follower, profile, platoon_size=2, warmup_s=1.0)
    err = capsys.readouterr().err
    assert "simulate 2 vehicles" in err and "/50 " in err  # two warm-ups of 10 steps and the 30 recorded
    assert result.gap.shape == (2, 30)


def test_a_follower_left_beyond_its_range_observes_the_largest_gap(untrained):
    """The leader speeds off to 99 m/s; the IDM keeps its desired speed and falls more than MAX_GAP behind."""
    speed = np.minimum(np.arange(2000) * DT * 5.0, MAX_SPEED - 1.0)
    result = simulate(Follower.load(untrained["IDM"]), LeadProfile("runaway", DT, speed), warmup_s=0.0)
    assert result.gap[0, -1] > MAX_GAP and np.isfinite(result.command).all()


def test_the_simulator_the_page_and_the_metrics_report_the_same_time_gaps(untrained):
    """One time gap (editfollower.core.definitions): a run that slows through 1 m/s to a stop and back has the same
    time gaps in the simulator's rows and summary, the page's trace and summary and the evaluation metrics, and
    the headway psi averages the inverse over the same samples."""
    result = simulate(Follower.load(untrained["IDM"]), stop_and_go(DT, duration_s=60.0), warmup_s=10.0)
    speed, gap = result.speed[0], result.gap[0]
    assert ((speed > 0.1) & (speed <= MIN_SPEED_FOR_TIME_GAP)).any() and (speed > 5.0).any()
    simulator = result.time_gap[0]
    moving = speed > MIN_SPEED_FOR_TIME_GAP
    np.testing.assert_array_equal(np.isfinite(simulator), moving)
    np.testing.assert_allclose(simulator[moving], gap[moving] / speed[moving], rtol=1e-15)
    trace = traces_of(result)[0]
    np.testing.assert_array_equal(trace.time_gap, simulator)
    row = lambda x: torch.from_numpy(x[None].copy())  # noqa: E731
    rollout = Rollout(speed=row(speed), gap=row(gap), acceleration=row(result.acceleration[0]), command=row(gap))
    windows = WindowBatch(
        history=torch.zeros(1, 1, 4, dtype=torch.float64),
        leader_speed=row(result.lead_speed[0]),
        speed=row(speed),
        gap=row(gap),
        mask=torch.ones(1, len(speed), dtype=torch.bool),
        psi={},
        event_index=torch.zeros(1, dtype=torch.long),
        start=torch.zeros(1, dtype=torch.long),
        dt=DT,
    )
    evaluated = time_gaps(rollout, windows)
    np.testing.assert_array_equal(evaluated, simulator[moving])
    mean = float(evaluated.mean())
    assert trace_summary(trace)["mean_time_gap_s"] == pytest.approx(mean, rel=1e-12)
    assert summarize(result)["vehicles"][0]["mean_time_gap_s"] == pytest.approx(mean, rel=1e-12)
    headway = float(discourtesy(row(speed), DT, "headway", gap=row(gap))[0])
    assert headway == pytest.approx(float(np.mean(1.0 / evaluated)), rel=1e-12)
