"""The whole comparison: a checkpoint's Follower and SUMO's IDM and ACC, each run of one scenario in turn
(:func:`run_sumo`), and SUMO's own speed (:func:`benchmark_sumo`).

Runs: one per psi factor (every driven vehicle driven by the Follower, or a fraction of them with
``penetration`` < 1, the others SUMO's IDM), then one per SUMO baseline (``carFollowModel="IDM"`` and ``"ACC"``
with SUMO's default passenger-car parameters, :class:`~editfollower.control.sim.sumo.scenario.VehicleType`), on the same
network, the same placements and the same seed. Each run is a separate SUMO simulation, started and closed in
turn.
"""

from __future__ import annotations

import contextlib
import math
import re
import tempfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from editfollower.control.follower import Follower
from editfollower.control.safety import SafetyConfig
from editfollower.control.sim.sumo.backend import Backend, load_backend
from editfollower.control.sim.sumo.drive import RunPlan, drive, plans, settle_gap, sumo_command
from editfollower.control.sim.sumo.output import (
    controller_name,
    label_fcd,
    plot_speeds,
    read_fcd,
    read_statistics,
    summarize_run,
    write_fcd,
    write_summary,
)
from editfollower.control.sim.sumo.scenario import (
    BASELINES,
    FOLLOWER,
    Scenario,
    build_network,
    make_scenario,
    write_routes,
)
from editfollower.core.errors import EditFollowerError
from editfollower.models.checkpoint import load_checkpoint

DEFAULT_FACTORS = (0.5, 1.0, 1.5)


@dataclass(frozen=True)
class SumoResult:
    """A SUMO comparison: every run of one scenario.

    Attributes:
        scenario: the scenario (its dt is the model's). backend: ``libsumo`` or ``traci``. model: the
            checkpoint's display name.
        fcd: one row per run, vehicle and step: ``run``, ``controller``, ``position``, ``psi_factor`` and
            :data:`~editfollower.control.sim.sumo.output.FCD_COLUMNS` plus ``time_gap_s``.
        summary: one row per run: ``run``, ``controller``, ``psi_factor``, ``psi`` (raw units), ``n_vehicles``
            (all in SUMO, the highway leader included), ``n_follower`` (Follower-driven), ``start_gap_m``, the
            figures of :func:`~editfollower.control.sim.sumo.output.summarize_run`, ``collisions`` (distinct pairs),
            SUMO's ``sumo_collisions``, ``emergency_stops``, ``emergency_braking``, ``filter_<constraint>_steps``,
            ``wall_s`` and ``steps_per_s`` of the simulation loop.
        collisions: one row per collision SUMO reported (run, time_s, collider, victim).
        paths: written files by name (``fcd``, ``summary_json``, ``summary_csv``, ``figure``, ``sumo_files``);
            empty when no ``out`` was given.
    """

    scenario: Scenario
    backend: str
    model: str
    fcd: pd.DataFrame
    summary: pd.DataFrame
    collisions: pd.DataFrame
    paths: dict[str, Path]


