"""SUMO in the loop: the Follower really drives SUMO vehicles (replaying SUMO's own record through a fresh Follower
gives the speeds SUMO applied), the scenarios are what they claim (scripted leader, closed ring, perturbation),
and the comparison with SUMO's IDM and ACC writes complete outputs. Skipped only if SUMO cannot be imported."""

from __future__ import annotations

import json
import math
import sys
import xml.etree.ElementTree as ET
from dataclasses import replace

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import torch

from editfollower.control.follower import Follower
from editfollower.control.sim.sumo import (
    PARQUET_SCHEMA,
    SCENARIOS,
    HighwayScenario,
    RingScenario,
    build_network,
    detector_flow,
    format_summary,
    lead_speed,
    load_backend,
    make_scenario,
    run_sumo,
    speed_matrix,
    sumo_available,
)
from editfollower.control.sim.sumo import backend as backend_module
from editfollower.control.sim.sumo.scenario import SCENARIO_TYPES, routes_xml
from editfollower.core.definitions import MIN_SPEED_FOR_TIME_GAP
from editfollower.core.errors import EditFollowerError, MissingDependencyError
from editfollower.data.synthetic import idm_population
from editfollower.data.windows import Normalization, make_windows
from editfollower.models import ModelConfig, build_model
from editfollower.models.checkpoint import checkpoint_payload, save_checkpoint

SUMO_MISSING = sumo_available()
needs_sumo = pytest.mark.skipif(SUMO_MISSING is not None, reason=f"SUMO cannot be imported: {SUMO_MISSING}")
TRAIN = {"hz": 10.0, "history_s": 4.0, "horizon_s": 11.0}
FCD_COLUMNS = {"run", "time_s", "vehicle", "controller", "position", "x_m", "pos_m", "speed_mps", "gap_m", "time_gap_s"}


@pytest.fixture(scope="module")
def normalization() -> Normalization:
    events, _ = idm_population(8, duration_s=16.0, seed=3)
    return Normalization.fit(make_windows(events))


def write_checkpoint(path, config: ModelConfig, normalization: Normalization):
    """An untrained checkpoint (random weights; an untrained lstm_idm drives like a typical IDM)."""
    torch.manual_seed(0)
    model = build_model(config, normalization).eval()
    return save_checkpoint(path, checkpoint_payload(model, TRAIN, "test"))


@pytest.fixture(scope="module")
def checkpoint(normalization, tmp_path_factory):
    config = ModelConfig("lstm_idm", conditioned=True, metric="headway", hidden=8)
    return write_checkpoint(tmp_path_factory.mktemp("sumo") / "edit.pt", config, normalization)


