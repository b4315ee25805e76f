"""SUMO scenarios as data: each kind is a frozen dataclass that knows its road, its vehicles and their places, its
scripted vehicles and perturbation, and its traffic figures; :func:`build_network` and :func:`write_routes` turn
one into SUMO's network and route files.

- :class:`HighwayScenario` (``highway``): one straight single-lane road, as long as the run needs (several km).
  A scripted leader cruises at 25 m/s, at ``warmup_s`` brakes at 1.5 m/s^2 to 15 m/s, holds 5 s and
  accelerates at 1 m/s^2 back to 25 m/s; behind it a platoon of ``n_vehicles`` enters the road at t = 0 at
  25 m/s. Each vehicle starts at the gap its controller settles at behind a cruising leader (a 90 s settling run
  in SUMO per controller and psi, from ``2 m + 1.5 s x 25 m/s``), so the perturbation meets a platoon in
  equilibrium: a 4 s time gap started at 1.6 s would otherwise still be drifting back, and that drift would
  read as string instability. String stability is the amplification of the speed oscillation along the platoon.
- :class:`RingScenario` (``ring``): a single-lane ring road after Sugiyama et al. (2008), 22 vehicles on
  230 m, starting at rest, equally spaced. At ``warmup_s`` vehicle 0 brakes at 2 m/s^2 for 2 s (the
  perturbation that may or may not grow into a stop-and-go wave), then returns to its controller. SUMO's
  default cars are 5 m long with s0 = 2.5 m and T = 1 s. The ring's arcs are at most 300 m long (SUMO's step
  cost grows faster than linearly with the vehicles on one lane).

A new scenario is one new subclass of :class:`Scenario` registered in :data:`SCENARIO_TYPES`.
"""

from __future__ import annotations

import math
import subprocess
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pandas as pd

from editfollower.control.sim.sumo.backend import Backend
from editfollower.control.sim.sumo.figures import detector_flow, edie_flow
from editfollower.core.errors import EditFollowerError

BASELINES = ("IDM", "ACC")  # SUMO car-following models compared with the Follower
LEADER = "leader"  # controller kind (and SUMO id) of a scripted vehicle
FOLLOWER = "follower"  # controller kind of a Follower-driven vehicle in a run plan
MAX_START_GAP_M = 200.0  # [m] largest starting gap of the highway platoon (8 s at 25 m/s); sizes the road
MIN_START_GAP_M = 0.1  # [m] smallest starting gap a settling run may give
ROUTE_SPEED_CAP = 50.0  # [m/s] a speed no vehicle exceeds, to size the ring's route repeats and the road
RING_EDGE_M = 300.0  # [m] longest arc of a ring: SUMO's step cost grows faster than linearly with vehicles per lane
RING_SHAPE_POINTS = 64  # points of the ring's drawn shape (all arcs together, at least 2 per arc)
STOPPED_SPEED = 0.5  # [m/s] a ring vehicle slower than this counts as stopped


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
class Vehicle:
    """One vehicle of a scenario: SUMO id, place in the chain (0 = in front: the highway leader, ring vehicle 0;
    vehicle i follows i - 1), index of the route's edge it departs on, departure position on that edge [m] and
    speed [m/s]."""

    vehicle_id: str
    position: int
    depart_edge: int
    depart_pos: float
    depart_speed: float


@dataclass(frozen=True)
class Braking:
    """A scripted perturbation: the vehicle at chain ``position`` brakes at ``decel`` [m/s^2] over
    ``start_s <= t < end_s`` [s], overriding its controller, then returns to it."""

    position: int
    decel: float
    start_s: float
    end_s: float