def run_sumo(
    checkpoint: str | Path,
    scenario: str | Scenario = "highway",
    psi_factors: Sequence[float] | None = None,
    out: str | Path | None = None,
    *,
    duration_s: float | None = None,
    n_vehicles: int | None = None,
    warmup_s: float | None = None,
    penetration: float | None = None,
    baselines: Sequence[str] = BASELINES,
    seed: int = 0,
    safety: bool | SafetyConfig = True,
    backend: str = "auto",
    keep_xml: bool = False,
) -> SumoResult:
    """Drive SUMO vehicles with a checkpoint's Follower, one run per psi factor, and compare with SUMO's models.

    Args:
        checkpoint: model checkpoint (.pt).
        scenario: ``highway``, ``ring`` or a :class:`~editfollower.control.sim.sumo.scenario.Scenario` (its dt is
            replaced by the model's).
        psi_factors: multiples of the training median psi, one run each; None: (0.5, 1, 1.5) for an ``Edit_``
            model, one run for a baseline (which refuses factors).
        out: output directory (``fcd.parquet``, ``summary.json``, ``summary.csv``, ``speeds.png``, ``sumo/``
            with the network, route and statistics files); None writes nothing.
        duration_s, n_vehicles, warmup_s, penetration: override the scenario's (see
            :func:`~editfollower.control.sim.sumo.scenario.make_scenario`).
        baselines: SUMO car-following models to compare with (``IDM``, ``ACC``).
        seed: SUMO's random seed (every model here is deterministic; the seed is recorded for completeness).
        safety: True (the Follower's default filter), False (off), or a
            :class:`~editfollower.control.safety.SafetyConfig`.
        backend: ``auto``, ``libsumo`` or ``traci``.
        keep_xml: keep SUMO's raw fcd XML files under ``out/sumo`` (large; default: converted, then removed).

    Raises:
        MissingDependencyError: the ``[sumo]`` extra is not installed.
        EditFollowerError: a baseline checkpoint with psi factors, an unknown scenario, a SUMO failure.
    """
    sumo = load_backend(backend)
    config = SafetyConfig() if safety is True else None if safety is False else safety
    follower = Follower.load(load_checkpoint(checkpoint), safety=config)
    if psi_factors is not None and not follower.conditioned:
        raise EditFollowerError(f"{follower.name} is a baseline without a discourtesy knob: run it without psi factors")
    if psi_factors is None and follower.conditioned:
        psi_factors = DEFAULT_FACTORS
    overrides = {"duration_s": duration_s, "n_vehicles": n_vehicles, "warmup_s": warmup_s}
    spec = _scenario_spec(scenario, follower.dt, {**overrides, "penetration": penetration})
    runs = plans(spec, follower.name, psi_factors, baselines)
    if not runs:
        raise EditFollowerError("run_sumo: nothing to run (no psi factors and no SUMO baselines)")
    with contextlib.ExitStack() as stack:
        work = Path(out) / "sumo" if out is not None else Path(stack.enter_context(tempfile.TemporaryDirectory()))
        comparison = _Comparison(sumo, spec, follower, work, seed, keep_xml)
        frames, rows, crashes = [], [], []
        for plan in runs:
            frame, row, collisions = comparison.run(plan)
            frames.append(frame)
            rows.append(row)
            crashes += [{"run": plan.name, **c} for c in collisions]
        fcd = pd.concat(frames, ignore_index=True)
        summary = pd.DataFrame(rows)
        collisions = pd.DataFrame(crashes, columns=["run", "time_s", "collider", "victim"])
        paths: dict[str, Path] = {}
        if out is not None:
            meta = {
                "checkpoint": str(checkpoint),
                "model": follower.name,
                "psi_metric": follower.metric,
                "psi_median": follower.psi_median,
                "backend": sumo.name,
                "seed": seed,
                "scenario": asdict(spec),
            }
            paths = {**_write_outputs(Path(out), fcd, summary, collisions, spec, meta), "sumo_files": work}
    return SumoResult(spec, sumo.name, follower.name, fcd, summary, collisions, paths)


def _scenario_spec(scenario: str | Scenario, dt: float, overrides: dict[str, float | None]) -> Scenario:
    """The scenario to run at the model's step ``dt`` [s]: a named one made with ``overrides``, or a given one with
    the overrides that are not None."""
    if isinstance(scenario, Scenario):
        return replace(scenario, **{k: v for k, v in overrides.items() if v is not None}, dt=dt)
    return make_scenario(scenario, **overrides, dt=dt)


def _write_outputs(
    out: Path, fcd: pd.DataFrame, summary: pd.DataFrame, collisions: pd.DataFrame, spec: Scenario, meta: dict
) -> dict[str, Path]:
    """``fcd.parquet``, the summary files and ``speeds.png`` into ``out``; returns their paths by name."""
    paths = {"fcd": write_fcd(fcd, out / "fcd.parquet", meta)}
    paths.update(write_summary(summary, collisions, out, meta))
    paths["figure"] = plot_speeds(fcd, summary, spec, out / "speeds.png")
    return paths


