"""Events -> the fixed-rate arrays models and labels work on.

Events are stored at their native rate; everything downstream works at ``hz`` (default 10 Hz) so models and
hyperparameters carry across datasets (docs/design.md, "Resampling"). The window is the first ``history_s +
horizon_s`` seconds of an event: 4 s of history and an 11 s horizon, TransFollower's protocol.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from editfollower.config import ANCHORS, HISTORY_S, HORIZON_S, HZ  # the window's one definition, torch-free
from editfollower.core.discourtesy import METRICS, MODES, discourtesy, history_psi
from editfollower.core.errors import DataError
from editfollower.core.types import Event

ARRAYS = ("gap", "v_follower", "v_leader", "a_follower", "a_leader")


def resample(event: Event, hz: float = HZ) -> Event:
    """``event`` sampled at ``hz`` by linear interpolation in time (unchanged if it is already at that rate).

    Speeds and gaps of road vehicles are smooth at these rates, so linear interpolation of the native samples
    (25 Hz HighD to 10 Hz, say) is enough; the new samples start at the event's first sample.
    """
    dt = 1.0 / hz
    if math.isclose(event.dt, dt, rel_tol=1e-9):
        return event
    t_native = np.arange(event.n_samples) * event.dt
    n_new = math.floor(t_native[-1] / dt + 1e-9) + 1
    t_new = np.arange(n_new) * dt
    arrays = {name: np.interp(t_new, t_native, getattr(event, name)) for name in ARRAYS}
    return dataclasses.replace(event, dt=dt, **arrays)


@dataclass(frozen=True)
class WindowBatch:
    """Windows cut from events, ready for the closed loop; N windows, H history and F horizon steps.

    Attributes:
        history: (N, H, 4) recorded ``[gap, v_leader, v_follower, dv]`` (Feature order), raw SI units.
        leader_speed: (N, F) recorded leader speed over the horizon [m/s].
        speed: (N, F) recorded follower speed over the horizon [m/s] (the target).
        gap: (N, F) recorded gap over the horizon [m] (the target).
        mask: (N, F) bool, False at padding (an event shorter than history + horizon).
        psi: metric -> (N,) discourtesy of the recorded horizon, raw units.
        event_index: (N,) index of each window's event in the list it was cut from.
        start: (N,) first sample of each window within its (resampled) event.
        dt: step [s].
    """

    history: torch.Tensor
    leader_speed: torch.Tensor
    speed: torch.Tensor
    gap: torch.Tensor
    mask: torch.Tensor
    psi: dict[str, torch.Tensor]
    event_index: torch.Tensor
    start: torch.Tensor
    dt: float

    def __len__(self) -> int:
        return self.history.shape[0]

    def map(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> WindowBatch:
        """A new batch with ``fn`` applied to every tensor (psi included); ``dt`` is kept."""
        tensors = {f.name: fn(getattr(self, f.name)) for f in dataclasses.fields(self) if f.name not in ("psi", "dt")}
        return WindowBatch(**tensors, psi={k: fn(v) for k, v in self.psi.items()}, dt=self.dt)

    def select(self, index: torch.Tensor | slice) -> WindowBatch:
        """The windows at ``index`` (a LongTensor or a slice), as a new batch."""
        return self.map(lambda x: x[index])

    def to(self, device: torch.device | str) -> WindowBatch:
        """The same batch on ``device``."""
        return self.map(lambda x: x.to(device))


def window_starts(n_samples: int, history: int, horizon: int, stride: int | None) -> list[int]:
    """First samples of the windows of an event: only 0 without a stride (the evaluation window), else every
    ``stride`` samples while a full window fits. An event too short for history + 2 horizon steps has none."""
    if n_samples < history + 2:
        return []
    if stride is None:
        return [0]
    last = max(n_samples - history - horizon, 0)
    return list(range(0, last + 1, stride))


def make_windows(
    events: Sequence[Event],
    *,
    hz: float = HZ,
    history_s: float = HISTORY_S,
    horizon_s: float = HORIZON_S,
    stride_s: float | None = None,
    metrics: Sequence[str] = METRICS,
    mode: str = "magnitude",
    smooth: int = 1,
    dtype: torch.dtype = torch.float32,
) -> WindowBatch:
    """Cut ``events`` into windows at ``hz``.

    Args:
        events: the events (any rate; resampled to ``hz``).
        hz: model rate [1/s].
        history_s, horizon_s: window lengths [s] (4 s and 11 s by default).
        stride_s: None for one window per event, its first ``history_s + horizon_s`` seconds (evaluation);
            a stride [s] to add every window that fits (training).
        metrics: the psi metrics to label each window with (on its recorded horizon).
        mode, smooth: passed to :func:`~editfollower.core.discourtesy.discourtesy`.
        dtype: floating dtype of the tensors.

    Returns:
        The windows; an event shorter than the window keeps a padded, masked horizon.
    """
    history = round(history_s * hz)
    horizon = round(horizon_s * hz)
    stride = None if stride_s is None else max(1, round(stride_s * hz))
    rows_history, rows_leader, rows_speed, rows_gap, rows_mask, index, starts = [], [], [], [], [], [], []
    for i, event in enumerate(events):
        event = resample(event, hz)
        state = np.stack([event.gap, event.v_leader, event.v_follower, event.dv], axis=-1)  # (T, 4)
        for start in window_starts(event.n_samples, history, horizon, stride):
            stop = min(start + history + horizon, event.n_samples)
            k = stop - start - history  # horizon samples present
            pad = horizon - k
            rows_history.append(state[start : start + history])
            rows_leader.append(np.pad(event.v_leader[start + history : stop], (0, pad), mode="edge"))
            rows_speed.append(np.pad(event.v_follower[start + history : stop], (0, pad), mode="edge"))
            rows_gap.append(np.pad(event.gap[start + history : stop], (0, pad), mode="edge"))
            rows_mask.append(np.arange(horizon) < k)
            index.append(i)
            starts.append(start)
    if not index:
        # a DataError (a ValueError) so that every verb reports it as the data's problem, without a traceback
        longest = max((e.n_samples * e.dt for e in events), default=0.0)
        raise DataError(
            f"no event is long enough for a window of {history_s:g} s history at {hz:g} Hz (the longest of "
            f"{len(events)} event(s) lasts {longest:g} s): use longer events or a shorter --history-s"
        )
    as_tensor = lambda rows: torch.as_tensor(np.stack(rows), dtype=dtype)  # noqa: E731
    speed, gap = as_tensor(rows_speed), as_tensor(rows_gap)
    mask = torch.as_tensor(np.stack(rows_mask))
    with torch.no_grad():
        psi = {
            metric: discourtesy(
                speed.double(), 1.0 / hz, metric, gap=gap.double(), mask=mask, mode=mode, smooth=smooth
            ).to(dtype)
            for metric in metrics
        }
    return WindowBatch(
        history=as_tensor(rows_history),
        leader_speed=as_tensor(rows_leader),
        speed=speed,
        gap=gap,
        mask=mask,
        psi=psi,
        event_index=torch.as_tensor(index, dtype=torch.long),
        start=torch.as_tensor(starts, dtype=torch.long),
        dt=1.0 / hz,
    )


#: Fewest (history psi, horizon psi) training pairs a calibration is fitted on; with fewer it is the identity.
MIN_CALIBRATION_PAIRS = 10
CALIBRATION_SCALES = ("log", "linear")


@dataclass(frozen=True)
class PsiCalibration:
    """The map from the psi of a window's history to the psi of its horizon, one per metric, fitted on the
    training split (docs/design.md, "Leak-free comparison").

    psi over the 4 s history is not distributed as psi over the 11 s horizon: a speed, acceleration or jerk ratio
    over a short stretch is systematically smaller or larger than over a long one. The map is the least-squares
    line of log horizon psi on log history psi (``scale="log"``), so the calibrated value is the conditional
    geometric mean of the horizon's psi given the history's, in the model's own (log) units. A model trained to
    reproduce the recording when asked for that value then behaves, on average, with the psi it is asked for,
    and an absolute request (a time gap an ACC user sets) keeps its meaning. Matching quantiles instead would give
    a noisy history estimate the full spread of the horizon's psi, and a model asked for an extreme value would
    behave more mildly than asked. ``scale="linear"`` fits raw psi, for metrics whose training psi is not always
    positive (paper-mode labels). The slope is kept >= 0, so that a larger history psi never gives a smaller
    anchor.

    Attributes:
        scale: ``log`` or ``linear``. intercept, slope: the line (log psi or raw psi units).
        pairs: training windows fitted on; 0 for the identity (too few pairs, or a checkpoint older than the map).
    """

    scale: str = "log"
    intercept: float = 0.0
    slope: float = 1.0
    pairs: int = 0

    def __post_init__(self) -> None:
        if self.scale not in CALIBRATION_SCALES:
            raise ValueError(f"psi calibration scale must be one of {CALIBRATION_SCALES}, got {self.scale!r}")

    def apply(self, psi: torch.Tensor) -> torch.Tensor:
        """Calibrated psi (raw units) of history psi (B,) (raw units, positive for ``log``); NaN stays NaN."""
        if self.intercept == 0.0 and self.slope == 1.0:
            return psi  # the identity, exactly (exp(log(x)) is not always x)
        if self.scale == "log":
            return torch.exp(self.intercept + self.slope * torch.log(psi))
        return self.intercept + self.slope * psi

    @classmethod
    def fit(cls, history: torch.Tensor, horizon: torch.Tensor) -> PsiCalibration:
        """The least-squares map from history psi (N,) (NaN where undefined) to horizon psi (N,), raw units."""
        history, horizon = history.double(), horizon.double()
        valid = torch.isfinite(history) & torch.isfinite(horizon)
        scale = "log" if bool((horizon[valid] > 0).all()) else "linear"
        x, y = history[valid], horizon[valid]
        if scale == "log":
            x, y = x.log(), y.log()
        n = int(valid.sum())
        if n < MIN_CALIBRATION_PAIRS or not float(x.var()) > 1e-12:
            return cls()
        slope = max(float(((x - x.mean()) * (y - y.mean())).mean() / ((x - x.mean()) ** 2).mean()), 0.0)
        return cls(scale=scale, intercept=float(y.mean() - slope * x.mean()), slope=slope, pairs=n)


@dataclass(frozen=True)
class Normalization:
    """Standardization statistics from the training split, stored with every model.

    Attributes:
        state_mean, state_std: (4,) per Feature column of the history (raw SI units).
        psi_mean, psi_std, psi_median: metric -> statistics of the training windows' psi (raw units); the
            median is the leak-free request (an Edit_ model asked for the typical driver) and the anchor where a
            history gives no psi.
        psi_log_mean, psi_log_std: metric -> statistics of log psi (psi > 0 only; NaN where psi can be <= 0).
        psi_calibration: metric -> :class:`PsiCalibration` of history psi onto horizon psi; None in a checkpoint
            older than the calibration (then the identity map, see :meth:`calibration`).
        psi_dt, psi_mode, psi_smooth: the sample period [s] and psi options that history psi and its calibration
            were computed with (:meth:`observed_psi`); ``psi_dt`` is None in statistics older than them.
    """

    state_mean: tuple[float, ...]
    state_std: tuple[float, ...]
    psi_mean: dict[str, float]
    psi_std: dict[str, float]
    psi_median: dict[str, float]
    psi_log_mean: dict[str, float]
    psi_log_std: dict[str, float]
    psi_calibration: dict[str, PsiCalibration] | None = None
    psi_dt: float | None = None
    psi_mode: str = "magnitude"
    psi_smooth: int = 1

    @classmethod
    def fit(cls, windows: WindowBatch, mode: str = "magnitude", smooth: int = 1) -> Normalization:
        """Statistics of ``windows`` (pass the training windows only); ``mode`` and ``smooth`` are the psi options
        the windows were labelled with, used for the psi of their histories (the calibration)."""
        flat = windows.history.reshape(-1, windows.history.shape[-1]).double()
        std = flat.std(0).clamp_min(1e-6)
        calibration = {
            k: PsiCalibration.fit(history_psi(windows.history, windows.dt, k, mode=mode, smooth=smooth), v)
            for k, v in windows.psi.items()
        }
        return cls(
            state_mean=tuple(flat.mean(0).tolist()),
            state_std=tuple(std.tolist()),
            psi_mean={k: float(v.double().mean()) for k, v in windows.psi.items()},
            psi_std={k: float(v.double().std().clamp_min(1e-6)) for k, v in windows.psi.items()},
            psi_median={k: float(v.double().median()) for k, v in windows.psi.items()},
            psi_log_mean={k: _log_stats(v)[0] for k, v in windows.psi.items()},
            psi_log_std={k: _log_stats(v)[1] for k, v in windows.psi.items()},
            psi_calibration=calibration,
            psi_dt=float(windows.dt),
            psi_mode=mode,
            psi_smooth=int(smooth),
        )

    def calibration(self, metric: str) -> PsiCalibration:
        """The calibration of ``metric`` (the identity where none was fitted)."""
        return (self.psi_calibration or {}).get(metric, PsiCalibration())

    def anchor_psi(
        self, history: torch.Tensor, dt: float, metric: str, *, mode: str = "magnitude", smooth: int = 1
    ) -> torch.Tensor:
        """The leak-free request of each window: the calibrated psi of its history, the training median where the
        history gives none. Computed from the history alone, so no horizon number can reach it.

        Args:
            history: (B, H, 4) raw ``[gap, v_leader, v_follower, dv]`` (Feature order), oldest first.
            dt: sample period [s]. metric, mode, smooth: the model's psi metric and the training psi options.

        Returns:
            (B,) psi in raw units, in ``history``'s dtype.
        """
        psi = self.calibration(metric).apply(history_psi(history, dt, metric, mode=mode, smooth=smooth))
        median = torch.full_like(psi, self.psi_median[metric])
        return torch.where(torch.isfinite(psi) & (psi > 0), psi, median).to(history.dtype)

    def observed_psi(self, history: torch.Tensor, metric: str) -> torch.Tensor:
        """:meth:`anchor_psi` with the sample period and psi options these statistics were fitted with: the style
        a model can observe in a history (B, H, 4) raw, oldest first -> (B,) raw psi. ValueError for statistics
        older than those options."""
        if self.psi_dt is None:
            raise ValueError("these statistics predate the stored psi options (psi_dt): fit them again")
        return self.anchor_psi(history, self.psi_dt, metric, mode=self.psi_mode, smooth=self.psi_smooth)

    def to_dict(self) -> dict:
        """JSON-friendly form (for checkpoints)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> Normalization:
        """Inverse of :meth:`to_dict`. A dict without ``psi_calibration`` (a checkpoint older than it) loads with
        the identity map, and a warning says so."""
        calibration = data.get("psi_calibration")
        if calibration is None:
            warnings.warn(
                "these statistics predate the psi calibration: history psi is used uncalibrated (identity map)",
                stacklevel=2,
            )
        return cls(
            state_mean=tuple(data["state_mean"]),
            state_std=tuple(data["state_std"]),
            psi_mean=dict(data["psi_mean"]),
            psi_std=dict(data["psi_std"]),
            psi_median=dict(data["psi_median"]),
            psi_log_mean=dict(data["psi_log_mean"]),
            psi_log_std=dict(data["psi_log_std"]),
            psi_calibration=None if calibration is None else {k: _calibration(v) for k, v in dict(calibration).items()},
            psi_dt=_psi_dt(data.get("psi_dt")),
            psi_mode=_choice(data.get("psi_mode", "magnitude"), MODES, "psi_mode"),
            psi_smooth=_psi_smooth(data.get("psi_smooth", 1)),
        )


