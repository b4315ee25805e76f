"""``Follower``: a trained checkpoint as an ACC controller with a discourtesy knob and a safety filter.

The controller sees, at every step of the model's rate ``dt`` (1 / the training ``hz``), the gap to its leader
[m], its own speed and the leader's speed [m/s], and returns an acceleration command [m/s^2]. It drives the
model through the model's own :class:`~editfollower.core.physics.Policy` methods (``begin`` over a history, ``step``
per observation) or their inference fast path, exactly as training's closed loop does; the vehicle dynamics are not
here (the simulator uses :mod:`editfollower.core.physics`). N vehicles are controlled at once: every argument is a
scalar or an array of shape (N,), and scalars in give a scalar out.

Choices where the task left room (each also documented where it is implemented):

- **Start**: ``reset(history=None)`` begins the model at the first ``step`` from a *steady* history, H copies of
  that first observation (as if the vehicles had held that state for the whole history, H = the training
  ``history_s``); pass a recorded ``history`` to start from real context instead.
- **Long runs** (the transformer's KV cache and positions cover the history plus the decoded steps; every model
  was trained on horizons of ``horizon_s``): the follower keeps a rolling window of its last H observations and
  re-begins the model from it every ``refresh_s``. Default: never for the recurrent models that re-estimate
  their command every step (``lstm``, per-step ``lstm_idm``: their state just runs on, as in training), the
  training horizon (11 s = 110 steps) for the others (the transformer never passes its position table, and a
  per-event ``lstm_idm`` re-picks its IDM parameters from the recent past). A change of discourtesy re-begins
  the model at the next step too (psi conditions the encoder). The recurrent models are not re-begun by default
  because a re-begin swaps the decoder's state for the encoder's and the command steps there (a jerk the filter
  may have to bound); running on is smoother and saves the encoder pass of every re-begin.
- **Inference path**: a model whose class has an inference fast path
(:func:`editfollower.core.fastpath.inference_step`,
  e.g. the LSTM models' forward-only steps) is driven through it under ``torch.inference_mode`` (nothing kept for
  a backward), the step index counting the steps since the last begin; the same commands as its own ``step`` to
  float rounding (tested within 1e-5), with fewer tensor ops (``benchmarks/follower_latency.py`` times both).
  ``fused=False``, or fast paths switched off (:mod:`editfollower.core.fastpath`), drives the plain ``begin`` /
  ``step``.
- **Baselines** have no knob: ``set_discourtesy`` on one raises :class:`~editfollower.core.errors.EditFollowerError`.

The knob: the model's input is an absolute psi, so a request is either absolute (``set_discourtesy(psi=...)``;
for the headway metric also :meth:`Follower.set_time_gap`, psi = 1 / time gap) or a factor of the driver's own
style (``set_discourtesy(factor=...)``, psi = factor x :attr:`Follower.style_psi`, per vehicle):

- **The style** is estimated once, when the ACC is engaged, from the recorded history handed to
  :meth:`Follower.reset` (the driver's own last seconds): :meth:`~editfollower.data.windows.Normalization.anchor_psi`,
  the one definition training anchors its requests with (the checkpoint's calibration, its ``courtesy_mode`` and
  ``smooth``; the training median where the history gives no psi). Without a recorded history it is the training
  median. It is held afterwards, never re-estimated from the follower's rolling history: the ACC's own driving is
  not the driver's style, and a factor re-estimated from it would compound at every re-begin. A checkpoint
  trained with ``anchor="recorded"`` (or from before the anchor existed) anchored its requests on the recorded
  psi, not on the history: its style is always the training median.
- **A factor is kept as a factor** across :meth:`Follower.reset`: re-applied to the new style (the request "my
  style x 1.2" means the same for every driver); an absolute psi stays absolute (its factor is recomputed).

Safety filter (:mod:`editfollower.control.safety`: :class:`~editfollower.control.safety.SafetyFilter`, on by default,
:class:`SafetyConfig` for its numbers, re-exported here for ``from editfollower.control.follower import Follower,
SafetyConfig``): a model fault braked, acceleration and jerk bounds, then a Gipps-type safe speed, applied to the
model's command; from a safe state behind a leader braking within ``leader_max_braking`` the gap never falls below
``standstill_gap``, whatever the model commands. The filter counts its interventions per vehicle and constraint
(:attr:`Follower.interventions`).

Hostile input: the command is finite and within the filter's limits (``+-ACCEL_LIMIT`` with the filter off) for
every observation :meth:`Follower.step` accepts.

- **Observations** are checked before they reach the model, its rolling history or the filter
  (:mod:`editfollower.control.observations`): NaN, infinite, negative and physically implausible values (a speed above
  :data:`MAX_SPEED`, a gap above :data:`MAX_GAP`) raise :class:`ObservationError` (a ``ValueError`` and an
  :class:`~editfollower.core.errors.EditFollowerError`) naming the vehicle and the value. A refused step leaves no
  trace: the next one gives the command it would have given without it. (No leader in range: pass the sensor's
  range as the gap and ``v_leader = v_follower``.)
- **A model fault** (a NaN or infinite command, as a non-finite recurrent state gives) is braked (the filter's
  step 0, counted as ``non_finite``) and the model re-begun, the whole batch, from its rolling history at the
  next step.
- **Weights**: NaN or infinite weights are refused at load, naming the file, and by :class:`Follower`.
- **Discourtesy requests** far outside the training range are refused, not clamped (a controller that quietly
  drives another setting than the one asked for misleads its caller): the absolute psi is checked, whatever the
  style, against :data:`FACTOR_RANGE` times the training median for a log-scale model, the median +-
  :data:`LINEAR_PSI_SPREAD` training standard deviations for a linear-scale one (the checkpoint stores the median
  and spread of the training psi, not its quantiles).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from editfollower.control.observations import (
    LIMITS,
    MAX_GAP,
    MAX_SPEED,
    ObservationError,
    as_vector,
    check_values,
    checked_history,
    renamed_speeds,
)
from editfollower.control.safety import FLOAT_TYPES, SafetyConfig, SafetyFilter
from editfollower.core import fastpath
from editfollower.core.errors import EditFollowerError
from editfollower.core.physics import ACCEL_LIMIT
from editfollower.core.types import N_STATE_FEATURES, Feature
from editfollower.data.windows import ANCHORS, HISTORY_S, HORIZON_S, HZ
from editfollower.models import CarFollowingModel, ModelConfig
from editfollower.models.checkpoint import Checkpoint, load_checkpoint, non_finite_weights

# MAX_SPEED, MAX_GAP and ObservationError are the observations module's, importable from here as they always were
__all__ = [
    "FACTOR_RANGE",
    "LINEAR_PSI_SPREAD",
    "MAX_GAP",
    "MAX_SPEED",
    "Follower",
    "ObservationError",
    "SafetyConfig",
    "default_refresh_s",
    "refresh_steps",
]

#: Discourtesy requests a log-scale model accepts, as multiples of the training median psi: two decades either
#: side (the training requests are recorded psi x 0.5 ... 1.5; the page's slider spans 0.05 ... 3).
FACTOR_RANGE = (0.01, 100.0)
#: A linear-scale model accepts psi within this many training standard deviations of the training median.
LINEAR_PSI_SPREAD = 20.0
_DEFAULT_SAFETY = SafetyConfig()  # the filter on, with its default numbers (frozen: one instance serves all)


class Follower:
    """An ACC controller: a car-following model, a discourtesy setting and a safety filter, for N vehicles.

    Build it with :meth:`load`. Each :meth:`step` takes the current gap, the follower's and the leader's speed and
    returns the command for the next ``dt`` seconds; the model's recurrent state is kept between steps.

    Attributes:
        model: the model (eval mode). dt: control period [s]. history_steps: H, the encoder history length.
        refresh_steps: steps between re-begins from the rolling history. filter: the safety filter or None.
        fused: whether the model is driven through its inference fast path
            (:func:`editfollower.core.fastpath.inference_step`) rather than its plain ``begin`` / ``step``.
        metric: the psi metric of an ``Edit_`` model (None for a baseline). psi_median: the training median
            of that metric (the style without a recorded history; None for a baseline). psi_range: (lowest,
            highest) psi request accepted, raw units (None for a baseline). name: the model's display name.
        anchor: what the model's training anchored its requests on (``"history"``: the style is estimated from
            a recorded history; ``"recorded"``: the style is the training median). courtesy_mode, smooth: the
            training psi options the style is estimated with.
    """

    def __init__(
        self,
        model: CarFollowingModel,
        *,
        dt: float = 1.0 / HZ,
        history_steps: int = round(HISTORY_S * HZ),
        refresh_steps: int = round(HORIZON_S * HZ),
        safety: SafetyConfig | None = _DEFAULT_SAFETY,
        fused: bool = True,
        anchor: str = "recorded",
        courtesy_mode: str = "magnitude",
        smooth: int = 1,
    ) -> None:
        if anchor not in ANCHORS:
            raise EditFollowerError(f"follower: unknown psi anchor {anchor!r}; choose one of {', '.join(ANCHORS)}")
        if not (dt > 0 and math.isfinite(dt)):
            raise EditFollowerError(f"follower: dt must be a positive number of seconds, got {dt}")
        if history_steps < 1 or refresh_steps < 1:
            raise EditFollowerError("follower: history_steps and refresh_steps must be at least 1")
        self.model = model.eval()
        self.dt = float(dt)
        self.history_steps = int(history_steps)
        self.refresh_steps = int(min(refresh_steps, _position_budget(model, history_steps)))
        self.filter = None if safety is None else SafetyFilter(safety, dt)
        # the model's inference fast path (the numbers of its step, fewer tensor ops), where its class has one
        self.fused = bool(fused) and fastpath.has_inference(model)
        self.name = model.config.display_name
        self.conditioned = bool(model.config.conditioned)
        self.metric = model.config.metric if self.conditioned else None
        self.psi_median = float(model.normalization.psi_median[self.metric]) if self.metric else None
        self.psi_range = _psi_range(model) if self.metric else None
        if bad := non_finite_weights(model.state_dict()):
            raise EditFollowerError(f"{self.name} has NaN or infinite weights ({', '.join(bad[:3])}); refusing it")
        self.anchor, self.courtesy_mode, self.smooth = anchor, courtesy_mode, int(smooth)
        self._psi = np.asarray(self.psi_median if self.conditioned else np.nan, dtype=np.float64)
        self._factor = np.asarray(1.0 if self.conditioned else np.nan, dtype=np.float64)
        self._style = self._psi.copy()  # () the training median, or (N,) from a recorded history
        self._style_source = "training median"
        self._factor_kept = True  # the request was a factor (kept across reset) rather than an absolute psi
        self._given_history: np.ndarray | None = None
        self.reset()

    @classmethod
    def load(
        cls,
        checkpoint: str | Path | Checkpoint,
        *,
        safety: SafetyConfig | None = _DEFAULT_SAFETY,
        refresh_s: float | None = None,
        fused: bool = True,
    ) -> Follower:
        """A follower from a checkpoint file (or a loaded :class:`~editfollower.models.checkpoint.Checkpoint`).

        Args:
            checkpoint: path of a ``.pt`` checkpoint, a loaded one, or the name of a shipped reference model
                (:mod:`editfollower.bundled.reference`): ``"default"`` is the headway knob.
            safety: the safety filter's numbers; None switches the filter off (the command is then only bounded
                by the physics' +-ACCEL_LIMIT).
            refresh_s: re-begin the model from its rolling history every ``refresh_s`` seconds; ``math.inf``
                never (the transformer is still re-begun before its position table ends). Default: never for
                ``lstm`` and per-step ``lstm_idm`` (smoother and faster, see the module docstring), the training
                horizon (``horizon_s``) for the others.
            fused: drive the model through its inference fast path when it has one (the same commands as its
                own ``step`` to float rounding, with fewer tensor ops); False: always ``step``.
        """
        ck = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint)
        windows, train = ck.run_config.windows, ck.run_config.train
        hz = windows.hz
        history = max(1, round(windows.history_s * hz))
        if refresh_s is None:
            refresh_s = default_refresh_s(ck.config, windows.horizon_s)
        if not refresh_s > 0:
            raise EditFollowerError(f"follower: refresh_s must be positive, got {refresh_s}")
        refresh = refresh_steps(refresh_s, hz)
        return cls(
            ck.model,
            dt=1.0 / hz,
            history_steps=history,
            refresh_steps=refresh,
            safety=safety,
            fused=fused,
            anchor=train.anchor,
            courtesy_mode=windows.courtesy_mode,
            smooth=windows.smooth,
        )

    # -- the knob ---------------------------------------------------------------------------------------------

    @property
    def psi(self) -> np.ndarray:
        """Requested discourtesy, raw units: () or (N,) array (NaN for a baseline)."""
        return self._psi.copy()

    @property
    def psi_factor(self) -> np.ndarray:
        """The request as a multiple of the driver's style, psi / :attr:`style_psi`: () or (N,) array (NaN for
        a baseline)."""
        return self._factor.copy()

    @property
    def style_psi(self) -> np.ndarray:
        """The driver's style, raw psi units: (N,) as estimated from the recorded history of the last
        :meth:`reset`, or the training median (a () array until N is known). NaN for a baseline."""
        if self._style.ndim == 0 and self._n is not None:
            return np.full(self._n, float(self._style))
        return self._style.copy()

    @property
    def style_source(self) -> str:
        """Where :attr:`style_psi` comes from: ``"history"`` (a recorded history given to :meth:`reset`; a vehicle
        whose history gives no psi takes the training median) or ``"training median"``."""
        return self._style_source

    def set_discourtesy(self, psi: Any = None, *, factor: Any = None) -> None:
        """Ask for discourtesy ``psi`` (absolute, raw units of the model's metric), or ``factor`` times the
        driver's style (:attr:`style_psi`, per vehicle; a factor is kept across :meth:`reset`).

        Either may be a scalar (every vehicle) or an (N,) array (one per vehicle). Takes effect at the next
        :meth:`step`, which re-begins the model from its rolling history (psi conditions the encoder too).

        Raises:
            EditFollowerError: the model is a baseline (it has no knob), both or neither argument given, a value
            that is not finite (and positive, for log-scaled psi), or an absolute psi outside :attr:`psi_range`
            (see :data:`FACTOR_RANGE`; refused rather than clamped, see the module docstring).
        """
        self._check_knob()
        if (psi is None) == (factor is None):
            raise EditFollowerError("set_discourtesy takes either psi or factor, not both and not neither")
        if factor is not None:
            factor_array = as_vector("factor", factor)
            if not (np.isfinite(factor_array).all() and (factor_array > 0).all()):
                raise EditFollowerError(f"discourtesy factor must be finite and positive, got {factor}")
            request = self._request(self._style, self._n, factor=factor_array)
        else:
            request = self._request(self._style, self._n, psi=as_vector("psi", psi))
        self._psi, self._factor = request
        self._factor_kept = factor is not None
        self._begin_due = True

    def set_time_gap(self, seconds: Any) -> None:
        """Ask a headway model for a time gap [s] (scalar or (N,)): the absolute psi ``1 / seconds`` [1/s] (the
        headway psi is the mean inverse time gap v / gap).

        Raises:
            EditFollowerError: a baseline, a model of another metric, a time gap that is not finite and positive,
            or one whose psi is outside :attr:`psi_range`.
        """
        self._check_knob()
        if self.metric != "headway":
            raise EditFollowerError(f"{self.name} follows the {self.metric} metric: a time gap needs a headway model")
        gap_s = as_vector("time gap", seconds)
        if not (np.isfinite(gap_s).all() and (gap_s > 0).all()):
            raise EditFollowerError(f"time gap must be finite and positive seconds, got {seconds}")
        self.set_discourtesy(psi=1.0 / gap_s)

    def _check_knob(self) -> None:
        """Refuse a knob request on a baseline."""
        if not self.conditioned:
            raise EditFollowerError(
                f"{self.name} is a baseline model without a discourtesy knob; use an Edit_ checkpoint"
            )

    def _request(
        self, style: np.ndarray, n: int | None, *, psi: np.ndarray | None = None, factor: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(psi, factor) of a request given as an absolute ``psi`` or a ``factor`` of ``style`` (each () or (N,)),
        checked: finite (positive for a log-scale model), within :attr:`psi_range`, and for ``n`` vehicles (None:
        N not known yet)."""
        given = factor if factor is not None else psi
        assert given is not None
        if given.ndim == 1 and style.ndim == 1 and len(given) != len(style):
            raise EditFollowerError(f"a request for {len(given)} vehicles, but the style is of {len(style)}")
        if factor is not None:
            psi = factor * style
        else:
            assert psi is not None
            with np.errstate(divide="ignore", invalid="ignore"):
                factor = psi / style
        positive = self.model.config.psi_scale == "log"
        if not np.isfinite(psi).all() or (positive and not (psi > 0).all()):
            raise EditFollowerError(
                f"requested {self.metric} psi must be finite{' and positive' if positive else ''}, got {psi}"
            )
        lo, hi = self.psi_range or (-math.inf, math.inf)
        if (outside := np.flatnonzero(((psi < lo) | (psi > hi)).reshape(-1))).size:
            i = outside[0]
            rule = f"factors {FACTOR_RANGE[0]:g} to {FACTOR_RANGE[1]:g}" if positive else f"+-{LINEAR_PSI_SPREAD:g} std"
            raise EditFollowerError(
                f"requested {self.metric} psi {np.broadcast_to(psi, np.shape(psi)).reshape(-1)[i]:g} is far outside "
                f"the training range; the follower accepts psi in [{lo:.4g}, {hi:.4g}] ({rule} of the median, the "
                f"training median {self.psi_median:g})"
            )
        if n is not None and psi.ndim == 1 and len(psi) != n:
            raise EditFollowerError(f"psi for {len(psi)} vehicles, but the follower drives {n}")
        return psi, factor

    # -- state ------------------------------------------------------------------------------------------------

    def reset(self, history: Any = None) -> None:
        """Engage the ACC: forget the recurrent state, the rolling history, the filter's state and its counts, and
        set the driver's style (:attr:`style_psi`) that a factor request multiplies.

        Args:
            history: None to begin at the first :meth:`step` from a steady history (H copies of its
                observation), the style the training median; or a recorded history of the driver's own last
                seconds, (H', 4) for one vehicle or (N, H', 4), raw ``[gap, v_leader, v_follower, dv]`` in
                Feature order, oldest first, its last row the state the first :meth:`step` observes (H' != H is
                padded at the front, first row repeated, or cut to H). The style is then estimated from it
                (:meth:`~editfollower.data.windows.Normalization.anchor_psi`; the training median for a model trained
                with ``anchor="recorded"``) and held until the next reset. A factor request is re-applied to the
                new style; an absolute psi is kept.

        Raises:
            ObservationError: a history of another shape, or with values a :meth:`step` would refuse.
            EditFollowerError: the kept request, on the new style, is outside :attr:`psi_range` or for another
                number of vehicles. Either way the follower is left as it was.
        """
        given = None if history is None else checked_history(history, self.history_steps)
        style, source = self._style_of(given)
        if self.conditioned:  # a factor is re-applied to the new style, an absolute psi stays (checked, not kept)
            kept = {"factor": self._factor} if self._factor_kept else {"psi": self._psi}
            self._psi, self._factor = self._request(style, None if given is None else len(given), **kept)
        self._style, self._style_source = style, source
        self._state: Any = None  # the fast path's step, or the model's own recurrent state
        self._stepping_fused = False
        self._n: int | None = None
        self._steps = 0  # steps since the last begin
        self._begin_due = False  # psi changed, or the model's command went non-finite: re-begin at the next step
        self._given_history = given
        if given is not None:
            self._allocate(len(given))
        if self.filter is not None and self._n is None:
            self.filter.reset(0)

    def _style_of(self, history: np.ndarray | None) -> tuple[np.ndarray, str]:
        """(style psi, its source) for a checked (N, H, 4) recorded history or None: the calibrated psi of the
        history (:meth:`~editfollower.data.windows.Normalization.anchor_psi`) for a model trained with
        ``anchor="history"``, else the training median."""
        if not self.conditioned:
            return np.asarray(np.nan), "training median"
        if history is None or self.anchor != "history":
            return np.asarray(self.psi_median, dtype=np.float64), "training median"
        psi = self.model.normalization.anchor_psi(
            torch.from_numpy(history), self.dt, self.metric, mode=self.courtesy_mode, smooth=self.smooth
        )
        return psi.numpy().astype(np.float64), "history"

    def _allocate(self, n: int) -> None:
        """Buffers for n vehicles: the observation and the rolling history, as torch tensors sharing numpy memory
        (writing a few numbers through numpy is much cheaper than through torch indexing). The history is
        time-major, (H, N, 4), so that each step writes one contiguous slot."""
        psi_n = self._psi.shape[0] if self._psi.ndim == 1 else None
        if psi_n is not None and psi_n != n:
            raise ObservationError(f"{n} vehicles observed, but psi was set for {psi_n}")
        self._n = n
        self._obs_np = np.zeros((n, N_STATE_FEATURES), dtype=np.float32)
        self._obs = torch.from_numpy(self._obs_np)
        self._hist_np = np.zeros((self.history_steps, n, N_STATE_FEATURES), dtype=np.float32)
        self._hist = torch.from_numpy(self._hist_np)
        self._ring = 0  # next slot of the rolling history (its oldest row)
        self._psi_t: torch.Tensor | None = None
        if self.filter is not None:
            self.filter.reset(n)

    @property
    def n_vehicles(self) -> int | None:
        """N, once known (after the first step or a recorded history; None before)."""
        return self._n

    @property
    def interventions(self) -> dict[str, np.ndarray]:
        """Safety-filter interventions since the last reset: constraint -> (N,) counts of steps (empty if off)."""
        if self.filter is None:
            return {}
        return {name: count.copy() for name, count in self.filter.counts.items()}

    @property
    def last_intervened(self) -> np.ndarray:
        """(N,) bool: did the filter change the last command (all False when it is off)."""
        if self.filter is None:
            return np.zeros(self._n or 0, dtype=bool)
        return self.filter.last_intervened.copy()

    # -- control ----------------------------------------------------------------------------------------------

    def step(
        self, gap: Any, v_follower: Any = None, v_leader: Any = None, *, v_ego: Any = None, v_lead: Any = None
    ) -> Any:
        """The acceleration command [m/s^2] for the next ``dt`` seconds.

        Args:
            gap: bumper-to-bumper gap to the leader [m], scalar or (N,). v_follower: the controlled vehicle's
                speed [m/s]. v_leader: its leader's speed [m/s]. v_ego, v_lead: the former names of v_follower
                and v_leader, accepted with a ``DeprecationWarning`` for one release.

        Returns:
            A float if every argument is a scalar (and N is 1), else an (N,) float64 array: the filtered command
            (the model's command bounded by +-ACCEL_LIMIT when the filter is off).

        Raises:
            ObservationError: NaN, infinite or negative values, a speed above :data:`MAX_SPEED` or a gap above
                :data:`MAX_GAP`, something that is not a number, empty arrays, or shapes that do not fit N. Nothing
                of a refused step is kept (the model, its history and the filter are as before it).
        """
        if v_follower is None or v_leader is None or v_ego is not None or v_lead is not None:
            v_follower, v_leader = renamed_speeds(v_follower, v_leader, v_ego, v_lead)
        floats = type(gap) in FLOAT_TYPES and type(v_follower) in FLOAT_TYPES and type(v_leader) in FLOAT_TYPES
        if floats and self._n in (None, 1):
            try:
                values = float(gap), float(v_follower), float(v_leader)
            except OverflowError:  # an int beyond float64: refused by name below
                pass
            else:
                return self._step_one(*values)
        gap, v_follower, v_leader, given = self._observations(gap, v_follower, v_leader)
        obs = self._obs_np
        obs[:, Feature.GAP] = gap
        obs[:, Feature.V_LEADER] = v_leader
        obs[:, Feature.V_FOLLOWER] = v_follower
        obs[:, Feature.DV] = v_leader - v_follower
        with torch.inference_mode():
            out = self._command().numpy().astype(np.float64)
        if not np.isfinite(out).all():  # a model fault: braked below, the model re-begun at the next step
            self._begin_due = True
            if self.filter is None:
                out[~np.isfinite(out)] = -ACCEL_LIMIT
        if self.filter is not None:
            out = self.filter(gap, v_follower, v_leader, out)
        else:
            out = np.clip(out, -ACCEL_LIMIT, ACCEL_LIMIT, out=out)
        return out if given is not None or self._n > 1 else float(out[0])

    def _observations(
        self, gap: Any, v_follower: Any, v_leader: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int | None]:
        """The checked observations (gap [m], v_follower, v_leader [m/s]) as float64 (N,) arrays (allocating the
        buffers at the first step), and the number of vehicles they gave (None: all scalars)."""
        gap_a = as_vector("gap", gap)
        follower_a, leader_a = as_vector("v_follower", v_follower), as_vector("v_leader", v_leader)
        if not (gap_a.ndim == follower_a.ndim == leader_a.ndim == 1 and len(gap_a) == len(follower_a) == len(leader_a)):
            try:  # scalars or mixed shapes (the simulator's (N,) arrays skip np.broadcast_arrays' cost)
                gap_a, follower_a, leader_a = np.broadcast_arrays(gap_a, follower_a, leader_a)
            except ValueError:
                shapes = f"{gap_a.shape}, {follower_a.shape}, {leader_a.shape}"
                raise ObservationError(f"gap, v_follower and v_leader shapes {shapes} do not broadcast") from None
        if gap_a.ndim and not gap_a.shape[0]:  # empty arrays broadcast to no vehicle at all
            raise ObservationError("gap, v_follower and v_leader are empty: an observation needs one vehicle or more")
        for name, array in (("gap", gap_a), ("v_follower", follower_a), ("v_leader", leader_a)):
            # two reductions, no temporaries: min is NaN (and fails >= 0) if any value is NaN
            if array.size and not (array.min() >= 0.0 and array.max() <= LIMITS[name][0]):
                check_values(name, array, *LIMITS[name])
        given = gap_a.shape[0] if gap_a.ndim else None
        if self._n is None:
            self._allocate(given or (len(self._psi) if self._psi.ndim == 1 else 1))
        elif given is not None and given != self._n:
            raise ObservationError(f"observations for {given} vehicles, but the follower drives {self._n}")
        if given is None or self._n != given:
            shape = (self._n,)
            gap_a, follower_a, leader_a = (np.broadcast_to(x, shape) for x in (gap_a, follower_a, leader_a))
        return gap_a, follower_a, leader_a, given

    def _step_one(self, gap: float, v_follower: float, v_leader: float) -> float:
        """:meth:`step` for one vehicle given plain floats: the same numbers with less per-call overhead."""
        if not (0.0 <= gap <= MAX_GAP and 0.0 <= v_follower <= MAX_SPEED and 0.0 <= v_leader <= MAX_SPEED):  # NaN too
            for name, value in (("gap", gap), ("v_follower", v_follower), ("v_leader", v_leader)):
                check_values(name, np.asarray([value]), *LIMITS[name])
        if self._n is None:
            self._allocate(len(self._psi) if self._psi.ndim == 1 else 1)
        # one write in Feature order [gap, v_leader, v_follower, dv]; dv is the float32 of the float64
        # difference, as the batched path computes it
        self._obs_np[0] = (gap, v_leader, v_follower, v_leader - v_follower)
        with torch.inference_mode():
            raw = self._command().item()
        if not math.isfinite(raw):  # a model fault: braked, the model re-begun at the next step
            self._begin_due = True
            if self.filter is None:
                return -ACCEL_LIMIT
        if self.filter is None:
            return min(max(raw, -ACCEL_LIMIT), ACCEL_LIMIT)
        return self.filter.one(gap, v_follower, v_leader, raw)

    def _command(self) -> torch.Tensor:
        """The model's (N,) command for the observation in ``self._obs``, (re-)beginning the model when due.

        Runs inside the caller's ``torch.inference_mode()`` (one context per step, nothing kept for backward).
        """
        self._record(self._obs_np)
        if self._state is None or self._steps >= self.refresh_steps or self._begin_due:
            self._begin()
        if self._stepping_fused:
            # k counts the steps since the last begin: the fast step's horizon index, 0 ... refresh_steps - 1
            command = self._state.forward(self._steps, self._obs)
        else:
            command, self._state = self.model.step(self._state, self._obs)
        self._steps += 1
        return command

    def _record(self, obs: np.ndarray) -> None:
        """Append the observation to the rolling history; at the very start, fill it (steady or recorded)."""
        if self._state is None and self._given_history is not None:
            self._hist_np[:] = self._given_history.transpose(1, 0, 2)  # its last row is this observation's state
            self._given_history = None
            self._ring = 0
        elif self._state is None:
            self._hist_np[:] = obs  # steady history: H copies of the first observation
            self._ring = 0
        else:
            self._hist_np[self._ring] = obs
            self._ring = (self._ring + 1) % self.history_steps

    def _begin(self) -> None:
        """(Re-)begin the model from the rolling history, oldest row first, with the current psi: its inference fast
        path for the next ``refresh_steps`` steps (if it has one), else its own recurrent state."""
        r = self._ring
        ordered = torch.cat([self._hist[r:], self._hist[:r]]) if r else self._hist
        history = ordered.transpose(0, 1).contiguous()  # (N, H, 4), oldest first
        if self.conditioned:
            self._psi_t = torch.from_numpy(np.broadcast_to(self._psi, (self._n,)).astype(np.float32))
        # horizon: the most steps the fast step will be asked for before the next begin (10**9 for refresh_s=inf;
        # the LSTM models' fast steps do not depend on it)
        fused = fastpath.inference_step(self.model, history, self._psi_t, self.refresh_steps) if self.fused else None
        self._stepping_fused = fused is not None  # a fast path may decline (None), as in rollout
        self._state = fused if fused is not None else self.model.begin(history, self._psi_t)
        self._steps = 0
        self._begin_due = False


def _psi_range(model: CarFollowingModel) -> tuple[float, float]:
    """(lowest, highest) psi request [raw units] a conditioned model accepts: :data:`FACTOR_RANGE` times the
    training median (log scale), or the median +- :data:`LINEAR_PSI_SPREAD` training standard deviations."""
    metric, stats, log = model.config.metric, model.normalization, model.config.psi_scale == "log"
    median, spread = float(stats.psi_median[metric]), LINEAR_PSI_SPREAD * float(stats.psi_std[metric])
    if not (math.isfinite(median) and math.isfinite(spread) and (median > 0 or not log)):
        raise EditFollowerError(f"{model.config.display_name}: training {metric} psi median {median}, spread {spread}")
    return (FACTOR_RANGE[0] * median, FACTOR_RANGE[1] * median) if log else (median - spread, median + spread)


def default_refresh_s(config: ModelConfig, horizon_s: float = HORIZON_S) -> float:
    """Seconds between re-begins that :meth:`Follower.load` picks for a model: never (``math.inf``) for ``lstm``
    and per-step ``lstm_idm``, whose state runs on as in training; the training ``horizon_s`` for the others."""
    runs_on = config.name == "lstm" or (config.name == "lstm_idm" and config.idm_per_step)
    return math.inf if runs_on else float(horizon_s)


def refresh_steps(refresh_s: float, hz: float = HZ) -> int:
    """Steps between re-begins for ``refresh_s`` seconds at ``hz`` [1/s]: at least 1; 10**9 (never) for inf."""
    return 10**9 if math.isinf(refresh_s) else max(1, round(refresh_s * hz))


def _position_budget(model: CarFollowingModel, history_steps: int) -> int:
    """Most steps the model may decode after one begin: the transformer's positional table limits it."""
    if model.config.name == "transformer":
        from editfollower.models.transformer import MAX_POSITIONS

        if history_steps >= MAX_POSITIONS:
            raise EditFollowerError(f"transformer: a history of {history_steps} steps fills its {MAX_POSITIONS}")
        return MAX_POSITIONS - history_steps
    return 10**9
