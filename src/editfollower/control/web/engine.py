"""The simulation side of the tuning page, free of any web framework: checkpoints, scenarios, cached runs, figures.

What the page shows for one (model, scenario) is one follower behind the scenario's lead vehicle, at the requested
discourtesy and at the two references, 0.5x and 1.5x the driver's style. To make the slider answer at once,
the first request for a (model, scenario) simulates every slider position (:data:`SLIDER_FACTORS`, 60 factors) in
one batched :func:`~editfollower.control.sim.simulate.simulate` call (a simulation step's cost is mostly per-call
overhead, so a batch of 60 costs little more than one vehicle); later slider moves are dictionary look-ups. A psi
typed into the box that falls between slider positions is simulated on its own and cached too.

Choices where the task left room:

- Runs are short: synthetic scenarios last :data:`DURATION_S` (60 s at the model's rate) and recorded events are
  cut to their first 60 s; each run starts after the simulator's warm-up behind a steady leader
  (:data:`editfollower.control.sim.simulate.WARMUP_S`), so that the page shows what ``editfollower simulate`` gives.
- **The driver's style** (:meth:`Explorer.style`), what the slider's factors multiply: for a recorded event and a
  model trained with ``anchor="history"``, :attr:`~editfollower.control.follower.Follower.style_psi` of the
  event's first
  ``history_s`` seconds of recorded driving (:func:`event_history`, handed to ``Follower.reset`` as the driver's
  own last seconds before the ACC is engaged); for a synthetic scenario (no recorded driver) or a model trained
  on recorded-psi requests, the training median. Each (model, scenario) style is estimated once and cached.
- The slider moves psi as a factor of the style in steps of 0.05 from 0.05 to 3; the box takes an absolute psi
  (for the headway metric a time gap [s], psi = 1 / time gap) in the same range (anything outside, zero or
  negative included, is refused with a message). Runs are simulated at factors of the training median
  (:func:`~editfollower.control.sim.simulate.simulate`'s request), factor x style / median, and keyed by the style
  factor.
- Minimum time-to-collision is :func:`editfollower.evaluation.metrics.time_to_collision`'s, capped at :data:`TTC_CAP_S`
  (100 s: "no conflict"). Time gaps are :func:`editfollower.core.definitions.time_gap`,
  as everywhere in the project: only samples faster than
  :data:`~editfollower.core.definitions.MIN_SPEED_FOR_TIME_GAP` count.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from editfollower.bundled.reference import reference_models, resolve
from editfollower.control.follower import Follower, ObservationError
from editfollower.control.safety import SafetyConfig
from editfollower.control.sim.profiles import LeadProfile, from_event, make_profile
from editfollower.control.sim.simulate import WARMUP_S, SimResult, simulate
from editfollower.core.definitions import time_gap
from editfollower.core.discourtesy import UNITS
from editfollower.core.errors import EditFollowerError
from editfollower.core.types import Event
from editfollower.evaluation.metrics import TTC_CAP, time_to_collision
from editfollower.models.checkpoint import load_checkpoint

DURATION_S = 60.0  # [s] longest run shown (synthetic scenarios; recorded events are cut to it)
TTC_CAP_S = TTC_CAP  # [s] a larger TTC, or an opening gap, counts as no conflict
FACTOR_STEP = 0.05  # slider step (factor of the training median)
FACTOR_MIN, FACTOR_MAX = 0.05, 3.0  # allowed request, factor of the training median (slider and box)
SLIDER_FACTORS: tuple[float, ...] = tuple(round(FACTOR_STEP * i, 2) for i in range(1, 61))  # 0.05 ... 3.00
REFERENCE_FACTORS: tuple[float, float] = (0.5, 1.5)
DEFAULT_RUN_DIR = Path("runs/fhwa")  # where `editfollower pipeline --out runs/fhwa` writes (cwd-relative)
PREFERRED_RUN = "edit_lstm_idm_headway"  # the model the page opens with, when found
GRID_CACHE_SIZE = 16  # (model, scenario) grids kept (60 runs each, ~2 MB per grid of 60 s)
SINGLE_CACHE_SIZE = 128  # off-grid runs kept
DEFAULT_SAFETY = SafetyConfig()  # the follower's default safety filter

METRIC_HELP: dict[str, str] = {
    "headway": "mean v/gap, the inverse time gap: higher follows closer",
    "speed": "std(v)/mean(v) of the follower's speed",
    "acceleration": "std(|a|)/mean(|a|) of the follower's acceleration",
    "jerk": "std(|j|)/mean(|j|) of the follower's jerk",
}


# -- checkpoints ------------------------------------------------------------------------------------------------


def _preference(path: Path) -> tuple[int, int, str]:
    """Sort key: the preferred Edit_LSTM_IDM headway run first, then other Edit_ runs, then baselines; seed0
    before other seeds."""
    run = (path.parent.name if path.name == "model.pt" else path.stem).lower()  # a run directory or a named file
    kind = 0 if run == PREFERRED_RUN else 1 if run.startswith("edit_") else 2
    seed = 0 if "seed0" in path.parts else 1
    return kind, seed, str(path)


def find_checkpoints(checkpoint: str | Path | None = None, cwd: str | Path | None = None) -> list[Path]:
    """The checkpoints the page offers, preferred first.

    Args:
        checkpoint: a ``.pt`` file (offered alone) or a shipped model's name (:mod:`editfollower.bundled.reference`), a
            directory (every ``model.pt`` below it, or every ``.pt`` if it holds no ``model.pt``), or None: the run
            directory of the README's main command, ``runs/fhwa`` relative to ``cwd``, or where there is none,
            the shipped reference models.
        cwd: where a relative ``runs/fhwa`` is looked for (default: the current directory).

    Returns:
        Paths, the ``edit_lstm_idm_headway`` run first, then other ``edit_`` runs, then baselines (seed0 first).

    Raises:
        EditFollowerError: the path does not exist, or no checkpoint is found (the message says how to train one).
    """
    base = Path.cwd() if cwd is None else Path(cwd)
    how = "train one with `editfollower pipeline --out runs/fhwa`, or pass a checkpoint: `editfollower serve PATH`"
    if checkpoint is None:
        root = base / DEFAULT_RUN_DIR
        shipped = [model.path for model in reference_models().values()]
        if not root.is_dir() and shipped:  # a fresh install: the shipped reference models, the default first
            return sorted(shipped, key=_preference)
        if not root.is_dir():
            raise EditFollowerError(f"no trained model: {root} does not exist; {how}")
    else:
        root = Path(checkpoint)
        if not root.is_absolute():
            root = base / root
        shipped = resolve(checkpoint)
        if not root.exists() and shipped != Path(checkpoint):  # a shipped model's name ("default")
            root = shipped
        if root.is_file():
            return [root]
        if not root.is_dir():
            raise EditFollowerError(f"{checkpoint}: no such checkpoint file or run directory")
    found = sorted(root.rglob("model.pt")) or sorted(root.rglob("*.pt"))
    if not found:
        raise EditFollowerError(f"no checkpoint (model.pt) under {root}; {how}")
    return sorted(found, key=_preference)


def checkpoint_labels(paths: Sequence[Path]) -> list[str]:
    """Short, distinct labels: each run directory relative to what all share (``seed0/edit_lstm_idm_headway``)."""
    paths = [Path(p) for p in paths]
    if len(paths) == 1:
        p = paths[0]
        return [f"{p.parent.name}/{p.name}" if p.name != "model.pt" else p.parent.name or p.name]
    import os

    common = Path(os.path.commonpath([str(p.parent) for p in paths]))
    labels = []
    for p in paths:
        rel = p.parent.relative_to(common) if p.parent != common else Path()
        label = str(rel) if p.name == "model.pt" else str(rel / p.name)
        labels.append(label if label not in ("", ".") else p.name)
    return labels


# -- scenarios ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Scenario:
    """A lead-vehicle scenario the page offers: ``key`` (the picker's value), ``label``, and how to build it."""

    key: str
    label: str
    build: Callable[[float], LeadProfile]  # dt [s] -> profile
    event: Event | None = None  # the recorded event, whose driver's history gives the style


SYNTHETIC_SCENARIOS: tuple[Scenario, ...] = (
    Scenario(
        "sine",
        "Sine wave: 20 ± 3 m/s, period 20 s",
        lambda dt: make_profile("sine", dt, mean=20.0, amplitude=3.0, period_s=20.0, duration_s=DURATION_S),
    ),
    Scenario(
        "stop_and_go",
        "Stop-and-go: 15 m/s to a stop and back",
        lambda dt: make_profile("stop_and_go", dt, duration_s=DURATION_S),
    ),
    Scenario(
        "emergency_brake",
        "Emergency brake: 30 m/s, -8 m/s² to a stop at 10 s",
        lambda dt: make_profile("emergency_brake", dt),
    ),
    Scenario(
        "cut_in",
        "Cut-in at 10 s: gap halves, new leader 2 m/s slower",
        lambda dt: make_profile("cut_in", dt),
    ),
)


def event_scenarios(events: Sequence[Event]) -> list[Scenario]:
    """One scenario per recorded event: its leader's speed, resampled to the model's rate, first 60 s."""

    def builder(event: Event) -> Callable[[float], LeadProfile]:
        return lambda dt: truncate(from_event(event, dt), DURATION_S)

    return [
        Scenario(f"event:{i}", f"Recorded: {e.event_id} ({e.duration:.0f} s)", builder(e), e)
        for i, e in enumerate(events)
    ]


def event_history(event: Event, dt: float, steps: int) -> np.ndarray:
    """The recorded driver's first ``steps`` samples at ``dt`` [s] (fewer if the event is shorter), (H, 4) raw
    ``[gap, v_leader, v_follower, dv]`` (Feature order) linearly resampled from the event's own rate: the history
    :meth:`~editfollower.control.follower.Follower.reset` estimates the driver's style from."""
    t_event = np.arange(len(event.gap)) * event.dt
    t = np.arange(min(steps, int(t_event[-1] / dt + 1e-9) + 1)) * dt
    gap, v_follower, v_leader = (np.interp(t, t_event, x) for x in (event.gap, event.v_follower, event.v_leader))
    return np.stack([gap, v_leader, v_follower, v_leader - v_follower], axis=-1)


def truncate(profile: LeadProfile, duration_s: float) -> LeadProfile:
    """The first ``duration_s`` [s] of ``profile`` (the whole profile if shorter)."""
    n = max(2, round(duration_s / profile.dt))
    if profile.n_steps <= n:
        return profile
    return LeadProfile(f"{profile.name} (first {duration_s:g} s)", profile.dt, profile.speed[:n], profile.gap_scale[:n])


# -- one follower's run -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Trace:
    """One follower's recorded run, T steps at ``dt``.

    Attributes:
        factor: requested psi as a factor of the driver's style (:meth:`Explorer.style`; None: baseline).
        psi: absolute psi, raw units (None: baseline).
        lead_speed: (T,) the leader's speed [m/s]. speed: (T,) the follower's speed [m/s]. gap: (T,) [m] (NaN
        after a crash). acceleration, command: (T,) [m/s^2]. intervened, collided: (T,) bool.
        interventions: safety-filter constraint -> steps it was applied.
    """

    factor: float | None
    psi: float | None
    dt: float
    lead_speed: np.ndarray
    speed: np.ndarray
    gap: np.ndarray
    acceleration: np.ndarray
    command: np.ndarray
    intervened: np.ndarray
    collided: np.ndarray
    interventions: dict[str, int] = field(default_factory=dict)

    @property
    def time_gap(self) -> np.ndarray:
        """(T,) time gap [s], :func:`editfollower.core.definitions.time_gap` of gap and speed (NaN where not moving)."""
        return time_gap(self.gap, self.speed)

    @property
    def time_s(self) -> np.ndarray:
        """(T,) [s], 0 at the end of the warm-up."""
        return np.arange(len(self.gap)) * self.dt


def traces_of(result: SimResult) -> list[Trace]:
    """The runs of ``result`` one vehicle each (independent followers, platoon size 1)."""
    out = []
    for i in range(result.n_vehicles):
        factor, psi = float(result.psi_factor[i]), float(result.psi[i])
        out.append(
            Trace(
                factor=None if math.isnan(factor) else factor,
                psi=None if math.isnan(psi) else psi,
                dt=result.dt,
                lead_speed=result.lead_speed[i],
                speed=result.speed[i],
                gap=result.gap[i],
                acceleration=result.acceleration[i],
                command=result.command[i],
                intervened=result.intervened[i],
                collided=result.collided[i],
                interventions={name: int(count[i]) for name, count in result.interventions.items()},
            )
        )
    return out


def min_ttc(trace: Trace) -> float:
    """Smallest :func:`~editfollower.evaluation.metrics.time_to_collision` [s] of a run (capped at :data:`TTC_CAP_S`);
    0 after
    a crash."""
    if trace.collided.any():
        return 0.0
    as_tensor = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64))  # noqa: E731
    ttc = time_to_collision(as_tensor(trace.gap), as_tensor(trace.speed), as_tensor(trace.lead_speed)).numpy()
    ttc = ttc[np.isfinite(ttc)]
    return float(ttc.min()) if ttc.size else TTC_CAP_S