def _choice(value: Any, allowed: Sequence[str], name: str) -> str:
    """``value`` if it is one of ``allowed`` (ValueError otherwise)."""
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(allowed)}, got {value!r}")
    return str(value)


def _psi_smooth(value: Any) -> int:
    """A stored smoothing window [samples]: an odd integer >= 1, as :func:`~editfollower.core.discourtesy.smooth_speed`
    takes it (ValueError otherwise)."""
    window = int(value)
    if window != value or window < 1 or window % 2 == 0:
        raise ValueError(f"psi_smooth must be an odd number of samples >= 1, got {value!r}")
    return window


def _psi_dt(value: Any) -> float | None:
    """A stored sample period [s]: None stays None, else a finite positive float (ValueError otherwise)."""
    if value is None:
        return None
    dt = float(value)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"psi_dt must be a positive number of seconds, got {value!r}")
    return dt


def _calibration(data: dict) -> PsiCalibration:
    """A :class:`PsiCalibration` from its dict, numbers checked (TypeError, ValueError, KeyError if malformed)."""
    return PsiCalibration(
        scale=str(data["scale"]),
        intercept=float(data["intercept"]),
        slope=float(data["slope"]),
        pairs=int(data["pairs"]),
    )


def _log_stats(psi: torch.Tensor) -> tuple[float, float]:
    """(mean, std) of log psi, or NaNs if some psi is not positive (paper-mode labels can be negative)."""
    psi = psi.double()
    if (psi <= 0).any():
        return float("nan"), float("nan")
    log = psi.log()
    return float(log.mean()), float(log.std().clamp_min(1e-6))


def request_anchor(
    model: torch.nn.Module, batch: WindowBatch, anchor: str, mode: str = "magnitude", smooth: int = 1
) -> torch.Tensor:
    """(B,) raw psi that a conditioned model's requests for ``batch`` are factors of: the calibrated history psi
    (``anchor="history"``, from ``batch.history`` alone, :meth:`Normalization.anchor_psi`) or the recorded horizon
    psi (``"recorded"``). ``model``: a conditioned model (or a DistributedDataParallel around one)."""
    if anchor not in ANCHORS:
        raise ValueError(f"unknown psi anchor {anchor!r}; choose one of {', '.join(ANCHORS)}")
    core = model.module if hasattr(model, "module") else model
    metric = core.config.metric
    if anchor == "recorded":
        return batch.psi[metric]
    return core.normalization.anchor_psi(batch.history, batch.dt, metric, mode=mode, smooth=smooth)