class _Comparison:
    """The runs of one :func:`run_sumo` call: one network (and one for settling) in ``work``, the settled start
    gaps found so far, and one run after the other with its fcd and summary row."""

    def __init__(
        self, sumo: Backend, spec: Scenario, follower: Follower, work: Path, seed: int, keep_xml: bool
    ) -> None:
        self.sumo = sumo
        self.spec = spec
        self.follower = follower
        self.work = work
        self.seed = seed
        self.keep_xml = keep_xml
        self.net = build_network(spec, work, sumo)
        settling = spec.settling()
        self.settle_net = build_network(settling, work / "settle", sumo) if settling is not None else None
        self.settled: dict[tuple[str, float | None], float] = {}  # (kind, psi factor) -> gap [m]

    def start_gaps(self, plan: RunPlan) -> list[float] | None:
        """(n_vehicles,) settled starting gap [m] of each driven vehicle under ``plan`` (None: no settling);
        one settling run per controller kind and psi factor, reused across runs."""
        if self.settle_net is None:
            return None
        spec = self.spec
        kinds = [plan.kinds[v.vehicle_id] for v in spec.vehicles() if v.vehicle_id not in spec.scripted_ids]
        # None, not NaN, for "no factor": NaN keys would never compare equal
        factor = plan.psi_factor if math.isfinite(plan.psi_factor) else None
        keys = [(kind, factor if kind == FOLLOWER else None) for kind in kinds]
        for key in keys:
            if key not in self.settled:
                work = self.work / "settle"
                self.settled[key] = settle_gap(self.sumo, spec, key[0], self.settle_net, work, self.seed, self.follower)
        return [self.settled[key] for key in keys]

    def run(self, plan: RunPlan) -> tuple[pd.DataFrame, dict[str, Any], list[dict[str, Any]]]:
        """One run of ``plan``: its labelled fcd frame, its summary row and the collisions SUMO reported."""
        spec, follower, work = self.spec, self.follower, self.work
        slug = re.sub(r"[^a-z0-9.]+", "_", plan.name.lower()).strip("_")
        uses_follower = FOLLOWER in plan.kinds.values()
        if uses_follower and math.isfinite(plan.psi_factor):
            follower.set_discourtesy(factor=plan.psi_factor)
        start_gaps = self.start_gaps(plan)
        routes = write_routes(spec, plan.kinds, work / f"{slug}.rou.xml", start_gaps)
        fcd_xml, stats = work / f"{slug}.fcd.xml", work / f"{slug}.statistics.xml"
        command = sumo_command(self.sumo, self.net, routes, spec.dt, self.seed, fcd_xml, stats)
        result = drive(self.sumo, spec, plan, command, follower if uses_follower else None)
        frame = label_fcd(read_fcd(fcd_xml, spec.dt), spec, plan, follower.name)
        if not self.keep_xml:
            fcd_xml.unlink(missing_ok=True)
        row: dict[str, Any] = {"run": plan.name, "controller": controller_name(plan, follower.name)}
        row["psi_factor"] = plan.psi_factor
        row["psi"] = plan.psi_factor * follower.psi_median if follower.conditioned else math.nan
        row["n_vehicles"] = len(plan.kinds)
        row["n_follower"] = sum(kind == FOLLOWER for kind in plan.kinds.values())
        row["start_gap_m"] = float(np.mean(start_gaps)) if start_gaps is not None else spec.start_gap_m
        row.update(summarize_run(frame, spec))
        row["collisions"] = len({(c["collider"], c["victim"]) for c in result.collisions})
        row.update(read_statistics(stats))
        if uses_follower:
            for name, count in follower.interventions.items():
                row[f"filter_{name}_steps"] = int(np.sum(count))
        row["wall_s"] = result.wall_s
        row["steps_per_s"] = result.steps / result.wall_s if result.wall_s > 0 else math.nan
        return frame, row, result.collisions


def benchmark_sumo(
    n_vehicles: int = 1000,
    duration_s: float = 60.0,
    *,
    checkpoint: str | Path | None = None,
    spacing_m: float = 30.0,
    backend: str = "auto",
) -> dict[str, Any]:
    """Steps per second of SUMO on a ring of ``n_vehicles`` spaced ``spacing_m`` [m] apart, no outputs written.

    Without ``checkpoint``, every vehicle is SUMO's IDM (SUMO's own speed); with one, a Follower drives every
    vehicle (SUMO, the per-vehicle TraCI calls and the model together). Timed from the first to the last step
    (start-up and network building excluded).

    Returns:
        ``backend``, ``controller``, ``n_vehicles``, ``steps``, ``wall_s``, ``steps_per_s``, ``vehicle_steps_per_s``.
    """
    sumo = load_backend(backend)
    follower = None
    if checkpoint is not None:
        follower = Follower.load(checkpoint)
    dt = follower.dt if follower is not None else 0.1
    scenario = make_scenario(
        "ring",
        n_vehicles=n_vehicles,
        ring_length_m=n_vehicles * spacing_m,
        duration_s=duration_s,
        warmup_s=duration_s * 2 / 3,
        initial_speed=10.0,
        dt=dt,
    )
    plan = plans(scenario, follower.name if follower else "", None if follower else [], [] if follower else ["IDM"])[0]
    with tempfile.TemporaryDirectory() as work:
        net = build_network(scenario, work, sumo)
        routes = write_routes(scenario, plan.kinds, Path(work) / "bench.rou.xml")
        command = sumo_command(sumo, net, routes, dt, 0, None, None)
        result = drive(sumo, scenario, plan, command, follower)
    return {
        "backend": sumo.name,
        "controller": plan.name if follower else "SUMO IDM",
        "n_vehicles": n_vehicles,
        "steps": result.steps,
        "wall_s": result.wall_s,
        "steps_per_s": result.steps / result.wall_s,
        "vehicle_steps_per_s": result.steps * n_vehicles / result.wall_s,
    }