@dataclass(frozen=True, kw_only=True)
class Scenario(ABC):
    """A SUMO scenario: the fields every kind has; each kind (a subclass) adds its geometry and behaviour.

    Attributes:
        name: the kind's name (set by the subclass).
        n_vehicles: the vehicles a controller drives (highway: the platoon behind the scripted leader; ring:
            every vehicle on the ring).
        duration_s: simulated time [s]. warmup_s: the perturbation starts here; figures use t >= warmup_s [s].
        dt: SUMO's step length [s] (the model's dt). speed_limit: the lane's speed, SUMO's IDM/ACC desired
            speed [m/s] (a Follower does not see it).
        penetration: fraction of the driven vehicles the Follower drives in a Follower run (evenly spread;
            the others are SUMO's IDM).
        vtype: the SUMO vehicle type numbers.
    """

    name: str = field(default="", init=False)
    n_vehicles: int
    duration_s: float
    warmup_s: float
    dt: float = 0.1
    speed_limit: float = 33.33
    penetration: float = 1.0
    vtype: VehicleType = field(default_factory=VehicleType)

    min_vehicles: ClassVar[int] = 1
    netconvert_options: ClassVar[tuple[str, ...]] = ()  # extra netconvert options of the kind's road
    scripted_ids: ClassVar[tuple[str, ...]] = ()  # vehicles whose speed :meth:`scripted_speeds` sets
    wave_title: ClassVar[str]  # the run's telling wave figure, a format string over a summary row (each kind sets it)

    def __post_init__(self) -> None:
        if self.n_vehicles < self.min_vehicles:
            raise EditFollowerError(f"{self.name}: n_vehicles must be at least {self.min_vehicles}")
        self._require_positive("duration_s", "dt", "speed_limit")
        if not 0 <= self.warmup_s < self.duration_s:
            raise EditFollowerError(f"{self.name}: warmup_s must be in [0, duration_s), got {self.warmup_s}")
        if not 0 < self.penetration <= 1:
            raise EditFollowerError(f"{self.name}: penetration must be in (0, 1], got {self.penetration}")

    def _require_positive(self, *names: str) -> None:
        for name in names:
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise EditFollowerError(f"{self.name}: {name} must be a positive number, got {value}")

    @property
    def n_steps(self) -> int:
        """Control steps (the recording holds n_steps + 1 rows per vehicle, t = 0 ... duration_s)."""
        return round(self.duration_s / self.dt)

    @property
    @abstractmethod
    def start_gap_m(self) -> float:
        """Bumper-to-bumper starting gap of the driven vehicles without settling [m]."""

    @property
    @abstractmethod
    def perturbation_end_s(self) -> float:
        """When the perturbation that starts at ``warmup_s`` is over [s]."""

    @abstractmethod
    def vehicles(self, start_gaps: Sequence[float] | None = None) -> list[Vehicle]:
        """Every vehicle, front to back. ``start_gaps``: (n_vehicles,) starting gap of each driven vehicle [m]
        where the kind supports settling (None: :attr:`start_gap_m`)."""

    @abstractmethod
    def nodes_edges_xml(self) -> tuple[str, str]:
        """netconvert's node and edge descriptions (plain XML) of the road."""

    @abstractmethod
    def route_xml(self) -> str:
        """The ``<route id="r">`` element every vehicle departs on."""

    @abstractmethod
    def traffic_figures(self, frame: pd.DataFrame, speeds: np.ndarray) -> dict[str, Any]:
        """The kind's flow and wave figures of one run: ``frame`` its labelled fcd rows (every step), ``speeds``
        the (P, T) speed matrix [m/s] over t >= warmup_s."""

    @abstractmethod
    def description(self) -> str:
        """A few words on the vehicles and the perturbation (for figure titles)."""

    def scripted_speeds(self, t: float) -> dict[str, float]:
        """Speed [m/s] of each scripted vehicle at time ``t`` [s] (SUMO applies it without its own checks)."""
        return {}

    def braking(self) -> Braking | None:
        """The scripted braking of one vehicle, or None."""
        return None

    def settling(self) -> Scenario | None:
        """The scenario of the runs that find each controller's starting gap, or None (no settling)."""
        return None

    def driven_positions(self) -> list[int]:
        """Chain positions of the vehicles a controller drives (all but the scripted ones), front to back."""
        return [v.position for v in self.vehicles() if v.vehicle_id not in self.scripted_ids]

    def controlled_positions(self) -> list[int]:
        """Chain positions a Follower drives in a Follower run: ``penetration`` of the driven vehicles, evenly."""
        positions = self.driven_positions()
        share = [math.floor(n * self.penetration + 1e-9) for n in range(len(positions) + 1)]  # Followers so far
        return [i for n, i in enumerate(positions, start=1) if share[n] > share[n - 1]]

    def recorded(self, frame: pd.DataFrame) -> pd.DataFrame:
        """The rows of ``frame`` the figures use: t >= warmup_s."""
        return frame[frame["time_s"] >= self.warmup_s - 1e-9]


