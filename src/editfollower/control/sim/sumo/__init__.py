"""SUMO in the loop: a checkpoint's :class:`~editfollower.control.follower.Follower` drives vehicles inside SUMO, beside
SUMO's own IDM and ACC car-following models on the same scenario.

Requires the ``[sumo]`` extra (``eclipse-sumo``, ``libsumo``, ``sumolib``), imported only when a simulation is
asked for; without it :class:`~editfollower.core.errors.MissingDependencyError` names ``pip install
editfollower[sumo]``. Headless only (the ``sumo`` binary's engine, never ``sumo-gui``).

- :mod:`~editfollower.control.sim.sumo.scenario`: the scenarios as data (``highway``, ``ring``: one frozen dataclass
  per kind with its road, vehicles, script and figures) and SUMO's network and route files;
- :mod:`~editfollower.control.sim.sumo.drive`: the TraCI/libsumo loop in which the Follower drives its vehicles;
- :mod:`~editfollower.control.sim.sumo.output`: reading SUMO's outputs, each run's figures, the files and the figure;
- :mod:`~editfollower.control.sim.sumo.compare`: the whole comparison (:func:`run_sumo`) and SUMO's speed;
- :mod:`~editfollower.control.sim.sumo.backend`: finding SUMO (libsumo in-process, or traci over a socket);
- :mod:`~editfollower.control.sim.sumo.figures`: the traffic figures any scenario uses.
"""

from editfollower.control.sim.sumo.backend import Backend, load_backend, sumo_available
from editfollower.control.sim.sumo.compare import SumoResult, benchmark_sumo, run_sumo
from editfollower.control.sim.sumo.drive import RunPlan
from editfollower.control.sim.sumo.figures import detector_flow, speed_matrix
from editfollower.control.sim.sumo.output import PARQUET_SCHEMA, format_summary, read_fcd, summarize_run
from editfollower.control.sim.sumo.scenario import (
    BASELINES,
    SCENARIOS,
    HighwayScenario,
    RingScenario,
    Scenario,
    VehicleType,
    build_network,
    lead_speed,
    make_scenario,
)

__all__ = [
    "BASELINES",
    "PARQUET_SCHEMA",
    "SCENARIOS",
    "Backend",
    "HighwayScenario",
    "RingScenario",
    "RunPlan",
    "Scenario",
    "SumoResult",
    "VehicleType",
    "benchmark_sumo",
    "build_network",
    "detector_flow",
    "format_summary",
    "lead_speed",
    "load_backend",
    "make_scenario",
    "read_fcd",
    "run_sumo",
    "speed_matrix",
    "summarize_run",
    "sumo_available",
]
