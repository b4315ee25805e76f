"""The train / validation / test split: by event, seeded, grouped, stable.

Events are grouped by (source, recording, follower): one driver in one recording never lands in two splits,
so a model is never tested on a driver it was trained on in the same session (the 61 FHWA HV events come from
only 40 such groups). Each group's split follows from a hash of the seed and the group key alone, so adding
events to another recording never moves an existing event to another split, and the same seed gives the same
split on every machine. The fractions hold in expectation over groups; on small data the realised fractions
vary (``split_counts`` reports them).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

from editfollower.core.types import Event

SPLITS: tuple[str, ...] = ("train", "val", "test")
FRACTIONS: tuple[float, float, float] = (0.70, 0.15, 0.15)


def group_uniform(group: tuple[str, ...], seed: int) -> float:
    """A number in [0, 1) fixed by ``seed`` and ``group``: BLAKE2b, the same on every machine and run."""
    digest = hashlib.blake2b("\x1f".join((str(seed), *group)).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big") / 2**64


def assign_splits(events: Sequence[Event], seed: int = 0, fractions: Sequence[float] = FRACTIONS) -> list[str]:
    """The split name (``"train"``, ``"val"`` or ``"test"``) of each event, in order."""
    if len(fractions) != 3 or min(fractions) < 0 or abs(sum(fractions) - 1.0) > 1e-9:
        raise ValueError(f"split fractions must be three non-negative numbers summing to 1, got {fractions}")
    edges = (fractions[0], fractions[0] + fractions[1])
    names = []
    for event in events:
        u = group_uniform(event.group, seed)
        names.append(SPLITS[0] if u < edges[0] else SPLITS[1] if u < edges[1] else SPLITS[2])
    return names


def split_events(
    events: Sequence[Event], seed: int = 0, fractions: Sequence[float] = FRACTIONS
) -> dict[str, list[Event]]:
    """Events by split name, each list in the input order."""
    out: dict[str, list[Event]] = {name: [] for name in SPLITS}
    for event, name in zip(events, assign_splits(events, seed, fractions), strict=True):
        out[name].append(event)
    return out


def split_counts(events: Sequence[Event], seed: int = 0) -> dict[str, tuple[int, int]]:
    """(events, groups) per split."""
    parts = split_events(events, seed)
    return {name: (len(part), len({e.group for e in part})) for name, part in parts.items()}