@dataclass(frozen=True, kw_only=True)
class HighwayScenario(Scenario):
    """A platoon behind a scripted leader on a straight road (see the module docstring).

    Attributes (besides :class:`Scenario`'s):
        cruise_speed, low_speed: the leader's speeds [m/s]. brake, accel: its deceleration and acceleration
            between them [m/s^2]. hold_s: time at ``low_speed`` [s]. initial_gap_m: the platoon's starting gap
            [m] (None: 2 m + 1.5 s x cruise_speed), or with ``settle_s`` the gap the settling run starts from.
        settle_s: before each run, one vehicle of each controller the run uses follows the leader at the
            cruise speed for this long [s] (in SUMO, the same vType and step); the platoon then starts at the gap
            that vehicle settled at, each vehicle at its own controller's, so that the perturbation meets a
            platoon in equilibrium (0: every vehicle starts at ``initial_gap_m``).
    """

    name: str = field(default="highway", init=False)
    n_vehicles: int = 10
    duration_s: float = 120.0
    warmup_s: float = 30.0
    cruise_speed: float = 25.0
    low_speed: float = 15.0
    brake: float = 1.5
    accel: float = 1.0
    hold_s: float = 5.0
    initial_gap_m: float | None = None
    settle_s: float = 90.0

    scripted_ids: ClassVar[tuple[str, ...]] = (LEADER,)
    wave_title: ClassVar[str] = "max amplification {amplification_max:.2f}"

    def __post_init__(self) -> None:
        super().__post_init__()
        self._require_positive("cruise_speed", "brake", "accel")
        if not 0 <= self.low_speed <= self.cruise_speed:
            raise EditFollowerError(f"{self.name}: low_speed must be in [0, cruise_speed], got {self.low_speed}")
        if not (self.settle_s >= 0 and math.isfinite(self.settle_s)):
            raise EditFollowerError(f"{self.name}: settle_s must be >= 0 seconds, got {self.settle_s}")
        if not 0 < self.start_gap_m <= MAX_START_GAP_M:
            raise EditFollowerError(f"{self.name}: initial_gap_m must be in (0, {MAX_START_GAP_M:g}] m")

    @property
    def start_gap_m(self) -> float:
        """The platoon's starting gap [m]."""
        return 2.0 + 1.5 * self.cruise_speed if self.initial_gap_m is None else self.initial_gap_m

    @property
    def road_length_m(self) -> float:
        """Road length [m]: the platoon, the run at the cruise speed, and a margin."""
        return self.leader_start_m + self.cruise_speed * self.duration_s * 1.2 + 500.0

    @property
    def leader_start_m(self) -> float:
        """The leader's starting position on the road [m]: room for the platoon at the largest start gap, so
        that every run, whatever its gaps, uses the same road and the same detector."""
        return self.n_vehicles * (MAX_START_GAP_M + self.vtype.length) + 50.0

    @property
    def detector_m(self) -> float:
        """Position of the virtual detector [m]: where the leader starts braking."""
        return self.leader_start_m + self.cruise_speed * self.warmup_s

    @property
    def perturbation_end_s(self) -> float:
        """End of the leader's brake, hold and acceleration back [s]."""
        perturbation = (self.cruise_speed - self.low_speed) * (1 / self.brake + 1 / self.accel) + self.hold_s
        return self.warmup_s + perturbation

    def vehicles(self, start_gaps: Sequence[float] | None = None) -> list[Vehicle]:
        """The leader, then the platoon behind it at ``start_gaps`` [m] (default :attr:`start_gap_m`)."""
        gaps = np.full(self.n_vehicles, self.start_gap_m) if start_gaps is None else np.asarray(start_gaps, float)
        if gaps.shape != (self.n_vehicles,):
            raise EditFollowerError(f"{self.name}: {len(gaps)} start gaps for {self.n_vehicles} followers")
        back = np.cumsum(gaps + self.vtype.length)
        out = [Vehicle(LEADER, 0, 0, self.leader_start_m, self.cruise_speed)]
        for i in range(1, self.n_vehicles + 1):
            out.append(Vehicle(f"f{i:03d}", i, 0, self.leader_start_m - float(back[i - 1]), self.cruise_speed))
        return out

    def nodes_edges_xml(self) -> tuple[str, str]:
        """Two nodes and one straight edge ``road``."""
        end = f'<node id="b" x="{self.road_length_m:.3f}" y="0"/>'
        nodes = f'<nodes>\n  <node id="a" x="0" y="0"/>\n  {end}\n</nodes>\n'
        edges = f'<edges>\n  <edge id="road" from="a" to="b" numLanes="1" speed="{self.speed_limit}"/>\n</edges>\n'
        return nodes, edges

    def route_xml(self) -> str:
        """The one edge."""
        return '<route id="r" edges="road"/>'

    def scripted_speeds(self, t: float) -> dict[str, float]:
        """The leader's speed profile (:func:`lead_speed`)."""
        return {LEADER: float(lead_speed(self, t))}

    def settling(self) -> HighwayScenario | None:
        """One follower behind a leader that only cruises, ``settle_s`` long (None when ``settle_s`` is 0)."""
        if self.settle_s <= 0:
            return None
        cruising = {"low_speed": self.cruise_speed, "settle_s": 0}
        return replace(self, n_vehicles=1, duration_s=self.settle_s, warmup_s=0.0, **cruising)

    def traffic_figures(self, frame: pd.DataFrame, speeds: np.ndarray) -> dict[str, Any]:
        """The last vehicle's speed std over the leader's, and the flow at :attr:`detector_m`."""
        chain_std = np.nanstd(speeds, axis=1)
        out: dict[str, Any] = {}
        out["amplification_last_over_leader"] = float(chain_std[-1] / chain_std[0]) if chain_std[0] > 1e-9 else None
        flow, crossed = detector_flow(frame, self.detector_m)
        out.update(throughput_veh_h=flow, detector_m=self.detector_m, detector_vehicles=crossed)
        out["throughput_method"] = "detector where the leader starts braking"
        return out

    def description(self) -> str:
        """The platoon and the leader's braking."""
        return f"{self.n_vehicles} followers behind a leader braking {self.cruise_speed:g} -> {self.low_speed:g} m/s"