def trace_summary(trace: Trace) -> dict[str, Any]:
    """The page's numbers for one run: mean and min time gap [s] (:attr:`Trace.time_gap`: moving samples only),
    min gap [m], min TTC [s], safety-filter interventions (steps, total and per constraint), collision."""
    time_gaps = trace.time_gap
    time_gaps = time_gaps[np.isfinite(time_gaps)]
    gaps = trace.gap[np.isfinite(trace.gap)]
    return {
        "factor": trace.factor,
        "psi": trace.psi,
        "mean_time_gap_s": float(time_gaps.mean()) if time_gaps.size else None,
        "min_time_gap_s": float(time_gaps.min()) if time_gaps.size else None,
        "mean_gap_m": float(gaps.mean()) if gaps.size else None,
        "min_gap_m": float(gaps.min()) if gaps.size else None,
        "min_ttc_s": min_ttc(trace),
        "interventions": int(sum(trace.interventions.values())),
        "interventions_by_constraint": dict(trace.interventions),
        "collided": bool(trace.collided.any()),
    }


def trajectory_frame(traces: Sequence[tuple[str, Trace]]) -> pd.DataFrame:
    """Runs as one long table (one row per run x step), for the CSV download; ``traces`` are (run label, run)."""
    frames = []
    for label, t in traces:
        frames.append(
            pd.DataFrame(
                {
                    "run": label,
                    "psi": np.nan if t.psi is None else t.psi,
                    "psi_factor": np.nan if t.factor is None else t.factor,
                    "time_s": np.round(t.time_s, 6),
                    "lead_speed_mps": t.lead_speed,
                    "speed_mps": t.speed,
                    "gap_m": t.gap,
                    "time_gap_s": t.time_gap,
                    "acceleration_mps2": t.acceleration,
                    "command_mps2": t.command,
                    "filter_intervened": t.intervened,
                    "collided": t.collided,
                }
            )
        )
    return pd.concat(frames, ignore_index=True)


