"""What every loader shares: the extraction criteria, the run finder, file listing and input checks.

A loader turns raw files into per-sample arrays sorted by (follower, time), marks which samples are usable,
and calls :func:`find_runs`; each run that lasts long enough becomes one :class:`~editfollower.core.types.Event`.
Writing the segmentation once keeps every dataset's events defined the same way (docs/design.md, "Event").
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from editfollower.core.errors import DataError, NoEventsError


@dataclass(frozen=True)
class Criteria:
    """Car-following event criteria (FollowNet's, used by the paper); every one can be changed.

    An event is a maximal run of consecutive samples of one follower in which the leader id never changes and
    every criterion below holds at every sample.

    Attributes:
        min_duration: shortest event kept, as ``T * dt`` [s] (15 s at 10 Hz is 150 samples).
        min_gap: the gap must stay strictly above this [m]; 0 drops overlapping or touching boxes.
        require_valid: break runs at samples where either vehicle is not observed or not valid.
        same_lane: break runs where the follower changes lane (only where the source knows lanes).
    """

    min_duration: float = 15.0  # [s]
    min_gap: float = 0.0  # [m]
    require_valid: bool = True
    same_lane: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.min_duration) and self.min_duration > 0):
            raise ValueError(f"min_duration must be a positive number of seconds, got {self.min_duration}")
        if not math.isfinite(self.min_gap):
            raise ValueError(f"min_gap must be finite, got {self.min_gap}")

    def min_samples(self, dt: float) -> int:
        """Fewest samples an event at sample period ``dt`` [s] must have."""
        return max(1, math.ceil(self.min_duration / dt - 1e-9))

    def describe(self) -> str:
        """One line for messages: the criteria in force."""
        lanes = ", same lane" if self.same_lane else ""
        valid = ", valid samples" if self.require_valid else ""
        return f"constant leader, >= {self.min_duration:g} s, gap > {self.min_gap:g} m{valid}{lanes}"


def find_runs(
    frame: np.ndarray,
    keys: Sequence[np.ndarray],
    ok: np.ndarray,
    min_samples: int,
) -> list[tuple[int, int]]:
    """Maximal runs of consecutive usable samples with constant keys.

    Args:
        frame: (N,) integer frame index, sorted ascending within each follower; a step other than +1 breaks a
            run (a missing frame is a gap in validity).
        keys: arrays of shape (N,) that must stay constant within a run: follower id, leader id, lane...
            Rows must be sorted so that one follower's samples are contiguous.
        ok: (N,) bool, True where the sample satisfies every per-sample criterion.
        min_samples: shortest run kept.

    Returns:
        ``[(start, stop), ...]`` half-open row ranges, in row order.
    """
    frame = np.asarray(frame)
    ok = np.asarray(ok, dtype=bool)
    n = len(frame)
    if n == 0:
        return []
    change = np.zeros(n, dtype=bool)
    change[0] = True
    change[1:] |= np.diff(frame) != 1
    change[1:] |= ok[1:] != ok[:-1]
    for key in keys:
        key = np.asarray(key)
        if len(key) != n:
            raise ValueError(f"key of length {len(key)} for {n} frames")
        change[1:] |= key[1:] != key[:-1]
    starts = np.flatnonzero(change)
    stops = np.append(starts[1:], n)
    keep = ok[starts] & (stops - starts >= min_samples)
    return list(zip(starts[keep].tolist(), stops[keep].tolist(), strict=True))


def list_files(path: str | Path, patterns: Iterable[str], what: str) -> list[Path]:
    """The files to read: ``path`` itself, or every file under it matching one of ``patterns`` (sorted).

    Raises:
        DataError: the path does not exist, or a directory holds no matching file.
    """
    path = Path(path)
    if not path.exists():
        raise DataError("no such file or directory", path)
    if path.is_file():
        return [path]
    patterns = list(patterns)
    found = sorted({p for pattern in patterns for p in path.rglob(pattern) if p.is_file()})
    if not found:
        raise DataError(f"directory holds no {what} ({', '.join(patterns)})", path)
    return found


def require_columns(columns: Iterable[str], required: Iterable[str], path: str | Path) -> None:
    """Raise a :class:`DataError` naming the file and every missing column."""
    have = set(columns)
    missing = [c for c in required if c not in have]
    if missing:
        raise DataError(f"missing column(s) {', '.join(missing)}", path)


def require_finite(values: np.ndarray, column: str, path: str | Path) -> None:
    """Raise a :class:`DataError` naming the column and first row where ``values`` is NaN or infinite."""
    values = np.asarray(values, dtype=np.float64)
    bad = ~np.isfinite(values)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise DataError(f"column {column} has {int(bad.sum())} NaN or infinite value(s), first at data row {row}", path)


def require_events(events: list, path: str | Path, criteria: Criteria, hint: str = "") -> list:
    """Return ``events``, or raise :class:`NoEventsError` saying which criteria found nothing."""
    if not events:
        message = f"no car-following event satisfies the criteria ({criteria.describe()})"
        raise NoEventsError(message + (f"; {hint}" if hint else ""), path)
    return events
