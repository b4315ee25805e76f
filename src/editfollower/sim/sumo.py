"""SUMO in the loop: a checkpoint's :class:`~editfollower.follower.Follower` drives vehicles inside SUMO, beside
SUMO's own IDM and ACC car-following models on the same scenario.

Requires the ``[sumo]`` extra (``eclipse-sumo``, ``libsumo``, ``sumolib``), imported only when a simulation is
asked for; without it :class:`~editfollower.errors.MissingDependencyError` names ``pip install
editfollower[sumo]``. Headless only (the ``sumo`` binary's engine, never ``sumo-gui``).

Scenarios (:func:`make_scenario`; every number a field of :class:`Scenario`):

- ``highway``: one straight single-lane road, as long as the run needs (several km). A scripted leader cruises
  at 25 m/s, at ``warmup_s`` brakes at 1.5 m/s^2 to 15 m/s, holds 5 s and accelerates at 1 m/s^2 back to 25 m/s;
  behind it a platoon of ``n_vehicles`` enters the road at t = 0 at 25 m/s. Each vehicle starts at the gap its
  controller settles at behind a cruising leader (a 90 s settling run in SUMO per controller and psi, from
  ``2 m + 1.5 s x 25 m/s``), so the perturbation meets a platoon in equilibrium: a 4 s time gap started at 1.6
  s would otherwise still be drifting back, and that drift would read as string instability. String
  stability is the amplification of the speed oscillation along the platoon.
- ``ring``: a single-lane ring road after Sugiyama et al. (2008), 22 vehicles on 230 m, starting at rest,
  equally spaced. At ``warmup_s`` vehicle 0 brakes at 2 m/s^2 for 2 s (the perturbation that may or may not
  grow into a stop-and-go wave), then returns to its controller. With SUMO's default 5 m cars, s0 = 2.5 m and
  T = 1 s, the IDM settles near 3 m/s at this density (Sugiyama's drivers reached about 8 m/s); the ring's
  arcs are at most 300 m long (SUMO's step cost grows faster than linearly with the vehicles on one lane).

Runs: one per psi factor (every vehicle but the highway leader driven by the Follower, or a fraction of them
with ``penetration`` < 1, the others SUMO's IDM), then one per SUMO baseline (``carFollowModel="IDM"`` and
``"ACC"`` with SUMO's default passenger-car parameters, :class:`VehicleType`), on the same network, the same
placements and the same seed. Each run is a separate SUMO simulation, started and closed in turn.

How a Follower drives a SUMO vehicle: at every step (SUMO's step length = the model's ``dt``, 0.1 s) it reads
the vehicle's speed and ``vehicle.getLeader(id, 250 m)`` (SUMO's distance excludes the ego's ``minGap``; it is
added back for the bumper-to-bumper gap the model was trained on), the Follower returns an acceleration ``a``,
and ``vehicle.setSpeed(id, max(v + a dt, 0))`` with ``setSpeedMode(id, 0)``, so SUMO applies the speed as
commanded with none of its own safety checks (the Follower's safety filter is the only one). With no leader
within 250 m the Follower sees a 250 m gap to a leader at its own speed. A gap that SUMO reports below 0
(overlap after a collision) is observed as 0. SUMO moves vehicles with its ballistic update
(``--step-method.ballistic``), the trapezoid the project's physics and training use.

Recorded: SUMO's floating-car data (``--fcd-output`` with speed, acceleration, odometer and the leader's id,
speed and gap), collisions (``simulation.getCollisions()`` each step, with ``--collision.action warn`` so that a
collision never changes the run, and ``--collision.mingap-factor 0``: only a physical overlap counts) and
SUMO's safety statistics (``--statistic-output``: collisions, emergency stops, emergency braking). Teleports are
off (``--time-to-teleport -1``).

Figures in the summary (:func:`summarize_run`), over t >= ``warmup_s``:

- time gap gap / v (v >= 0.1 m/s) of every following vehicle: mean and 5th percentile;
- throughput [veh/h]: highway, at a virtual detector where the leader starts braking (3600 x (n - 1) / (time
  from the first to the last of the n vehicles that cross it), leader included); ring, Edie's flow over the
  whole ring, distance travelled / (ring length x time);
- string stability: the amplification of each vehicle's speed std over the vehicle ahead's (the leader first on
  the highway, the perturbed vehicle 0 first on the ring), and its maximum; below 1 the perturbation is damped.
  On the ring the wave comes round again, so these ratios tend to 1 either way; there the telling figure is
  ``speed_std_end_mps``, the vehicles' mean speed std over the last quarter of the run: near 0 once the
  perturbation has died out, large while a stop-and-go wave persists;
- safety: collisions (pairs), SUMO's emergency braking and stops, the largest deceleration, the vehicle-steps
  braking harder than the vType's comfortable deceleration (4.5 m/s^2), the smallest gap, and the Follower's
  safety-filter interventions (steps per constraint, summed over vehicles).

Backend: ``libsumo`` (SUMO as a library inside this process; one simulation at a time, so runs are sequential,
each closed before the next starts), or ``traci`` (the ``sumo`` binary of ``eclipse-sumo`` as a subprocess over
a socket, slower) when libsumo cannot be imported; ``backend="auto"`` picks the first that works. libsumo
prints a warning at import when pyarrow's version differs from the libarrow it was built with; it concerns
SUMO's own Parquet output, which this module does not use (fcd is written as XML and converted here), so the
warning is silenced.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import subprocess
import tempfile
import time
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pandas as pd

from editfollower.checkpoint import load_checkpoint
from editfollower.errors import DataError, EditFollowerError, MissingDependencyError
from editfollower.files import atomic_write
from editfollower.follower import Follower, SafetyConfig

SCENARIOS = ("highway", "ring")
BASELINES = ("IDM", "ACC")  # SUMO car-following models compared with the Follower
DEFAULT_FACTORS = (0.5, 1.0, 1.5)
LEADER_LOOKAHEAD = 250.0  # [m] how far ahead a Follower vehicle looks for its leader
MIN_SPEED_FOR_TIME_GAP = 0.1  # [m/s] below this the time gap is undefined
STOPPED_SPEED = 0.5  # [m/s] a ring vehicle slower than this counts as stopped
MAX_START_GAP_M = 200.0  # [m] largest starting gap of the highway platoon (8 s at 25 m/s); sizes the road
ROUTE_SPEED_CAP = 50.0  # [m/s] a speed no vehicle exceeds, to size the ring's route repeats and the road
RING_EDGE_M = 300.0  # [m] longest arc of a ring: SUMO's step cost grows faster than linearly with vehicles per lane
RING_SHAPE_POINTS = 64  # points of the ring's drawn shape (all arcs together, at least 2 per arc)
FCD_ATTRIBUTES = "x,y,speed,pos,lane,acceleration,odometer,leaderID,leaderSpeed,leaderGap"
PARQUET_SCHEMA = "editfollower.sumo_fcd"
PARQUET_VERSION = 1
INSTALL_HINT = "pip install editfollower[sumo]"
LEADER = "leader"  # controller name of the highway's scripted leader
FOLLOWER = "follower"  # controller kind of a Follower-driven vehicle in a run plan


@dataclass(frozen=True)
class VehicleType:
    """SUMO vType numbers shared by every vehicle (SUMO's passenger-car defaults, written out).

    Attributes:
        length: [m]. min_gap: standstill gap, IDM's s0 [m]. accel: max acceleration [m/s^2]. decel: comfortable
        deceleration [m/s^2]. emergency_decel: [m/s^2]. tau: desired time headway (IDM's T, ACC's gap) [s].
        delta: IDM acceleration exponent. max_speed: [m/s].
    """

    length: float = 5.0
    min_gap: float = 2.5
    accel: float = 2.6
    decel: float = 4.5
    emergency_decel: float = 9.0
    tau: float = 1.0
    delta: float = 4.0
    max_speed: float = 55.55

    def xml(self, type_id: str, model: str) -> str:
        """The ``<vType>`` element with car-following model ``model`` (deterministic: sigma and speedDev 0)."""
        return (
            f'<vType id="{type_id}" carFollowModel="{model}" length="{self.length}" minGap="{self.min_gap}" '
            f'accel="{self.accel}" decel="{self.decel}" emergencyDecel="{self.emergency_decel}" tau="{self.tau}" '
            f'maxSpeed="{self.max_speed}" sigma="0" speedDev="0"'
            + (f' delta="{self.delta}"' if model == "IDM" else "")
            + "/>"
        )


@dataclass(frozen=True)
class Scenario:
    """A SUMO scenario; :func:`make_scenario` fills the defaults of each name.

    Attributes:
        name: ``highway`` or ``ring``.
        n_vehicles: highway, the platoon behind the leader; ring, every vehicle on the ring.
        duration_s: simulated time [s]. warmup_s: the perturbation starts here; figures use t >= warmup_s [s].
        dt: SUMO's step length [s] (the model's dt). speed_limit: the lane's speed, SUMO's IDM/ACC desired
            speed [m/s] (a Follower does not see it).
        cruise_speed, low_speed: highway leader's speeds [m/s]. brake, accel: its deceleration and acceleration
            between them [m/s^2]. hold_s: time at ``low_speed`` [s]. initial_gap_m: the platoon's starting gap
            [m] (None: 2 m + 1.5 s x cruise_speed), or with ``settle_s`` the gap the settling run starts from.
        settle_s: before each highway run, one vehicle of each controller the run uses follows the leader at the
            cruise speed for this long [s] (in SUMO, the same vType and step); the platoon then starts at the gap
            that vehicle settled at, each vehicle at its own controller's, so that the perturbation meets a
            platoon in equilibrium (0: every vehicle starts at ``initial_gap_m``).
        ring_length_m: circumference [m]. initial_speed: the ring's starting speed [m/s].
        perturb_decel, perturb_s: vehicle 0's braking on the ring [m/s^2] and its length [s].
        penetration: fraction of the non-leader vehicles the Follower drives in a Follower run (evenly spread;
            the others are SUMO's IDM).
        vtype: the SUMO vehicle type numbers.
    """

    name: str
    n_vehicles: int
    duration_s: float
    warmup_s: float
    dt: float = 0.1
    speed_limit: float = 33.33
    cruise_speed: float = 25.0
    low_speed: float = 15.0
    brake: float = 1.5
    accel: float = 1.0
    hold_s: float = 5.0
    initial_gap_m: float | None = None
    settle_s: float = 90.0
    ring_length_m: float = 230.0
    initial_speed: float = 0.0
    perturb_decel: float = 2.0
    perturb_s: float = 2.0
    penetration: float = 1.0
    vtype: VehicleType = field(default_factory=VehicleType)

    def __post_init__(self) -> None:
        if self.name not in SCENARIOS:
            raise EditFollowerError(f"unknown SUMO scenario {self.name!r}; use one of {', '.join(SCENARIOS)}")
        if self.n_vehicles < (2 if self.name == "ring" else 1):
            raise EditFollowerError(f"{self.name}: n_vehicles must be at least {2 if self.name == 'ring' else 1}")
        for name in ("duration_s", "dt", "speed_limit", "cruise_speed", "brake", "accel", "ring_length_m"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise EditFollowerError(f"{self.name}: {name} must be a positive number, got {value}")
        if not 0 <= self.warmup_s < self.duration_s:
            raise EditFollowerError(f"{self.name}: warmup_s must be in [0, duration_s), got {self.warmup_s}")
        if not 0 <= self.low_speed <= self.cruise_speed:
            raise EditFollowerError(f"{self.name}: low_speed must be in [0, cruise_speed], got {self.low_speed}")
        if not (self.settle_s >= 0 and math.isfinite(self.settle_s)):
            raise EditFollowerError(f"{self.name}: settle_s must be >= 0 seconds, got {self.settle_s}")
        if not 0 < self.start_gap_m <= MAX_START_GAP_M:
            raise EditFollowerError(f"{self.name}: initial_gap_m must be in (0, {MAX_START_GAP_M:g}] m")
        if not 0 < self.penetration <= 1:
            raise EditFollowerError(f"{self.name}: penetration must be in (0, 1], got {self.penetration}")
        if self.name == "ring" and self.spacing_m <= self.vtype.length:
            raise EditFollowerError(
                f"ring: {self.n_vehicles} vehicles of {self.vtype.length} m do not fit on {self.ring_length_m} m"
            )

    @property
    def n_steps(self) -> int:
        """Control steps (the recording holds n_steps + 1 rows per vehicle, t = 0 ... duration_s)."""
        return round(self.duration_s / self.dt)

    @property
    def start_gap_m(self) -> float:
        """Highway platoon's starting gap [m]."""
        return 2.0 + 1.5 * self.cruise_speed if self.initial_gap_m is None else self.initial_gap_m

    @property
    def spacing_m(self) -> float:
        """Front-to-front spacing at the start [m] (highway: without settling)."""
        if self.name == "ring":
            return self.ring_length_m / self.n_vehicles
        return self.start_gap_m + self.vtype.length

    @property
    def road_length_m(self) -> float:
        """Highway road length [m]: the platoon, the run at the cruise speed, and a margin."""
        return self.leader_start_m + self.cruise_speed * self.duration_s * 1.2 + 500.0

    @property
    def leader_start_m(self) -> float:
        """Highway leader's starting position on the road [m]: room for the platoon at the largest start gap, so
        that every run, whatever its gaps, uses the same road and the same detector."""
        return self.n_vehicles * (MAX_START_GAP_M + self.vtype.length) + 50.0


def make_scenario(name: str, **overrides: Any) -> Scenario:
    """The named scenario with its defaults, any :class:`Scenario` field overridden (None values are ignored).

    Defaults: highway 10 followers, 120 s, perturbation at 30 s; ring 22 vehicles on 230 m, 300 s, perturbation
    at 60 s, speed limit 15 m/s.
    """
    defaults: dict[str, Any] = {
        "highway": {"n_vehicles": 10, "duration_s": 120.0, "warmup_s": 30.0},
        "ring": {"n_vehicles": 22, "duration_s": 300.0, "warmup_s": 60.0, "speed_limit": 15.0},
    }.get(name)
    if defaults is None:
        raise EditFollowerError(f"unknown SUMO scenario {name!r}; use one of {', '.join(SCENARIOS)}")
    defaults.update({k: v for k, v in overrides.items() if v is not None})
    return Scenario(name=name, **defaults)


def lead_speed(scenario: Scenario, t: np.ndarray | float) -> np.ndarray:
    """Highway leader's speed [m/s] at times ``t`` [s] (any shape): cruise, brake, hold, accelerate, cruise."""
    t = np.asarray(t, dtype=np.float64)
    s = scenario
    down = (s.cruise_speed - s.low_speed) / s.brake
    t1, t2 = s.warmup_s + down, s.warmup_s + down + s.hold_s
    braking = s.cruise_speed - s.brake * (t - s.warmup_s)
    rising = s.low_speed + s.accel * (t - t2)
    v = np.where(t < s.warmup_s, s.cruise_speed, np.where(t < t1, braking, np.where(t < t2, s.low_speed, rising)))
    return np.minimum(v, s.cruise_speed)


# -- the SUMO installation -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Backend:
    """A usable SUMO: ``name`` (libsumo or traci), the TraCI-compatible ``module``, the binaries' paths."""

    name: str
    module: ModuleType
    sumo_binary: Path
    netconvert: Path


def load_backend(name: str = "auto") -> Backend:
    """Import SUMO: ``libsumo`` (in-process), ``traci`` (the ``sumo`` binary as a subprocess) or ``auto``.

    Sets ``SUMO_HOME`` (if unset) to the installation found, where SUMO looks for its type maps and schemas.

    Raises:
        MissingDependencyError: SUMO (or the asked-for backend) is not installed, naming the extra to install.
        EditFollowerError: an unknown backend name.
    """
    if name not in ("auto", "libsumo", "traci"):
        raise EditFollowerError(f"unknown SUMO backend {name!r}; use auto, libsumo or traci")
    home = _sumo_home()
    if home is None:
        raise MissingDependencyError(f"SUMO is not installed (eclipse-sumo): {INSTALL_HINT}")
    binaries = home / "bin"
    netconvert, sumo_binary = binaries / "netconvert", binaries / "sumo"
    for binary in (netconvert, sumo_binary):
        if not binary.exists():
            raise MissingDependencyError(f"SUMO's {binary.name} is missing at {binary}: {INSTALL_HINT}")
    os.environ.setdefault("SUMO_HOME", str(home))  # SUMO finds its type maps and XML schemas there
    errors = []
    if name in ("auto", "libsumo"):
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # libsumo's pyarrow-version notice (see above)
                import libsumo
            return Backend("libsumo", libsumo, sumo_binary, netconvert)
        except (ImportError, OSError) as error:
            errors.append(f"libsumo: {error}")
            if name == "libsumo":
                raise MissingDependencyError(f"libsumo cannot be imported ({error}): {INSTALL_HINT}") from error
    try:
        import traci
    except ImportError as error:
        errors.append(f"traci: {error}")
        reasons = "; ".join(errors)
        raise MissingDependencyError(
            f"neither libsumo nor traci can be imported ({reasons}): {INSTALL_HINT}"
        ) from error
    return Backend("traci", traci, sumo_binary, netconvert)


def _sumo_home() -> Path | None:
    """SUMO's installation: the ``eclipse-sumo`` package's, else ``$SUMO_HOME`` if it holds the binaries."""
    try:
        import sumo

        return Path(sumo.SUMO_HOME)
    except ImportError:
        env = os.environ.get("SUMO_HOME")
        return Path(env) if env and (Path(env) / "bin" / "sumo").exists() else None


# -- network, vehicles, routes ------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Vehicle:
    """One vehicle of a scenario: SUMO id, place in the chain (0 = the highway leader / ring vehicle 0), index of
    the route's edge it departs on, departure position on that edge [m] and speed [m/s]."""

    vehicle_id: str
    position: int
    depart_edge: int
    depart_pos: float
    depart_speed: float


def vehicles(scenario: Scenario, start_gaps: Sequence[float] | None = None) -> list[_Vehicle]:
    """Every vehicle of the scenario, front to back (vehicle i follows vehicle i - 1; on the ring 0 follows N-1).

    ``start_gaps``: highway only, (n_vehicles,) starting gap of each follower to the vehicle ahead [m]
    (default: ``start_gap_m`` for all).
    """
    s = scenario
    if s.name == "highway":
        gaps = np.full(s.n_vehicles, s.start_gap_m) if start_gaps is None else np.asarray(start_gaps, float)
        if gaps.shape != (s.n_vehicles,):
            raise EditFollowerError(f"highway: {len(gaps)} start gaps for {s.n_vehicles} followers")
        back = np.cumsum(gaps + s.vtype.length)
        out = [_Vehicle(LEADER, 0, 0, s.leader_start_m, s.cruise_speed)]
        for i in range(1, s.n_vehicles + 1):
            out.append(_Vehicle(f"f{i:03d}", i, 0, s.leader_start_m - float(back[i - 1]), s.cruise_speed))
        return out
    n_edges = ring_edges(s)
    edge_length = s.ring_length_m / n_edges
    out = []
    for i in range(s.n_vehicles):
        along = (s.n_vehicles - 1 - i) * s.spacing_m  # vehicle 0 in front, the others behind it
        k = min(int(along // edge_length), n_edges - 1)
        out.append(_Vehicle(f"v{i:03d}", i, k, along - k * edge_length, s.initial_speed))
    return out


def ring_edges(scenario: Scenario) -> int:
    """Number of arcs of the ring: at least 4, none longer than 300 m."""
    return max(4, math.ceil(scenario.ring_length_m / RING_EDGE_M))


def controlled_positions(scenario: Scenario) -> list[int]:
    """Chain positions a Follower drives in a Follower run: ``penetration`` of the non-leader vehicles, evenly."""
    first = 1 if scenario.name == "highway" else 0
    p = scenario.penetration
    positions = range(first, first + scenario.n_vehicles)
    return [i for n, i in enumerate(positions, start=1) if math.floor(n * p + 1e-9) > math.floor((n - 1) * p + 1e-9)]


def _xml_nodes_edges(scenario: Scenario) -> tuple[str, str]:
    """netconvert's node and edge descriptions (plain XML) of the scenario's road."""
    s = scenario
    if s.name == "highway":
        nodes = f'<nodes>\n  <node id="a" x="0" y="0"/>\n  <node id="b" x="{s.road_length_m:.3f}" y="0"/>\n</nodes>\n'
        edges = f'<edges>\n  <edge id="road" from="a" to="b" numLanes="1" speed="{s.speed_limit}"/>\n</edges>\n'
        return nodes, edges
    # the ring: arcs with an explicit length each (SUMO's distances then add up to the circumference exactly)
    radius = s.ring_length_m / (2 * math.pi)
    n_edges = ring_edges(s)
    per_edge = max(2, math.ceil(RING_SHAPE_POINTS / n_edges))
    point = lambda a: f"{radius * math.cos(a):.4f},{radius * math.sin(a):.4f}"  # noqa: E731
    node_lines, edge_lines = [], []
    for k in range(n_edges):
        x, y = point(2 * math.pi * k / n_edges).split(",")
        node_lines.append(f'  <node id="n{k}" x="{x}" y="{y}" type="priority"/>')
        shape = " ".join(point(2 * math.pi * (k + j / per_edge) / n_edges) for j in range(per_edge + 1))
        edge_lines.append(
            f'  <edge id="e{k}" from="n{k}" to="n{(k + 1) % n_edges}" numLanes="1" speed="{s.speed_limit}" '
            f'length="{s.ring_length_m / n_edges:.6f}" shape="{shape}"/>'
        )
    return "<nodes>\n" + "\n".join(node_lines) + "\n</nodes>\n", "<edges>\n" + "\n".join(edge_lines) + "\n</edges>\n"


def build_network(scenario: Scenario, directory: str | Path, backend: Backend) -> Path:
    """Write the scenario's nodes and edges into ``directory`` and build ``<name>.net.xml`` with netconvert.

    The ring has no internal junction lanes (``--no-internal-links``): a vehicle passes from one arc to the next
    without a junction of its own length, so the ring is exactly ``ring_length_m`` long.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    nodes, edges = _xml_nodes_edges(scenario)
    node_file, edge_file = directory / f"{scenario.name}.nod.xml", directory / f"{scenario.name}.edg.xml"
    node_file.write_text(nodes)
    edge_file.write_text(edges)
    net = directory / f"{scenario.name}.net.xml"
    command = [str(backend.netconvert), "--node-files", str(node_file), "--edge-files", str(edge_file)]
    command += ["--output-file", str(net), "--no-turnarounds", "true", "--no-warnings", "true"]
    if scenario.name == "ring":
        command += ["--no-internal-links", "true"]
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode != 0 or not net.exists():
        raise EditFollowerError(f"netconvert failed for the {scenario.name} network: {done.stderr.strip()[-500:]}")
    return net


def write_routes(
    scenario: Scenario, controllers: dict[str, str], path: str | Path, start_gaps: Sequence[float] | None = None
) -> Path:
    """Write the route file: vTypes, routes and every vehicle departing at t = 0 at its place.

    ``controllers``: vehicle id -> ``leader``, ``follower`` (its vType is an IDM that SUMO never uses: the speed
    is set from outside), ``IDM`` or ``ACC``. Insertion checks are off so every vehicle starts where placed.
    ``start_gaps``: see :func:`vehicles`.
    """
    s = scenario
    kinds = sorted(set(controllers.values()))
    lines = ["<routes>"]
    for kind in kinds:
        lines.append("  " + s.vtype.xml(kind.lower(), kind if kind in BASELINES else "IDM"))
    if s.name == "highway":
        lines.append('  <route id="r" edges="road"/>')
    else:  # one route around the ring, repeated; each vehicle departs on its own edge of it
        repeat = math.ceil(s.duration_s * ROUTE_SPEED_CAP / s.ring_length_m) + 2
        edges = " ".join(f"e{k}" for k in range(ring_edges(s)))
        lines.append(f'  <route id="r" edges="{edges}" repeat="{repeat}"/>')
    for v in vehicles(s, start_gaps):
        lines.append(
            f'  <vehicle id="{v.vehicle_id}" type="{controllers[v.vehicle_id].lower()}" route="r" '
            f'depart="0" departEdge="{v.depart_edge}" departPos="{v.depart_pos:.6f}" '
            f'departSpeed="{v.depart_speed:.6f}" insertionChecks="none"/>'
        )
    lines.append("</routes>\n")
    path = Path(path)
    path.write_text("\n".join(lines))
    return path


# -- one run -------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunPlan:
    """One SUMO simulation of a scenario: ``name`` (the run's label), ``kind`` per vehicle id (``leader``,
    ``follower``, ``IDM`` or ``ACC``), the psi factor of its Follower vehicles (NaN: none)."""

    name: str
    kinds: dict[str, str]
    psi_factor: float = math.nan


@dataclass
class _RunOutput:
    """What a run left: the fcd XML, SUMO's statistics XML, collisions and timing."""

    fcd: Path | None
    statistics: Path | None
    collisions: list[dict[str, Any]]
    wall_s: float
    steps: int
    final_gaps: dict[str, float]


def sumo_command(
    backend: Backend, net: Path, routes: Path, dt: float, seed: int, fcd: Path | None, statistics: Path | None
) -> list[str]:
    """The SUMO command line of a run (see the module docstring for each option's reason)."""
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
) -> _RunOutput:
    """Run one SUMO simulation of ``plan``: the Follower (reset here; its psi already set) drives the
    ``follower`` vehicles, a script the leader and the ring's perturbation, SUMO the rest.

    Returns the run's outputs; SUMO is always closed, even when the run fails.
    """
    traci = backend.module
    s = scenario
    dt = s.dt
    order = vehicles(s)
    ids = [v.vehicle_id for v in order]
    controlled = [v for v in ids if plan.kinds[v] == FOLLOWER]
    if controlled and follower is None:
        raise EditFollowerError(f"run {plan.name}: Follower vehicles but no follower given")
    perturbed = ids[0] if s.name == "ring" else None
    perturb_index = controlled.index(perturbed) if perturbed in controlled else None
    perturb_end = s.warmup_s + s.perturb_s
    min_gap = s.vtype.min_gap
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
        for vehicle_id in controlled + ([LEADER] if s.name == "highway" else []):
            traci.vehicle.setSpeedMode(vehicle_id, 0)  # the speed is applied as set, without SUMO's checks
        if follower is not None:
            follower.reset()
        n = len(controlled)
        v = np.empty(n)
        gap = np.empty(n)
        v_lead = np.empty(n)
        for k in range(s.n_steps):
            t = k * dt
            if s.name == "highway":
                traci.vehicle.setSpeed(LEADER, float(lead_speed(s, t + dt)))
            perturbing = perturbed is not None and s.warmup_s <= t < perturb_end - 1e-9
            if n:
                for j, vehicle_id in enumerate(controlled):
                    v[j] = traci.vehicle.getSpeed(vehicle_id)
                    ahead, distance = traci.vehicle.getLeader(vehicle_id, LEADER_LOOKAHEAD) or ("", -1.0)
                    if ahead:
                        gap[j] = max(distance + min_gap, 0.0)
                        v_lead[j] = traci.vehicle.getSpeed(ahead)
                    else:
                        gap[j], v_lead[j] = LEADER_LOOKAHEAD, v[j]
                a = np.asarray(follower.step(gap, v, v_lead), dtype=np.float64).reshape(n)
                if perturbing and perturb_index is not None:
                    a[perturb_index] = -s.perturb_decel
                v_next = np.maximum(v + a * dt, 0.0)
                for j, vehicle_id in enumerate(controlled):
                    traci.vehicle.setSpeed(vehicle_id, float(v_next[j]))
            if perturbed is not None and perturb_index is None:
                if perturbing:  # SUMO's own model stays in charge of safety (default speed mode)
                    speed = traci.vehicle.getSpeed(perturbed)
                    traci.vehicle.setSpeed(perturbed, max(speed - s.perturb_decel * dt, 0.0))
                elif abs(t - perturb_end) < dt / 2:
                    traci.vehicle.setSpeed(perturbed, -1)  # back to SUMO's car-following model
            traci.simulationStep()
            for c in traci.simulation.getCollisions():
                collisions.append({"time_s": round((k + 1) * dt, 6), "collider": c.collider, "victim": c.victim})
        final_gaps = {}
        for vehicle_id in ids:
            ahead, distance = traci.vehicle.getLeader(vehicle_id, MAX_START_GAP_M * 2) or ("", -1.0)
            if ahead:
                final_gaps[vehicle_id] = distance + min_gap
    finally:
        wall = time.perf_counter() - started
        traci.close()
    fcd_path = _option(command, "--fcd-output")
    stat_path = _option(command, "--statistic-output")
    return _RunOutput(fcd_path, stat_path, collisions, wall, s.n_steps, final_gaps)


def settle_gap(
    backend: Backend, scenario: Scenario, kind: str, net: Path, work: Path, seed: int, follower: Follower | None
) -> float:
    """Gap [m] one vehicle of controller ``kind`` settles at behind the highway leader cruising for ``settle_s``.

    ``net``: the network of :func:`settle_scenario`. Starts from ``start_gap_m``; falls back to it if the vehicle
    collides or has no leader at the end. The result is clipped to (0.1, MAX_START_GAP_M] m.
    """
    pre = settle_scenario(scenario)
    plan = RunPlan(f"settle {kind}", {LEADER: LEADER, "f001": kind})
    routes = write_routes(pre, plan.kinds, work / f"settle_{kind.lower()}.rou.xml")
    command = sumo_command(backend, net, routes, pre.dt, seed, None, None)
    result = drive(backend, pre, plan, command, follower if kind == FOLLOWER else None)
    gap = result.final_gaps.get("f001", math.nan)
    if result.collisions or not math.isfinite(gap):
        return scenario.start_gap_m
    return float(min(max(gap, 0.1), MAX_START_GAP_M))


def settle_scenario(scenario: Scenario) -> Scenario:
    """The settling run of a highway scenario: one follower, a leader that only cruises, ``settle_s`` long."""
    return replace(
        scenario, n_vehicles=1, duration_s=scenario.settle_s, warmup_s=0.0, low_speed=scenario.cruise_speed, settle_s=0
    )


def _option(command: list[str], name: str) -> Path | None:
    return Path(command[command.index(name) + 1]) if name in command else None


# -- reading SUMO's outputs ----------------------------------------------------------------------------------

FCD_COLUMNS = (
    "time_s",
    "vehicle",
    "x_m",
    "y_m",
    "pos_m",
    "lane",
    "odometer_m",
    "speed_mps",
    "acceleration_mps2",
    "leader",
    "leader_speed_mps",
    "gap_m",
)


def read_fcd(path: str | Path, dt: float) -> pd.DataFrame:
    """SUMO's fcd XML as a frame, one row per vehicle and step (:data:`FCD_COLUMNS`).

    ``gap_m`` is SUMO's ``leaderGap``, bumper to bumper (NaN without a leader within the lookahead); ``time_s``
    is snapped to the step grid of ``dt``.
    """
    path = Path(path)
    columns: dict[str, list[Any]] = {name: [] for name in FCD_COLUMNS}
    names = ("x", "y", "pos", "odometer", "speed", "acceleration", "leaderSpeed", "leaderGap")
    targets = ("x_m", "y_m", "pos_m", "odometer_m", "speed_mps", "acceleration_mps2", "leader_speed_mps", "gap_m")
    try:
        for _, element in ET.iterparse(path, events=("end",)):
            if element.tag != "timestep":
                continue
            step = round(float(element.get("time")) / dt)
            for vehicle in element:
                get = vehicle.get
                columns["time_s"].append(step)
                columns["vehicle"].append(get("id"))
                columns["lane"].append(get("lane"))
                columns["leader"].append(get("leaderID") or None)
                for name, target in zip(names, targets, strict=True):
                    columns[target].append(float(get(name, "nan")))
            element.clear()
    except (ET.ParseError, OSError, TypeError, ValueError) as error:
        raise DataError(f"SUMO fcd output cannot be read: {error}", path) from error
    frame = pd.DataFrame(columns)
    frame["time_s"] = (frame["time_s"].to_numpy(dtype=np.float64) * dt).round(9)
    no_leader = frame["leader"].isna()
    frame.loc[no_leader, ["gap_m", "leader_speed_mps"]] = np.nan
    return frame


def read_statistics(path: str | Path | None) -> dict[str, int]:
    """SUMO's safety statistics: collisions, emergency stops and emergency braking (empty if not written)."""
    if path is None or not Path(path).exists():
        return {}
    try:
        safety = ET.parse(path).getroot().find("safety")
    except ET.ParseError as error:
        raise DataError(f"SUMO statistic output cannot be read: {error}", path) from error
    if safety is None:
        return {}
    names = {"collisions": "sumo_collisions", "emergencyStops": "emergency_stops"}
    names["emergencyBraking"] = "emergency_braking"
    return {target: int(float(safety.get(name, 0))) for name, target in names.items()}


# -- figures of merit ----------------------------------------------------------------------------------------


def speed_matrix(frame: pd.DataFrame, column: str = "speed_mps") -> np.ndarray:
    """(P, T) ``column`` of one run, rows by chain position, columns by time (NaN where a vehicle is absent)."""
    return frame.pivot_table(index="position", columns="time_s", values=column, dropna=False).to_numpy()


def chain_amplification(speeds: np.ndarray) -> np.ndarray:
    """(P - 1,) std of each row's speed over the row ahead's, rows in chain order; NaN where the one ahead is
    constant (within 1e-9 m/s)."""
    from editfollower.sim.simulate import amplification

    return amplification(speeds, "std")


def detector_flow(frame: pd.DataFrame, position_m: float) -> tuple[float, int]:
    """Flow [veh/h] at a point of the highway and how many vehicles crossed it: 3600 (n - 1) / (last - first
    crossing time), with crossing times interpolated between steps; NaN below two vehicles."""
    times = []
    for _, rows in frame.groupby("vehicle"):
        pos, t = rows["pos_m"].to_numpy(), rows["time_s"].to_numpy()
        after = np.flatnonzero(pos >= position_m)
        if len(after) == 0 or after[0] == 0:
            continue  # never reached it, or started beyond it
        i = after[0]
        times.append(t[i - 1] + (position_m - pos[i - 1]) / max(pos[i] - pos[i - 1], 1e-9) * (t[i] - t[i - 1]))
    if len(times) < 2:
        return math.nan, len(times)
    times.sort()
    return 3600.0 * (len(times) - 1) / max(times[-1] - times[0], 1e-9), len(times)


def summarize_run(frame: pd.DataFrame, scenario: Scenario) -> dict[str, Any]:
    """Figures of one run's fcd rows (see the module docstring), over t >= warmup_s.

    ``frame``: the run's rows of :func:`run_sumo`'s fcd (with ``position`` and ``time_gap_s``).
    """
    s = scenario
    recorded = frame[frame["time_s"] >= s.warmup_s - 1e-9]
    following = recorded[recorded["controller"] != LEADER]
    time_gap = following["time_gap_s"].dropna().to_numpy()
    speeds = speed_matrix(recorded)
    amplification = chain_amplification(speeds)
    first = 1 if s.name == "highway" else 0  # the scripted leader is not part of the oscillation figures
    out: dict[str, Any] = {
        "mean_time_gap_s": float(time_gap.mean()) if len(time_gap) else math.nan,
        "p5_time_gap_s": float(np.percentile(time_gap, 5)) if len(time_gap) else math.nan,
        "min_gap_m": float(following["gap_m"].min()),
        "mean_speed_mps": float(following["speed_mps"].mean()),
        "min_speed_mps": float(following["speed_mps"].min()),
        "speed_std_mps": float(np.nanmean(np.nanstd(speeds[first:], axis=1))),
        "max_decel_mps2": float(max(0.0, -following["acceleration_mps2"].min())),
        "hard_braking_steps": int((following["acceleration_mps2"] < -s.vtype.decel).sum()),
        "speed_std_end_mps": float(np.nanmean(np.nanstd(speeds[first:, -max(2, speeds.shape[1] // 4) :], axis=1))),
        "amplification_max": float(np.nanmax(amplification)) if np.isfinite(amplification).any() else math.nan,
        "amplification": [None if not math.isfinite(x) else float(x) for x in amplification],
    }
    if s.name == "highway":
        chain_std = np.nanstd(speeds, axis=1)
        out["amplification_last_over_leader"] = float(chain_std[-1] / chain_std[0]) if chain_std[0] > 1e-9 else None
        detector = s.leader_start_m + s.cruise_speed * s.warmup_s
        flow, crossed = detector_flow(frame, detector)
        out.update(throughput_veh_h=flow, detector_m=detector, detector_vehicles=crossed)
        out["throughput_method"] = "detector where the leader starts braking"
    else:
        odometer = speed_matrix(recorded, "odometer_m")
        span = (recorded["time_s"].max() - recorded["time_s"].min()) or math.nan
        distance = np.nansum(odometer[:, -1] - odometer[:, 0])
        out["throughput_veh_h"] = float(3600.0 * distance / (s.ring_length_m * span))
        out["throughput_method"] = "Edie flow over the ring"
        out["stopped_fraction"] = float((following["speed_mps"] < STOPPED_SPEED).mean())
    return out


# -- the whole comparison ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SumoResult:
    """A SUMO comparison: every run of one scenario.

    Attributes:
        scenario: the scenario (its dt is the model's). backend: ``libsumo`` or ``traci``. model: the
            checkpoint's display name.
        fcd: one row per run, vehicle and step: ``run``, ``controller``, ``position``, ``psi_factor`` and
            :data:`FCD_COLUMNS` plus ``time_gap_s``.
        summary: one row per run: ``run``, ``controller``, ``psi_factor``, ``psi`` (raw units), ``n_vehicles``
            (all in SUMO, the highway leader included), ``n_follower`` (Follower-driven), the figures of
            :func:`summarize_run`, ``collisions`` (distinct pairs), SUMO's ``sumo_collisions``,
            ``emergency_stops``, ``emergency_braking``, ``filter_<constraint>_steps``, ``wall_s`` and
            ``steps_per_s`` of the simulation loop.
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


def plans(scenario: Scenario, follower_name: str, factors: Sequence[float] | None, baselines: Sequence[str]) -> list:
    """The runs: one per psi factor (None: one at the follower's default), then one per SUMO baseline."""
    order = vehicles(scenario)
    controlled = set(controlled_positions(scenario))

    def kinds(kind: str) -> dict[str, str]:
        out = {}
        for v in order:
            if scenario.name == "highway" and v.position == 0:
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
        scenario: ``highway``, ``ring`` or a :class:`Scenario` (its dt is replaced by the model's).
        psi_factors: multiples of the training median psi, one run each; None: (0.5, 1, 1.5) for an ``Edit_``
            model, one run for a baseline (which refuses factors).
        out: output directory (``fcd.parquet``, ``summary.json``, ``summary.csv``, ``speeds.png``, ``sumo/``
            with the network, route and statistics files); None writes nothing.
        duration_s, n_vehicles, warmup_s, penetration: override the named scenario's (see :func:`make_scenario`).
        baselines: SUMO car-following models to compare with (``IDM``, ``ACC``).
        seed: SUMO's random seed (every model here is deterministic; the seed is recorded for completeness).
        safety: True (the Follower's default filter), False (off), or a
            :class:`~editfollower.follower.SafetyConfig`.
        backend: ``auto``, ``libsumo`` or ``traci``.
        keep_xml: keep SUMO's raw fcd XML files under ``out/sumo`` (large; default: converted, then removed).

    Raises:
        MissingDependencyError: the ``[sumo]`` extra is not installed.
        EditFollowerError: a baseline checkpoint with psi factors, an unknown scenario, a SUMO failure.
    """
    sumo = load_backend(backend)
    ck = load_checkpoint(checkpoint)
    config = SafetyConfig() if safety is True else None if safety is False else safety
    follower = Follower.load(ck, safety=config)
    if psi_factors is not None and not follower.conditioned:
        raise EditFollowerError(f"{follower.name} is a baseline without a discourtesy knob: run it without psi factors")
    if psi_factors is None and follower.conditioned:
        psi_factors = DEFAULT_FACTORS
    overrides = {"duration_s": duration_s, "n_vehicles": n_vehicles, "warmup_s": warmup_s}
    overrides["penetration"] = penetration
    if isinstance(scenario, Scenario):
        spec = replace(scenario, **{k: v for k, v in overrides.items() if v is not None}, dt=follower.dt)
    else:
        spec = make_scenario(scenario, **overrides, dt=follower.dt)
    runs = plans(spec, follower.name, psi_factors, baselines)
    if not runs:
        raise EditFollowerError("run_sumo: nothing to run (no psi factors and no SUMO baselines)")
    with contextlib.ExitStack() as stack:
        work = Path(out) / "sumo" if out is not None else Path(stack.enter_context(tempfile.TemporaryDirectory()))
        net = build_network(spec, work, sumo)
        settle = spec.name == "highway" and spec.settle_s > 0
        settle_net = build_network(settle_scenario(spec), work / "settle", sumo) if settle else None
        settled: dict[tuple[str, float | None], float] = {}  # (kind, psi factor) -> gap [m]
        frames, rows, crashes = [], [], []
        for plan in runs:
            slug = _slug(plan.name)
            uses_follower = FOLLOWER in plan.kinds.values()
            if uses_follower and math.isfinite(plan.psi_factor):
                follower.set_discourtesy(factor=plan.psi_factor)
            start_gaps = None
            if settle_net is not None:
                kinds = [plan.kinds[v.vehicle_id] for v in vehicles(spec)[1:]]
                # None, not NaN, for "no factor": NaN keys would never compare equal
                keys = [
                    (kind, plan.psi_factor if kind == FOLLOWER and math.isfinite(plan.psi_factor) else None)
                    for kind in kinds
                ]
                for key in keys:
                    if key not in settled:
                        settled[key] = settle_gap(sumo, spec, key[0], settle_net, work / "settle", seed, follower)
                start_gaps = [settled[key] for key in keys]
            routes = write_routes(spec, plan.kinds, work / f"{slug}.rou.xml", start_gaps)
            fcd_xml, stats = work / f"{slug}.fcd.xml", work / f"{slug}.statistics.xml"
            command = sumo_command(sumo, net, routes, spec.dt, seed, fcd_xml, stats)
            result = drive(sumo, spec, plan, command, follower if uses_follower else None)
            frame = _label(read_fcd(fcd_xml, spec.dt), spec, plan, follower.name)
            if not keep_xml:
                fcd_xml.unlink(missing_ok=True)
            row: dict[str, Any] = {"run": plan.name, "controller": _controller(plan, follower.name)}
            row["psi_factor"] = plan.psi_factor
            row["psi"] = plan.psi_factor * follower.psi_median if follower.conditioned else math.nan
            row["n_vehicles"] = len(plan.kinds)
            row["n_follower"] = sum(kind == FOLLOWER for kind in plan.kinds.values())
            row["start_gap_m"] = float(np.mean(start_gaps)) if start_gaps is not None else _start_gap(spec)
            row.update(summarize_run(frame, spec))
            row["collisions"] = len({(c["collider"], c["victim"]) for c in result.collisions})
            row.update(read_statistics(stats))
            if uses_follower:
                for name, count in follower.interventions.items():
                    row[f"filter_{name}_steps"] = int(np.sum(count))
            row["wall_s"] = result.wall_s
            row["steps_per_s"] = result.steps / result.wall_s if result.wall_s > 0 else math.nan
            rows.append(row)
            frames.append(frame)
            crashes += [{"run": plan.name, **c} for c in result.collisions]
        fcd = pd.concat(frames, ignore_index=True)
        summary = pd.DataFrame(rows)
        collisions = pd.DataFrame(crashes, columns=["run", "time_s", "collider", "victim"])
        paths: dict[str, Path] = {}
        if out is not None:
            out = Path(out)
            meta = {
                "checkpoint": str(checkpoint),
                "model": follower.name,
                "psi_metric": follower.metric,
                "psi_median": follower.psi_median,
                "backend": sumo.name,
                "seed": seed,
                "scenario": asdict(spec),
            }
            paths["fcd"] = write_fcd(fcd, out / "fcd.parquet", meta)
            paths.update(write_summary(summary, collisions, out, meta))
            paths["figure"] = plot_speeds(fcd, summary, spec, out / "speeds.png")
            paths["sumo_files"] = work
    return SumoResult(spec, sumo.name, follower.name, fcd, summary, collisions, paths)


SUMMARY_TEXT_COLUMNS = {
    "mean_time_gap_s": ("time gap [s]", "{:.2f}"),
    "p5_time_gap_s": ("p5 [s]", "{:.2f}"),
    "throughput_veh_h": ("flow [veh/h]", "{:.0f}"),
    "amplification_max": ("max ampl.", "{:.2f}"),
    "speed_std_end_mps": ("end std [m/s]", "{:.2f}"),
    "min_gap_m": ("min gap [m]", "{:.1f}"),
    "collisions": ("collisions", "{:.0f}"),
    "emergency_braking": ("emerg. brakes", "{:.0f}"),
}


def format_summary(summary: pd.DataFrame) -> str:
    """A plain-text table of the summary's main figures, one line per run (for the command line)."""
    columns = [c for c in SUMMARY_TEXT_COLUMNS if c in summary.columns]
    header = ["run"] + [SUMMARY_TEXT_COLUMNS[c][0] for c in columns]
    lines = [header]
    for _, row in summary.iterrows():
        cells = [str(row["run"])]
        for c in columns:
            value = row[c]
            ok = value is not None and not (isinstance(value, float) and math.isnan(value))
            cells.append(SUMMARY_TEXT_COLUMNS[c][1].format(value) if ok else "-")
        lines.append(cells)
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    return "\n".join(
        "  ".join(
            cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(line, widths, strict=True))
        )
        for line in lines
    )


def _start_gap(scenario: Scenario) -> float:
    """The starting gap without settling [m]: the highway's ``start_gap_m``, the ring's spacing less a length."""
    return scenario.start_gap_m if scenario.name == "highway" else scenario.spacing_m - scenario.vtype.length


def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9.]+", "_", name.lower()).strip("_")


def _controller(plan: RunPlan, follower_name: str) -> str:
    """The run's controller of its non-leader vehicles: the model's name or ``SUMO IDM`` / ``SUMO ACC``."""
    kinds = set(plan.kinds.values()) - {LEADER}
    return follower_name if FOLLOWER in kinds else f"SUMO {kinds.pop()}"


def _label(frame: pd.DataFrame, scenario: Scenario, plan: RunPlan, follower_name: str) -> pd.DataFrame:
    """Add the run, each vehicle's controller, chain position, psi factor and time gap to an fcd frame."""
    position = {v.vehicle_id: v.position for v in vehicles(scenario)}
    names = {LEADER: LEADER, FOLLOWER: follower_name, "IDM": "SUMO IDM", "ACC": "SUMO ACC"}
    controller = {vehicle: names[kind] for vehicle, kind in plan.kinds.items()}
    frame.insert(0, "run", plan.name)
    frame.insert(2, "controller", frame["vehicle"].map(controller))
    frame.insert(3, "position", frame["vehicle"].map(position).astype(np.int64))
    is_follower = frame["vehicle"].map(plan.kinds) == FOLLOWER
    frame.insert(4, "psi_factor", np.where(is_follower, plan.psi_factor, np.nan))
    speed = frame["speed_mps"].to_numpy()
    with np.errstate(divide="ignore", invalid="ignore"):
        frame["time_gap_s"] = np.where(speed >= MIN_SPEED_FOR_TIME_GAP, frame["gap_m"].to_numpy() / speed, np.nan)
    return frame


# -- files ---------------------------------------------------------------------------------------------------


def write_fcd(fcd: pd.DataFrame, path: str | Path, meta: dict[str, Any]) -> Path:
    """Write the fcd frame as Parquet (atomically) with the run's description in the file's metadata."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(fcd, preserve_index=False)
    extra = {b"schema": PARQUET_SCHEMA.encode(), b"version": str(PARQUET_VERSION).encode()}
    extra[b"editfollower"] = json.dumps(meta, default=_json_default).encode()
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), **extra})
    return atomic_write(path, lambda tmp: pq.write_table(table, tmp), suffix=".parquet")


def write_summary(summary: pd.DataFrame, collisions: pd.DataFrame, out: Path, meta: dict[str, Any]) -> dict[str, Path]:
    """``summary.json`` (the description, every run's figures, the collisions) and ``summary.csv`` (one row per
    run, the per-vehicle amplification left out)."""
    records = [{k: _json_default(v) for k, v in row.items()} for row in summary.to_dict(orient="records")]
    text = json.dumps(
        {**meta, "runs": records, "collisions": collisions.to_dict(orient="records")},
        indent=2,
        default=_json_default,
    )
    paths = {"summary_json": atomic_write(out / "summary.json", lambda tmp: tmp.write_text(text), suffix=".json")}
    flat = summary.drop(columns=["amplification"], errors="ignore")
    paths["summary_csv"] = atomic_write(out / "summary.csv", lambda tmp: flat.to_csv(tmp, index=False), ".csv")
    return paths


def _json_default(value: Any) -> Any:
    """JSON for numpy scalars and NaN (null)."""
    if isinstance(value, (list, tuple)):
        return [_json_default(v) for v in value]
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return None if not math.isfinite(float(value)) else float(value)
    if isinstance(value, Path):
        return str(value)
    return value


def plot_speeds(fcd: pd.DataFrame, summary: pd.DataFrame, scenario: Scenario, path: str | Path) -> Path:
    """Speed vs time of every vehicle, one panel per run side by side (same axes), written as a PNG."""
    from editfollower.plots import _pyplot

    plt = _pyplot()
    runs = list(summary["run"])
    fig, axes = plt.subplots(1, len(runs), figsize=(4.2 * len(runs), 4.2), sharey=True, squeeze=False)
    colors = plt.get_cmap("viridis")
    n = int(fcd["position"].max()) + 1
    for ax, (_, row) in zip(axes[0], summary.iterrows(), strict=True):
        frame = fcd[fcd["run"] == row["run"]]
        for position, rows in frame.groupby("position"):
            is_leader = rows["controller"].iloc[0] == LEADER
            label = _legend_label(int(position), n, scenario, is_leader)
            style = (
                {"color": "black", "lw": 1.6, "ls": "--"} if is_leader else {"color": colors(position / n), "lw": 0.9}
            )
            ax.plot(rows["time_s"], rows["speed_mps"], label=label, **style)
        end = scenario.warmup_s + (scenario.perturb_s if scenario.name == "ring" else _perturbation_s(scenario))
        ax.axvspan(scenario.warmup_s, end, color="0.85", zorder=0, label="perturbation")
        wave = (
            f"max amplification {row['amplification_max']:.2f}"
            if scenario.name == "highway"
            else f"final speed std {row['speed_std_end_mps']:.2f} m/s"
        )
        ax.set_title(
            f"{row['run']}\n{wave}, "
            f"time gap {row['mean_time_gap_s']:.2f} s\n{row['throughput_veh_h']:.0f} veh/h, "
            f"{int(row['collisions'])} collisions",
            fontsize=9,
        )
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("speed [m/s]")
    axes[0][0].legend(fontsize=7, loc="lower left")
    what = (
        f"{scenario.n_vehicles} followers behind a leader braking "
        f"{scenario.cruise_speed:g} -> {scenario.low_speed:g} m/s"
        if scenario.name == "highway"
        else f"{scenario.n_vehicles} vehicles on a {scenario.ring_length_m:g} m ring, vehicle 0 brakes"
    )
    fig.suptitle(f"SUMO {scenario.name}: speed of every vehicle per controller ({what})", fontsize=11)
    fig.tight_layout()

    def write(tmp: Path) -> None:
        fig.savefig(tmp, dpi=110, format="png")

    try:
        return atomic_write(path, write, suffix=".png")
    finally:
        plt.close(fig)


def _perturbation_s(scenario: Scenario) -> float:
    """Length of the highway leader's perturbation [s] (brake, hold, accelerate)."""
    s = scenario
    return (s.cruise_speed - s.low_speed) * (1 / s.brake + 1 / s.accel) + s.hold_s


def _legend_label(position: int, n: int, scenario: Scenario, is_leader: bool) -> str | None:
    """A legend entry for the leader and for the first, middle and last follower only (the colour runs along)."""
    if is_leader:
        return "leader (scripted)"
    first = 1 if scenario.name == "highway" else 0
    if position in (first, (first + n - 1) // 2, n - 1):
        return f"vehicle {position}" + (" (perturbed)" if scenario.name == "ring" and position == 0 else "")
    return None


# -- speed of SUMO itself ------------------------------------------------------------------------------------


def benchmark_sumo(
    n_vehicles: int = 1000,
    duration_s: float = 60.0,
    *,
    checkpoint: str | Path | None = None,
    spacing_m: float = 30.0,
    backend: str = "auto",
) -> dict[str, Any]:
    """Steps per second of SUMO on a ring of ``n_vehicles`` spaced ``spacing_m`` apart, no outputs written.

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


def sumo_available() -> str | None:
    """None if SUMO can be used here, else the reason (for skipping tests and for the CLI's messages)."""
    try:
        load_backend("auto")
    except MissingDependencyError as error:
        return str(error)
    return None


__all__ = [
    "BASELINES",
    "SCENARIOS",
    "Backend",
    "RunPlan",
    "Scenario",
    "SumoResult",
    "VehicleType",
    "benchmark_sumo",
    "build_network",
    "format_summary",
    "lead_speed",
    "load_backend",
    "make_scenario",
    "read_fcd",
    "run_sumo",
    "summarize_run",
    "sumo_available",
]