# -- models and the cache -----------------------------------------------------------------------------------------


@dataclass
class LoadedModel:
    """A checkpoint ready to drive: its follower (stateful: use it under ``lock``) and what the page shows."""

    path: Path
    follower: Follower
    name: str
    metric: str | None
    unit: str
    psi_median: float | None
    lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def conditioned(self) -> bool:
        """Has a discourtesy knob (an ``Edit_`` model)."""
        return self.metric is not None


def factor_key(factor: float | None) -> float | None:
    """Cache key of a factor (rounded to 1e-6, so 0.1 + 0.2 and 0.3 meet)."""
    return None if factor is None else round(float(factor), 6)


@dataclass(frozen=True)
class Style:
    """The driver's style a slider factor multiplies: ``psi`` [raw units], ``source`` (the page's name for it:
    ``"the training median"`` or ``"the recorded driver's style"``) and ``why`` (a sentence saying why that one)."""

    psi: float
    source: str
    why: str


def check_psi(psi: Any, style_psi: float, unit: str, style_name: str = "the training median") -> float:
    """The factor of the style ``style_psi`` [metric units] for a typed absolute psi, or a readable error.

    Raises:
        EditFollowerError: not a number, or outside FACTOR_MIN..FACTOR_MAX times the style (``style_name``: how
        the message names it).
    """
    try:
        value = float(psi)
    except (TypeError, ValueError):
        raise EditFollowerError(f"enter psi as a number (in {unit})") from None
    low, high = FACTOR_MIN * style_psi, FACTOR_MAX * style_psi
    if not (math.isfinite(value) and low - 1e-12 <= value <= high + 1e-12):
        raise EditFollowerError(
            f"psi {psi} {unit} is out of range: enter a value from {low:.4g} to {high:.4g} {unit} "
            f"({FACTOR_MIN:g} to {FACTOR_MAX:g} × {style_name} {style_psi:.4g} {unit})"
        )
    return value / style_psi