@dataclass(frozen=True, kw_only=True)
class RingScenario(Scenario):
    """Vehicles on a closed single-lane ring, one of them braking briefly (see the module docstring).

    Attributes (besides :class:`Scenario`'s):
        ring_length_m: circumference [m]. initial_speed: the starting speed [m/s].
        perturb_decel, perturb_s: vehicle 0's braking [m/s^2] and its length [s].
    """

    name: str = field(default="ring", init=False)
    n_vehicles: int = 22
    duration_s: float = 300.0
    warmup_s: float = 60.0
    speed_limit: float = 15.0
    ring_length_m: float = 230.0
    initial_speed: float = 0.0
    perturb_decel: float = 2.0
    perturb_s: float = 2.0

    min_vehicles: ClassVar[int] = 2
    # no internal junction lanes: a vehicle passes from one arc to the next without a junction of its own
    # length, so the ring is exactly ring_length_m long
    netconvert_options: ClassVar[tuple[str, ...]] = ("--no-internal-links", "true")
    wave_title: ClassVar[str] = "final speed std {speed_std_end_mps:.2f} m/s"

    def __post_init__(self) -> None:
        super().__post_init__()
        self._require_positive("ring_length_m")
        if self.spacing_m <= self.vtype.length:
            raise EditFollowerError(
                f"ring: {self.n_vehicles} vehicles of {self.vtype.length} m do not fit on {self.ring_length_m} m"
            )

    @property
    def spacing_m(self) -> float:
        """Front-to-front spacing at the start [m]."""
        return self.ring_length_m / self.n_vehicles

    @property
    def start_gap_m(self) -> float:
        """The spacing less a vehicle length [m]."""
        return self.spacing_m - self.vtype.length

    @property
    def n_edges(self) -> int:
        """Number of arcs: at least 4, none longer than :data:`RING_EDGE_M`."""
        return max(4, math.ceil(self.ring_length_m / RING_EDGE_M))

    @property
    def perturbation_end_s(self) -> float:
        """End of vehicle 0's braking [s]."""
        return self.warmup_s + self.perturb_s

    def vehicles(self, start_gaps: Sequence[float] | None = None) -> list[Vehicle]:
        """Equally spaced around the ring, vehicle 0 in front, the others behind it (no settling)."""
        if start_gaps is not None:
            raise EditFollowerError(f"{self.name}: vehicles start equally spaced; start gaps are not supported")
        edge_length = self.ring_length_m / self.n_edges
        out = []
        for i in range(self.n_vehicles):
            along = (self.n_vehicles - 1 - i) * self.spacing_m
            k = min(int(along // edge_length), self.n_edges - 1)
            out.append(Vehicle(f"v{i:03d}", i, k, along - k * edge_length, self.initial_speed))
        return out

    def nodes_edges_xml(self) -> tuple[str, str]:
        """Arcs with an explicit length each (SUMO's distances then add up to the circumference exactly)."""
        radius = self.ring_length_m / (2 * math.pi)
        n_edges = self.n_edges
        per_edge = max(2, math.ceil(RING_SHAPE_POINTS / n_edges))
        point = lambda a: f"{radius * math.cos(a):.4f},{radius * math.sin(a):.4f}"  # noqa: E731
        node_lines, edge_lines = [], []
        for k in range(n_edges):
            x, y = point(2 * math.pi * k / n_edges).split(",")
            node_lines.append(f'  <node id="n{k}" x="{x}" y="{y}" type="priority"/>')
            shape = " ".join(point(2 * math.pi * (k + j / per_edge) / n_edges) for j in range(per_edge + 1))
            edge_lines.append(
                f'  <edge id="e{k}" from="n{k}" to="n{(k + 1) % n_edges}" numLanes="1" speed="{self.speed_limit}" '
                f'length="{self.ring_length_m / n_edges:.6f}" shape="{shape}"/>'
            )
        nodes = "<nodes>\n" + "\n".join(node_lines) + "\n</nodes>\n"
        return nodes, "<edges>\n" + "\n".join(edge_lines) + "\n</edges>\n"

    def route_xml(self) -> str:
        """One route around the ring, repeated for the whole run; each vehicle departs on its own edge of it."""
        repeat = math.ceil(self.duration_s * ROUTE_SPEED_CAP / self.ring_length_m) + 2
        edges = " ".join(f"e{k}" for k in range(self.n_edges))
        return f'<route id="r" edges="{edges}" repeat="{repeat}"/>'

    def braking(self) -> Braking:
        """Vehicle 0 brakes at ``perturb_decel`` for ``perturb_s`` from ``warmup_s``."""
        return Braking(0, self.perturb_decel, self.warmup_s, self.perturbation_end_s)

    def traffic_figures(self, frame: pd.DataFrame, speeds: np.ndarray) -> dict[str, Any]:
        """Edie's flow over the ring and the share of stopped vehicle-steps (:data:`STOPPED_SPEED`)."""
        recorded = self.recorded(frame)
        driven = recorded[recorded["controller"] != LEADER]
        return {
            "throughput_veh_h": edie_flow(recorded, self.ring_length_m),
            "throughput_method": "Edie flow over the ring",
            "stopped_fraction": float((driven["speed_mps"] < STOPPED_SPEED).mean()),
        }

    def description(self) -> str:
        """The ring and its perturbed vehicle."""
        return f"{self.n_vehicles} vehicles on a {self.ring_length_m:g} m ring, vehicle 0 brakes"


SCENARIO_TYPES: dict[str, type[Scenario]] = {"highway": HighwayScenario, "ring": RingScenario}
SCENARIOS = tuple(SCENARIO_TYPES)


def make_scenario(name: str, **overrides: Any) -> Scenario:
    """The named scenario with its defaults, any of its fields overridden (None values are ignored).

    Defaults: highway 10 followers, 120 s, perturbation at 30 s; ring 22 vehicles on 230 m, 300 s, perturbation
    at 60 s, speed limit 15 m/s.

    Raises:
        EditFollowerError: an unknown scenario name, a field the scenario does not have, or a bad value.
    """
    kind = SCENARIO_TYPES.get(name)
    if kind is None:
        raise EditFollowerError(f"unknown SUMO scenario {name!r}; use one of {', '.join(SCENARIOS)}")
    known = sorted(f.name for f in fields(kind) if f.init)
    given = {k: v for k, v in overrides.items() if v is not None}
    if unknown := sorted(set(given) - set(known)):
        raise EditFollowerError(f"{name}: no scenario field {', '.join(unknown)}; its fields: {', '.join(known)}")
    return kind(**given)


def lead_speed(scenario: HighwayScenario, t: np.ndarray | float) -> np.ndarray:
    """The highway leader's speed [m/s] at times ``t`` [s] (any shape): cruise, brake, hold, accelerate, cruise."""
    t = np.asarray(t, dtype=np.float64)
    s = scenario
    down = (s.cruise_speed - s.low_speed) / s.brake
    t1, t2 = s.warmup_s + down, s.warmup_s + down + s.hold_s
    braking = s.cruise_speed - s.brake * (t - s.warmup_s)
    rising = s.low_speed + s.accel * (t - t2)
    v = np.where(t < s.warmup_s, s.cruise_speed, np.where(t < t1, braking, np.where(t < t2, s.low_speed, rising)))
    return np.minimum(v, s.cruise_speed)


# -- SUMO's input files -----------------------------------------------------------------------------------------


def build_network(scenario: Scenario, directory: str | Path, backend: Backend) -> Path:
    """Write the scenario's nodes and edges into ``directory`` and build ``<name>.net.xml`` with netconvert
    (with the scenario kind's :attr:`~Scenario.netconvert_options`).

    Raises:
        EditFollowerError: netconvert failed.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    nodes, edges = scenario.nodes_edges_xml()
    node_file, edge_file = directory / f"{scenario.name}.nod.xml", directory / f"{scenario.name}.edg.xml"
    node_file.write_text(nodes)
    edge_file.write_text(edges)
    net = directory / f"{scenario.name}.net.xml"
    command = [str(backend.netconvert), "--node-files", str(node_file), "--edge-files", str(edge_file)]
    command += ["--output-file", str(net), "--no-turnarounds", "true", "--no-warnings", "true"]
    command += list(scenario.netconvert_options)
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode != 0 or not net.exists():
        raise EditFollowerError(f"netconvert failed for the {scenario.name} network: {done.stderr.strip()[-500:]}")
    return net


def routes_xml(scenario: Scenario, controllers: dict[str, str], start_gaps: Sequence[float] | None = None) -> str:
    """The route file's text: vTypes, the route and every vehicle departing at t = 0 at its place.

    ``controllers``: vehicle id -> ``leader``, ``follower`` (its vType is an IDM that SUMO never uses: the speed
    is set from outside), ``IDM`` or ``ACC``. Insertion checks are off so every vehicle starts where placed.
    ``start_gaps``: see :meth:`Scenario.vehicles`.
    """
    lines = ["<routes>"]
    for kind in sorted(set(controllers.values())):
        lines.append("  " + scenario.vtype.xml(kind.lower(), kind if kind in BASELINES else "IDM"))
    lines.append("  " + scenario.route_xml())
    for v in scenario.vehicles(start_gaps):
        lines.append(
            f'  <vehicle id="{v.vehicle_id}" type="{controllers[v.vehicle_id].lower()}" route="r" '
            f'depart="0" departEdge="{v.depart_edge}" departPos="{v.depart_pos:.6f}" '
            f'departSpeed="{v.depart_speed:.6f}" insertionChecks="none"/>'
        )
    lines.append("</routes>\n")
    return "\n".join(lines)


def write_routes(
    scenario: Scenario, controllers: dict[str, str], path: str | Path, start_gaps: Sequence[float] | None = None
) -> Path:
    """Write :func:`routes_xml` to ``path``."""
    path = Path(path)
    path.write_text(routes_xml(scenario, controllers, start_gaps))
    return path