@pytest.fixture(scope="module")
def highway(checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("highway")
    result = run_sumo(checkpoint, "highway", out=out, duration_s=60.0, warmup_s=15.0, n_vehicles=6)
    return result, out


def test_lead_profile_brakes_holds_and_recovers():
    s = make_scenario("highway", warmup_s=30.0)
    t = np.array([0.0, 30.0, 31.0, 30.0 + 10 / 1.5, 40.0, 41.67 + 5.0, 200.0])
    np.testing.assert_allclose(lead_speed(s, t), [25, 25, 23.5, 15, 15, 20, 25], atol=0.01)


def test_detector_flow_of_a_uniform_platoon_is_speed_over_spacing():
    rows = [
        {"vehicle": f"v{i}", "time_s": t, "pos_m": 500.0 - 40.0 * i + 20.0 * t}
        for i in range(5)
        for t in np.arange(0, 60, 0.1)
    ]
    flow, crossed = detector_flow(pd.DataFrame(rows), 600.0)
    assert crossed == 5
    assert flow == pytest.approx(3600 * 20.0 / 40.0)  # 1800 veh/h


def test_missing_sumo_names_the_extra(monkeypatch):
    monkeypatch.setattr(backend_module, "sumo_home", lambda: None)
    with pytest.raises(MissingDependencyError, match=r"pip install editfollower\[sumo\]"):
        load_backend()


def test_unknown_scenario_and_backend_are_refused():
    with pytest.raises(EditFollowerError, match="unknown SUMO scenario 'town'"):
        make_scenario("town")
    with pytest.raises(EditFollowerError, match="unknown SUMO backend"):
        load_backend("carla")
    with pytest.raises(EditFollowerError, match="do not fit"):
        make_scenario("ring", n_vehicles=50, ring_length_m=230.0)
    with pytest.raises(EditFollowerError, match="highway: no scenario field ring_length_m"):
        make_scenario("highway", ring_length_m=230.0)


def test_scenarios_are_data():
    """Each name builds its kind's dataclass; a modified copy gives another road and other placements."""
    assert {"highway": HighwayScenario, "ring": RingScenario} == SCENARIO_TYPES
    for name in SCENARIOS:
        s = make_scenario(name)
        assert type(s) is SCENARIO_TYPES[name] and s.name == name
    ring = make_scenario("ring")
    longer = replace(ring, ring_length_m=460.0)
    assert longer.nodes_edges_xml() != ring.nodes_edges_xml()
    assert 'length="115.000000"' in longer.nodes_edges_xml()[1]  # 4 arcs of 460 m / 4
    assert longer.vehicles()[0].depart_pos != ring.vehicles()[0].depart_pos
    highway = make_scenario("highway", n_vehicles=2)
    kinds = {"leader": "leader", "f001": "IDM", "f002": "IDM"}
    faster = replace(highway, cruise_speed=30.0)
    assert 'departSpeed="30.000000"' in routes_xml(faster, kinds) and "30.000000" not in routes_xml(highway, kinds)
    assert highway.scripted_ids == ("leader",) and highway.braking() is None and ring.braking().position == 0
    assert ring.scripted_ids == () and ring.settling() is None and highway.settling().n_vehicles == 1


@needs_sumo
def test_network_follows_the_scenario_fields(tmp_path):
    backend = load_backend()
    for length in (230.0, 1000.0):
        s = make_scenario("ring", ring_length_m=length)
        net = ET.parse(build_network(s, tmp_path / f"ring{length:g}", backend)).getroot()
        lanes = [float(lane.get("length")) for lane in net.iter("lane")]
        assert len(lanes) == s.n_edges and sum(lanes) == pytest.approx(length, abs=1e-3)  # no junction lanes


@needs_sumo
def test_baseline_checkpoint_refuses_psi_factors(normalization, tmp_path):
    path = write_checkpoint(tmp_path / "base.pt", ModelConfig("lstm_idm", hidden=8), normalization)
    with pytest.raises(EditFollowerError, match="without a discourtesy knob"):
        run_sumo(path, "highway", psi_factors=(0.5,), duration_s=5.0, warmup_s=1.0)


@needs_sumo
def test_highway_runs_every_controller_without_collisions(highway):
    result, _ = highway
    summary = result.summary.set_index("run")
    assert list(summary.index) == [
        "Edit_LSTM_IDM psi x0.5",
        "Edit_LSTM_IDM psi x1",
        "Edit_LSTM_IDM psi x1.5",
        "SUMO IDM",
        "SUMO ACC",
    ]
    assert (summary["collisions"] == 0).all() and (summary["sumo_collisions"] == 0).all()
    assert (summary["min_gap_m"] > 0).all()
    for column in ("mean_time_gap_s", "p5_time_gap_s", "throughput_veh_h", "amplification_max"):
        assert np.isfinite(summary[column].to_numpy(dtype=float)).all(), column
    assert (summary["p5_time_gap_s"] <= summary["mean_time_gap_s"]).all()
    assert summary.loc["SUMO IDM", "n_follower"] == 0 and summary.loc["Edit_LSTM_IDM psi x1", "n_follower"] == 6
    np.testing.assert_allclose(summary["psi_factor"].to_numpy()[:3], [0.5, 1.0, 1.5])


@needs_sumo
def test_scripted_leader_and_gaps_are_what_sumo_drove(highway):
    result, _ = highway
    fcd = result.fcd
    leader = fcd[(fcd["run"] == "SUMO IDM") & (fcd["controller"] == "leader")]
    np.testing.assert_allclose(leader["speed_mps"], lead_speed(result.scenario, leader["time_s"]), atol=1e-5)
    run = fcd[fcd["run"] == "SUMO ACC"]
    pos = speed_matrix(run, "pos_m")  # single straight lane: the gap is the position difference minus a length
    gap = speed_matrix(run, "gap_m")
    np.testing.assert_allclose(gap[1:], pos[:-1] - pos[1:] - result.scenario.vtype.length, atol=1e-4)
    np.testing.assert_allclose(fcd["time_gap_s"], fcd["gap_m"] / fcd["speed_mps"], rtol=1e-12)  # all moving


@needs_sumo
def test_platoon_starts_settled_at_each_controllers_own_gap(highway):
    result, _ = highway
    fcd, s = result.fcd, result.scenario
    summary = result.summary.set_index("run")
    for run, rows in fcd.groupby("run"):
        start = rows[(rows["time_s"] == 0) & (rows["position"] > 0)]
        np.testing.assert_allclose(start["gap_m"], summary.loc[run, "start_gap_m"], atol=1e-4)
        before = rows[(rows["time_s"] <= s.warmup_s) & (rows["position"] > 0)]
        assert np.abs(before["speed_mps"] - s.cruise_speed).max() < 0.5, run  # in equilibrium, not drifting
    gaps = summary["start_gap_m"]
    assert gaps["Edit_LSTM_IDM psi x0.5"] != pytest.approx(gaps["Edit_LSTM_IDM psi x1.5"], rel=0.05)


@needs_sumo
def test_follower_vehicles_are_driven_by_the_follower(highway, checkpoint):
    result, _ = highway
    fcd = result.fcd
    run = fcd[fcd["run"] == "Edit_LSTM_IDM psi x1.5"]
    assert set(run.loc[run["position"] > 0, "controller"]) == {"Edit_LSTM_IDM"}
    speed, gap, lead = (speed_matrix(run, c)[1:] for c in ("speed_mps", "gap_m", "leader_speed_mps"))
    # replaying SUMO's record through a fresh Follower gives the speeds SUMO applied at the next step
    follower = Follower.load(checkpoint)
    follower.set_discourtesy(factor=1.5)
    follower.reset()
    predicted = np.empty_like(speed[:, 1:])
    for k in range(speed.shape[1] - 1):
        a = follower.step(gap[:, k], speed[:, k], lead[:, k])
        predicted[:, k] = np.maximum(speed[:, k] + a * result.scenario.dt, 0)
    np.testing.assert_allclose(predicted, speed[:, 1:], atol=1e-4)
    # and they drive unlike SUMO's IDM on the same scenario
    idm = speed_matrix(fcd[fcd["run"] == "SUMO IDM"], "speed_mps")[1:]
    assert np.abs(idm - speed).max() > 1.0
    # the knob reaches SUMO: different requests, different time gaps (an untrained model fixes no direction)
    gaps = result.summary.set_index("run")["mean_time_gap_s"]
    assert gaps["Edit_LSTM_IDM psi x0.5"] != pytest.approx(gaps["Edit_LSTM_IDM psi x1.5"], rel=0.05)


@needs_sumo
def test_outputs_are_written(highway):
    result, out = highway
    table = pq.read_table(out / "fcd.parquet")
    assert set(table.column_names) >= FCD_COLUMNS
    assert table.schema.metadata[b"schema"].decode() == PARQUET_SCHEMA
    assert table.num_rows == len(result.fcd) == 5 * 7 * 601  # runs x vehicles x steps (0 ... 60 s)
    summary = json.loads((out / "summary.json").read_text())
    assert [r["run"] for r in summary["runs"]] == list(result.summary["run"])
    assert summary["scenario"]["dt"] == 0.1 and summary["backend"] in ("libsumo", "traci")
    assert len(summary["runs"][0]["amplification"]) == 6
    assert len(pd.read_csv(out / "summary.csv")) == 5
    assert (out / "speeds.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "sumo" / "highway.net.xml").exists()
    assert not list((out / "sumo").glob("*.fcd.xml"))  # converted, then removed


@needs_sumo
def test_ring_is_closed_perturbed_and_mixed(checkpoint):
    result = run_sumo(
        checkpoint,
        "ring",
        psi_factors=(1.0,),
        duration_s=30.0,
        warmup_s=20.0,
        penetration=0.5,
        baselines=("IDM",),
    )
    s = result.scenario
    fcd = result.fcd
    for name, run in fcd.groupby("run"):
        gaps = speed_matrix(run, "gap_m")  # every vehicle follows the one ahead around the ring
        np.testing.assert_allclose(gaps.sum(axis=0), s.ring_length_m - s.n_vehicles * s.vtype.length, atol=1e-3)
        assert np.nanmin(gaps) > 0, name
    # the project's time gap: gap / speed while faster than MIN_SPEED_FOR_TIME_GAP, NaN otherwise (at rest at t = 0)
    moving = fcd["speed_mps"] > MIN_SPEED_FOR_TIME_GAP
    assert (~moving).any() and fcd.loc[~moving, "time_gap_s"].isna().all()
    np.testing.assert_allclose(fcd.loc[moving, "time_gap_s"], fcd.loc[moving, "gap_m"] / fcd.loc[moving, "speed_mps"])
    mixed = fcd[fcd["run"] == "Edit_LSTM_IDM psi x1"].drop_duplicates("vehicle")
    assert (mixed["controller"] == "Edit_LSTM_IDM").sum() == 11 and (mixed["controller"] == "SUMO IDM").sum() == 11
    # vehicle 0 brakes at perturb_decel from warmup_s (until it stops or the perturbation ends)
    idm = fcd[(fcd["run"] == "SUMO IDM") & (fcd["position"] == 0)].set_index("time_s")["speed_mps"]
    before = idm.loc[s.warmup_s]
    assert before > 1.0
    expected = max(before - s.perturb_decel * 0.5, 0.0)
    assert idm.loc[s.warmup_s + 0.5] == pytest.approx(expected, abs=1e-4)
    summary = result.summary.set_index("run")
    assert (summary["collisions"] == 0).all()
    assert summary["throughput_method"].eq("Edie flow over the ring").all()
    # Edie flow over the ring = density x mean speed
    recorded = fcd[(fcd["run"] == "SUMO IDM") & (fcd["time_s"] >= s.warmup_s)]
    steps = speed_matrix(recorded, "speed_mps")[:, :-1]  # trapezoid distance ~ speed at each step
    assert summary.loc["SUMO IDM", "throughput_veh_h"] == pytest.approx(
        3600 * s.n_vehicles / s.ring_length_m * steps.mean(), rel=0.02
    )


class SteadyLeaderHighway(HighwayScenario):
    """A new scenario is one subclass: the highway with a leader that slows steadily from the cruise speed."""

    def scripted_speeds(self, t: float) -> dict[str, float]:
        return {"leader": max(self.cruise_speed - 0.5 * t, 0.0)}


@needs_sumo
def test_a_new_scenario_is_one_subclass(checkpoint):
    s = SteadyLeaderHighway(n_vehicles=2, duration_s=6.0, warmup_s=1.0, settle_s=0.0)
    result = run_sumo(checkpoint, s, psi_factors=(1.0,), baselines=("IDM",))
    assert isinstance(result.scenario, SteadyLeaderHighway)
    leader = result.fcd[(result.fcd["controller"] == "leader") & (result.fcd["run"] == "SUMO IDM")]
    np.testing.assert_allclose(leader["speed_mps"], 25.0 - 0.5 * leader["time_s"], atol=1e-5)
    assert (result.summary["collisions"] == 0).all() and list(result.summary["n_vehicles"]) == [3, 3]


@needs_sumo
def test_auto_backend_falls_back_to_traci_without_libsumo(monkeypatch):
    pytest.importorskip("traci", reason="traci is not installed")
    monkeypatch.setitem(sys.modules, "libsumo", None)  # makes `import libsumo` fail
    assert load_backend("auto").name == "traci"
    with pytest.raises(MissingDependencyError, match=r"libsumo cannot be imported.*editfollower\[sumo\]"):
        load_backend("libsumo")


@needs_sumo
def test_summary_prints_one_line_per_run(highway):
    text = format_summary(highway[0].summary)
    lines = text.splitlines()
    assert len(lines) == 6 and lines[0].startswith("run") and "flow [veh/h]" in lines[0]
    assert lines[4].startswith("SUMO IDM")


@needs_sumo
def test_traci_backend_gives_libsumos_results(checkpoint):
    try:
        load_backend("traci")
        load_backend("libsumo")
    except MissingDependencyError as error:
        pytest.skip(f"needs both SUMO backends: {error}")
    kwargs = {"psi_factors": (1.0,), "duration_s": 8.0, "warmup_s": 2.0, "n_vehicles": 3, "baselines": ("IDM",)}
    a = run_sumo(checkpoint, "highway", backend="libsumo", **kwargs)
    b = run_sumo(checkpoint, "highway", backend="traci", **kwargs)
    assert (a.backend, b.backend) == ("libsumo", "traci")
    columns = ["run", "time_s", "vehicle", "speed_mps", "gap_m"]
    pd.testing.assert_frame_equal(a.fcd[columns], b.fcd[columns])
    assert math.isfinite(b.summary["mean_time_gap_s"].iloc[0])