def check_time_gap(seconds: Any, style_psi: float, style_name: str = "the training median") -> float:
    """The factor of the headway style ``style_psi`` [1/s] for a typed time gap [s] (psi = 1 / time gap), or a
    readable error.

    Raises:
        EditFollowerError: not a number, or a psi outside FACTOR_MIN..FACTOR_MAX times the style.
    """
    try:
        value = float(seconds)
    except (TypeError, ValueError):
        raise EditFollowerError("enter the time gap as a number of seconds") from None
    low, high = 1.0 / (FACTOR_MAX * style_psi), 1.0 / (FACTOR_MIN * style_psi)
    if not (math.isfinite(value) and value > 0 and low * (1 - 1e-9) <= value <= high * (1 + 1e-9)):
        raise EditFollowerError(
            f"time gap {seconds} s is out of range: enter a value from {low:.3g} to {high:.3g} s "
            f"(ψ {FACTOR_MIN:g} to {FACTOR_MAX:g} × {style_name} {style_psi:.4g} 1/s)"
        )
    return 1.0 / (value * style_psi)


class Explorer:
    """Models, scenarios and cached runs behind the page; safe to call from the server's threads.

    Args:
        checkpoints: checkpoint paths, loaded on first use (a missing or corrupt one raises then, naming it).
        events: recorded events offered as scenarios.
        warmup_s: warm-up before each run [s]. safety: the follower's safety filter (None: off).
    """

    def __init__(
        self,
        checkpoints: Sequence[str | Path],
        events: Sequence[Event] = (),
        *,
        warmup_s: float = WARMUP_S,
        safety: SafetyConfig | None = DEFAULT_SAFETY,
    ) -> None:
        self.checkpoints = [Path(p) for p in checkpoints]
        self.labels = checkpoint_labels(self.checkpoints) if self.checkpoints else []
        self.scenarios: dict[str, Scenario] = {s.key: s for s in (*SYNTHETIC_SCENARIOS, *event_scenarios(events))}
        self.warmup_s = float(warmup_s)
        self.safety = safety
        self._models: dict[int, LoadedModel] = {}
        self._grids: OrderedDict[tuple[int, str], dict[float | None, Trace]] = OrderedDict()
        self._singles: OrderedDict[tuple[int, str, float | None], Trace] = OrderedDict()
        self._styles: dict[tuple[int, str], Style] = {}
        self._lock = threading.Lock()  # guards the dictionaries and model loading

    def model(self, index: int) -> LoadedModel:
        """The model of checkpoint ``index`` (loaded once).

        Raises:
            EditFollowerError: no such index, or the file is missing, corrupt or not a checkpoint.
        """
        with self._lock:
            if index in self._models:
                return self._models[index]
            if not 0 <= index < len(self.checkpoints):
                raise EditFollowerError(f"no model number {index}: {len(self.checkpoints)} checkpoint(s) loaded")
            path = self.checkpoints[index]
            checkpoint = load_checkpoint(path)
            follower = Follower.load(checkpoint, safety=self.safety)
            metric = follower.metric
            loaded = LoadedModel(
                path=path,
                follower=follower,
                name=follower.name,
                metric=metric,
                unit=UNITS.get(metric, "-") if metric else "",
                psi_median=follower.psi_median,
            )
            self._models[index] = loaded
            return loaded

    def profile(self, key: str, dt: float) -> LeadProfile:
        """The lead profile of scenario ``key`` at step ``dt`` [s]."""
        if key not in self.scenarios:
            raise EditFollowerError(f"unknown scenario {key!r}")
        return self.scenarios[key].build(dt)

    def style(self, index: int, key: str) -> Style | None:
        """The driver's style of model ``index`` in scenario ``key`` (None for a baseline): estimated once from a
        recorded event's history for a model trained with ``anchor="history"``, else the training median."""
        model = self.model(index)
        if not model.conditioned:
            return None
        assert model.psi_median is not None
        if key not in self.scenarios:
            raise EditFollowerError(f"unknown scenario {key!r}")
        with self._lock:
            if (index, key) in self._styles:
                return self._styles[(index, key)]
        event, follower = self.scenarios[key].event, model.follower
        median = "the training median"
        if event is None:
            style = Style(model.psi_median, median, "a synthetic scenario has no recorded driver: the training median")
        elif follower.anchor != "history":
            style = Style(model.psi_median, median, "this model's requests were anchored on the recorded psi")
        else:
            with model.lock:
                follower.reset()  # forget the last run's per-vehicle request: the style is of one vehicle
                follower.set_discourtesy(factor=1.0)
                try:
                    follower.reset(event_history(event, follower.dt, follower.history_steps))
                    why = "estimated from this event's recorded history (the driver's own first seconds)"
                    style = Style(float(follower.style_psi[0]), "the recorded driver's style", why)
                except ObservationError as error:  # a recorded value the follower refuses: say so, use the median
                    style = Style(model.psi_median, median, f"this event's history is unusable ({error})")
                follower.reset()
        with self._lock:
            self._styles[(index, key)] = style
        return style

    def _run(self, model: LoadedModel, key: str, factors: Sequence[float] | None, style: Style | None) -> list[Trace]:
        """Runs of ``model`` behind scenario ``key`` at ``factors`` x ``style`` (None: the baseline's one run), each
        trace's factor that of the style; the caller holds ``model.lock``."""
        profile = self.profile(key, model.follower.dt)
        if factors is None or style is None or model.psi_median is None:
            return traces_of(simulate(model.follower, profile, warmup_s=self.warmup_s))
        scale = style.psi / model.psi_median  # simulate takes factors of the training median
        result = simulate(model.follower, profile, factors=[f * scale for f in factors], warmup_s=self.warmup_s)
        return [replace(t, factor=float(f)) for t, f in zip(traces_of(result), factors, strict=True)]

    def _grid(self, index: int, key: str) -> dict[float | None, Trace]:
        """Every slider position of (model, scenario), simulated in one batch (None-keyed for a baseline)."""
        with self._lock:
            if (index, key) in self._grids:
                self._grids.move_to_end((index, key))
                return self._grids[(index, key)]
        model = self.model(index)
        style = self.style(index, key)
        with model.lock:
            with self._lock:  # another thread may have built it while this one waited
                if (index, key) in self._grids:
                    return self._grids[(index, key)]
            factors = list(SLIDER_FACTORS) if model.conditioned else None
            traces = self._run(model, key, factors, style)
        grid = {factor_key(t.factor): t for t in traces}
        with self._lock:
            self._grids[(index, key)] = grid
            while len(self._grids) > GRID_CACHE_SIZE:
                self._grids.popitem(last=False)
        return grid

    def trace(self, index: int, key: str, factor: float | None) -> Trace:
        """The run of model ``index`` behind scenario ``key`` at ``factor`` x the driver's style (:meth:`style`;
        None: the baseline's only run). Slider positions come from the batched grid; other factors are simulated
        alone."""
        grid = self._grid(index, key)
        model = self.model(index)
        if not model.conditioned:
            return grid[None]
        if factor is None:
            raise EditFollowerError(f"{model.name} has a discourtesy knob: give a psi factor")
        wanted = factor_key(factor)
        if wanted in grid:
            return grid[wanted]
        cache_key = (index, key, wanted)
        with self._lock:
            if cache_key in self._singles:
                return self._singles[cache_key]
        style = self.style(index, key)
        with model.lock:
            trace = self._run(model, key, [float(factor)], style)[0]
        with self._lock:
            self._singles[cache_key] = trace
            while len(self._singles) > SINGLE_CACHE_SIZE:
                self._singles.popitem(last=False)
        return trace

    def references(self, index: int, key: str) -> list[Trace]:
        """The 0.5x and 1.5x the driver's style runs (none for a baseline)."""
        if not self.model(index).conditioned:
            return []
        return [self.trace(index, key, f) for f in REFERENCE_FACTORS]
