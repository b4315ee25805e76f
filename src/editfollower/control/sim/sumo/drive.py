"""The driving loop: one SUMO simulation of a scenario, stepped through TraCI (or libsumo), in which a
:class:`~editfollower.control.follower.Follower` drives some vehicles, the scenario's script drives its scripted
vehicles
and perturbation, and SUMO's own car-following models drive the rest.

How a Follower drives a SUMO vehicle: at every step (SUMO's step length = the model's ``dt``, 0.1 s) it reads
the vehicle's speed and ``vehicle.getLeader(id, 250 m)`` (SUMO's distance excludes the ego's ``minGap``; it is
added back for the bumper-to-bumper gap the model was trained on), the Follower returns an acceleration command,
:func:`editfollower.core.physics.advance` bounds it and gives the next speed ``max(v + a dt, 0)``, and
``vehicle.setSpeed(id, v_next)`` with ``setSpeedMode(id, 0)`` makes SUMO apply it as commanded with none of its
own safety checks (the Follower's safety filter is the only one). SUMO then moves the vehicles with its
ballistic update (``--step-method.ballistic``), the trapezoid the project's physics and training use. With no
leader within 250 m the Follower sees a 250 m gap to a leader at its own speed. A gap that SUMO reports below 0
(overlap after a collision) is observed as 0.

Each run is recorded by SUMO itself (see :func:`sumo_command`): floating-car data (speed, acceleration, odometer
and the leader's id, speed and gap), collisions (``simulation.getCollisions()`` each step, with
``--collision.action warn`` so that a collision never changes the run, and ``--collision.mingap-factor 0``: only
a physical overlap counts) and SUMO's safety statistics (collisions, emergency stops, emergency braking).
Teleports are off (``--time-to-teleport -1``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from editfollower.control.follower import Follower
from editfollower.control.sim.sumo.backend import Backend
from editfollower.control.sim.sumo.scenario import (
    BASELINES,
    FOLLOWER,
    LEADER,
    MAX_START_GAP_M,
    MIN_START_GAP_M,
    Scenario,
    write_routes,
)
from editfollower.core.errors import EditFollowerError
from editfollower.core.physics import advance

LEADER_LOOKAHEAD = 250.0  # [m] how far ahead a Follower vehicle looks for its leader
FCD_ATTRIBUTES = "x,y,speed,pos,lane,acceleration,odometer,leaderID,leaderSpeed,leaderGap"


@dataclass(frozen=True)
class RunPlan:
    """One SUMO simulation of a scenario: ``name`` (the run's label), ``kind`` per vehicle id (``leader``,
    ``follower``, ``IDM`` or ``ACC``), the psi factor of its Follower vehicles (NaN: none)."""

    name: str
    kinds: dict[str, str]
    psi_factor: float = math.nan


@dataclass
class RunOutput:
    """What a run left: the fcd XML and SUMO's statistics XML (None: not asked for), the collisions SUMO
    reported (``time_s``, ``collider``, ``victim``), the loop's wall time [s] and steps, and each vehicle's gap
    to its leader at the end [m] (vehicles with a leader within 2 x MAX_START_GAP_M)."""

    fcd: Path | None
    statistics: Path | None
    collisions: list[dict[str, Any]]
    wall_s: float
    steps: int
    final_gaps: dict[str, float]


def plans(
    scenario: Scenario, follower_name: str, factors: Sequence[float] | None, baselines: Sequence[str]
) -> list[RunPlan]:
    """The runs: one per psi factor (None: one at the follower's default), then one per SUMO baseline.

    In a Follower run the Follower drives the scenario's :meth:`~Scenario.controlled_positions`, SUMO's IDM the
    other driven vehicles; in a baseline run the baseline drives them all. Scripted vehicles stay scripted.
    """
    order = scenario.vehicles()
    controlled = set(scenario.controlled_positions())

    def kinds(kind: str) -> dict[str, str]:
        out = {}
        for v in order:
            if v.vehicle_id in scenario.scripted_ids:
                out[v.vehicle_id] = LEADER
            elif kind == FOLLOWER:
                out[v.vehicle_id] = FOLLOWER if v.position in controlled else "IDM"
            else:
                out[v.vehicle_id] = kind
        return out

    runs = []
    for factor in [None] if factors is None else factors:
        name = follower_name if factor is None else f"{follower_name} psi x{factor:g}"
        runs.append(RunPlan(name, kinds(FOLLOWER), math.nan if factor is None else float(factor)))
    for baseline in baselines:
        if baseline not in BASELINES:
            raise EditFollowerError(f"unknown SUMO baseline {baseline!r}; use {', '.join(BASELINES)}")
        runs.append(RunPlan(f"SUMO {baseline}", kinds(baseline)))
    return runs


def sumo_command(
    backend: Backend, net: Path, routes: Path, dt: float, seed: int, fcd: Path | None, statistics: Path | None
) -> list[str]:
    """The SUMO command line of a run (see the module docstring for each option's reason); ``dt`` [s]."""
    command = [str(backend.sumo_binary), "--net-file", str(net), "--route-files", str(routes)]
    command += ["--step-length", f"{dt:.6g}", "--step-method.ballistic", "true", "--seed", str(seed)]
    command += ["--collision.action", "warn", "--collision.mingap-factor", "0", "--time-to-teleport", "-1"]
    command += ["--no-step-log", "true", "--duration-log.disable", "true", "--no-warnings", "true"]
    if fcd is not None:
        command += ["--fcd-output", str(fcd), "--fcd-output.attributes", FCD_ATTRIBUTES]
        command += ["--fcd-output.max-leader-distance", f"{LEADER_LOOKAHEAD:g}", "--precision", "6"]
    if statistics is not None:
        command += ["--statistic-output", str(statistics)]
    return command


def drive(
    backend: Backend,
    scenario: Scenario,
    plan: RunPlan,
    command: list[str],
    follower: Follower | None = None,
) -> RunOutput:
    """Run one SUMO simulation of ``plan``: the Follower (reset here; its psi already set) drives the
    ``follower`` vehicles, the scenario's script its scripted vehicles and braking, SUMO the rest.

    Returns the run's outputs; SUMO is always closed, even when the run fails.

    Raises:
        EditFollowerError: SUMO did not start or did not insert every vehicle, or Follower vehicles without a
            follower.
    """
    traci = backend.module
    dt = scenario.dt
    ids = [v.vehicle_id for v in scenario.vehicles()]
    controlled = [v for v in ids if plan.kinds[v] == FOLLOWER]
    if controlled and follower is None:
        raise EditFollowerError(f"run {plan.name}: Follower vehicles but no follower given")
    braking = scenario.braking()
    perturbed = ids[braking.position] if braking is not None else None
    perturb_index = controlled.index(perturbed) if perturbed in controlled else None
    collisions: list[dict[str, Any]] = []
    try:
        traci.start(command)
    except Exception as error:  # libsumo and traci raise their own exception types
        raise EditFollowerError(f"SUMO did not start for run {plan.name}: {error}") from error
    started = time.perf_counter()
    try:
        traci.simulationStep()  # inserts every vehicle at its place: the state at t = 0
        present = set(traci.vehicle.getIDList())
        if missing := [v for v in ids if v not in present]:
            raise EditFollowerError(f"run {plan.name}: SUMO did not insert {len(missing)} vehicles ({missing[:3]})")
        for vehicle_id in controlled + list(scenario.scripted_ids):
            traci.vehicle.setSpeedMode(vehicle_id, 0)  # the speed is applied as set, without SUMO's checks
        if follower is not None:
            follower.reset()
        n = len(controlled)
        gap, v_follower, v_leader = np.empty(n), np.empty(n), np.empty(n)
        for k in range(scenario.n_steps):
            t = k * dt
            for vehicle_id, speed in scenario.scripted_speeds(t + dt).items():
                traci.vehicle.setSpeed(vehicle_id, speed)
            perturbing = braking is not None and braking.start_s <= t < braking.end_s - 1e-9
            if n:
                _observe(traci, controlled, scenario.vtype.min_gap, gap, v_follower, v_leader)
                command_now = np.asarray(follower.step(gap, v_follower, v_leader), dtype=np.float64).reshape(n)
                if perturbing and perturb_index is not None:
                    command_now[perturb_index] = -braking.decel
                v_next = _next_speed(gap, v_follower, v_leader, command_now, dt)
                for j, vehicle_id in enumerate(controlled):
                    traci.vehicle.setSpeed(vehicle_id, float(v_next[j]))
            if braking is not None and perturb_index is None:
                if perturbing:  # SUMO's own model stays in charge of safety (default speed mode)
                    speed = traci.vehicle.getSpeed(perturbed)
                    traci.vehicle.setSpeed(perturbed, max(speed - braking.decel * dt, 0.0))
                elif abs(t - braking.end_s) < dt / 2:
                    traci.vehicle.setSpeed(perturbed, -1)  # back to SUMO's car-following model
            traci.simulationStep()
            for c in traci.simulation.getCollisions():
                collisions.append({"time_s": round((k + 1) * dt, 6), "collider": c.collider, "victim": c.victim})
        final_gaps = _final_gaps(traci, ids, scenario.vtype.min_gap)
    finally:
        wall = time.perf_counter() - started
        traci.close()
    fcd_path = _option(command, "--fcd-output")
    stat_path = _option(command, "--statistic-output")
    return RunOutput(fcd_path, stat_path, collisions, wall, scenario.n_steps, final_gaps)


def _observe(
    traci: Any, controlled: list[str], min_gap: float, gap: np.ndarray, v_follower: np.ndarray, v_leader: np.ndarray
) -> None:
    """Fill (N,) ``gap`` [m], ``v_follower`` and ``v_leader`` [m/s] of the Follower vehicles from SUMO, in place.

    SUMO's leader distance excludes the ego's ``min_gap`` [m]; it is added back for the bumper-to-bumper gap.
    """
    for j, vehicle_id in enumerate(controlled):
        v_follower[j] = traci.vehicle.getSpeed(vehicle_id)
        ahead, distance = traci.vehicle.getLeader(vehicle_id, LEADER_LOOKAHEAD) or ("", -1.0)
        if ahead:
            gap[j] = max(distance + min_gap, 0.0)
            v_leader[j] = traci.vehicle.getSpeed(ahead)
        else:
            gap[j], v_leader[j] = LEADER_LOOKAHEAD, v_follower[j]


def _next_speed(
    gap: np.ndarray, v_follower: np.ndarray, v_leader: np.ndarray, command: np.ndarray, dt: float
) -> np.ndarray:
    """(N,) speed [m/s] to set for the next step: the project's closed-loop step on the (N,) command [m/s^2].

    The leader's next speed is SUMO's to decide, so the step gets the current one and its gap is not used: SUMO
    moves the vehicles.
    """
    v_leader_t = torch.from_numpy(v_leader)
    _, v_next, _ = advance(
        torch.from_numpy(gap), torch.from_numpy(v_follower), v_leader_t, v_leader_t, torch.from_numpy(command), dt
    )
    return v_next.numpy()


def _final_gaps(traci: Any, ids: list[str], min_gap: float) -> dict[str, float]:
    """Each vehicle's bumper-to-bumper gap [m] to its leader, for those with one within 2 x MAX_START_GAP_M."""
    final_gaps = {}
    for vehicle_id in ids:
        ahead, distance = traci.vehicle.getLeader(vehicle_id, MAX_START_GAP_M * 2) or ("", -1.0)
        if ahead:
            final_gaps[vehicle_id] = distance + min_gap
    return final_gaps


def settle_gap(
    backend: Backend, scenario: Scenario, kind: str, net: Path, work: Path, seed: int, follower: Follower | None
) -> float:
    """Gap [m] one vehicle of controller ``kind`` settles at in the scenario's :meth:`~Scenario.settling` run.

    ``net``: the settling scenario's network. Falls back to ``start_gap_m`` if the vehicle collides or has no
    leader at the end. The result is clipped to [MIN_START_GAP_M, MAX_START_GAP_M].
    """
    pre = scenario.settling()
    if pre is None:
        raise EditFollowerError(f"{scenario.name}: this scenario has no settling run")
    order = pre.vehicles()
    kinds = {v.vehicle_id: LEADER if v.vehicle_id in pre.scripted_ids else kind for v in order}
    plan = RunPlan(f"settle {kind}", kinds)
    routes = write_routes(pre, plan.kinds, work / f"settle_{kind.lower()}.rou.xml")
    command = sumo_command(backend, net, routes, pre.dt, seed, None, None)
    result = drive(backend, pre, plan, command, follower if kind == FOLLOWER else None)
    gap = result.final_gaps.get(order[-1].vehicle_id, math.nan)
    if result.collisions or not math.isfinite(gap):
        return scenario.start_gap_m
    return float(min(max(gap, MIN_START_GAP_M), MAX_START_GAP_M))


def _option(command: list[str], name: str) -> Path | None:
    """The path after option ``name`` in a SUMO command line, or None."""
    return Path(command[command.index(name) + 1]) if name in command else None
