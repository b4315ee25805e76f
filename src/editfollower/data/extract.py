"""The extraction driver: a source's input -> events (:func:`extract_events`, :func:`load_events`) or a parts
directory (:func:`extract_parts`).

The driver plans the units (:mod:`editfollower.data.units`), runs them with a progress bar, one per worker
process (``engine="pool"``, the default) or as Ray tasks on this machine or a cluster (``engine="ray"``, the
``[dist]`` extra; ``RAY_ADDRESS`` names a cluster; :mod:`editfollower.data.engines`). One unit's failure never
stops the others: a :class:`DataError` (a damaged or foreign file) and any other exception (a bug, listed with its
type) become a :class:`~editfollower.data.units.Skipped` entry, as do the recognised non-data files, unless
``strict`` stops at the first problem. An input given as a URI (``file://``, ``s3://``, ``gs://``...) is listed
and read through ``pyarrow.fs`` (:mod:`editfollower.data.remote`): each unit's files are copied to a local
temporary directory for the loader and removed after.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

from tqdm.auto import tqdm

from editfollower.core.errors import DataError, MissingDependencyError
from editfollower.core.types import Event
from editfollower.data.common import Criteria, require_events
from editfollower.data.engines import ENGINES, import_ray, unit_results
from editfollower.data.remote import is_uri
from editfollower.data.sources import loader_module, loader_options
from editfollower.data.units import (
    DATA_ERROR,
    DUPLICATE,
    INTERNAL_ERROR,
    NOT_DATA,
    SET_ASIDE,
    Skipped,
    UnitResult,
    UnitTask,
    plan_units,
)


class SkippedFilesWarning(UserWarning):
    """:func:`load_events` skipped files that could not be used (the message says how many and the first why)."""


@dataclass
class Extraction:
    """What an extraction gave.

    Attributes:
        events: the events in the order of their units, then of time (empty for :func:`extract_parts`: read the
            directory with :func:`~editfollower.data.store.read_events`).
        n_events: how many events the output holds.
        units: the units of work found (files or recordings), non-data files not counted.
        skipped: the files that gave no events, non-data files first, then in the order of their units.
        resumed: units whose part a previous run had written already (:func:`extract_parts`).
    """

    events: list[Event]
    n_events: int
    units: int
    skipped: list[Skipped]
    resumed: int = 0

    @property
    def problems(self) -> list[Skipped]:
        """The skipped units that should have been data (everything but the recognised non-data files)."""
        return [s for s in self.skipped if s.kind not in SET_ASIDE]

    def summary(self) -> str:
        """One line: how many files were skipped and why, and how many non-data files were set aside."""
        problems = self.problems
        kinds = {kind: sum(s.kind == kind for s in problems) for kind in (DATA_ERROR, INTERNAL_ERROR)}
        words = ", ".join(f"{n} {kind}{'s' if n > 1 else ''}" for kind, n in kinds.items() if n)
        parts = [f"{len(problems)} of {self.units} file(s) skipped ({words})"] if problems else ["no file skipped"]
        aside = {
            NOT_DATA: "non-data file(s) set aside (README, specification sheet...)",
            DUPLICATE: "duplicate file(s) set aside (the same content as an earlier file)",
        }
        for kind, words in aside.items():
            if n := sum(s.kind == kind for s in self.skipped):
                parts.append(f"{n} {words}")
        return "; ".join(parts)


def load_events(
    source: str,
    path: str | Path,
    criteria: Criteria | None = None,
    *,
    workers: int | None = None,
    engine: str = "pool",
    progress: bool = True,
    strict: bool = False,
    **options: Any,
) -> list[Event]:
    """Extract every car-following event of ``source`` under ``path`` (see :func:`extract_events`).

    Files that could not be used are skipped with a :class:`SkippedFilesWarning`; :func:`extract_events` gives
    the list of them.
    """
    result = extract_events(
        source, path, criteria, workers=workers, engine=engine, progress=progress, strict=strict, **options
    )
    if result.problems:
        first = result.problems[0]
        warnings.warn(f"{result.summary()}; the first: {first.reason}", SkippedFilesWarning, stacklevel=2)
    return result.events


def extract_events(
    source: str,
    path: str | Path,
    criteria: Criteria | None = None,
    *,
    workers: int | None = None,
    engine: str = "pool",
    progress: bool = True,
    strict: bool = False,
    **options: Any,
) -> Extraction:
    """Extract every car-following event of ``source`` under ``path``, skipping the files that cannot be used.

    Args:
        source: a key of :data:`~editfollower.data.sources.SOURCES`.
        path: a file or a directory of the source's files, local or a URI (``file://``, ``s3://``, ``gs://``).
        criteria: extraction criteria (default: docs/design.md's, "Event").
        workers: processes (``engine="pool"``, default 1) or local Ray CPUs (default: all); one unit each.
        engine: ``"pool"`` (local processes) or ``"ray"`` (Ray tasks; ``RAY_ADDRESS`` names a cluster).
        progress: show a progress bar over the units.
        strict: stop at the first file that cannot be used, with its error.
        **options: source-specific options (see :func:`~editfollower.data.sources.loader_options`).

    Returns:
        The events, in the order of their units, then of time, and the skipped files.

    Raises:
        DataError: an unknown source, engine or option, a missing input, no event at all (``NoEventsError``, or
            the first file's error when no file could be used), two events with one id, or (``strict``) the
            first file that cannot be used.
        MissingDependencyError: the source's or the engine's extra is not installed.
    """
    criteria = criteria or Criteria()
    module = _checked_module(source, engine, options)
    tasks, ignored = plan_units(source, path, module)
    per_unit: dict[int, list[Event]] = {}

    def keep(task: UnitTask, events: list[Event]) -> None:
        per_unit[task.index] = events

    skipped = _drive(
        source, tasks, keep, criteria, options, engine=engine, workers=workers, progress=progress, strict=strict
    )
    events = [event for index in sorted(per_unit) for event in per_unit[index]]
    _require_some(len(events), skipped, len(tasks), path, criteria, module, options)
    _require_unique([event.event_id for event in events], path)
    return Extraction(events, len(events), len(tasks), ignored + skipped)


def extract_parts(
    source: str,
    path: str | Path,
    directory: str | Path,
    criteria: Criteria | None = None,
    *,
    workers: int | None = None,
    engine: str = "pool",
    progress: bool = True,
    strict: bool = False,
    metadata: dict[str, Any] | None = None,
    **options: Any,
) -> Extraction:
    """Extract into a parts directory, one Parquet part per unit, resuming where an earlier run stopped.

    Each part is written atomically as soon as its unit is done, so a run killed at any point loses at most the
    units in flight; run again, it removes the temporaries it left, extracts only the units without a part and
    ends with the same parts, byte for byte, as an uninterrupted run. A unit skipped earlier is tried again.
    Parts of units no longer in the input are removed. The directory's ``_skipped.csv`` lists the skipped files
    (see :mod:`editfollower.data.store` for the layout).

    Args:
        source, path, criteria, workers, engine, progress, strict, options: as :func:`extract_events`.
        directory: the parts directory: new, empty, or one this function wrote with the same settings.
        metadata: more JSON-serialisable facts to keep in the manifest (the command line...).

    Returns:
        Counts and skipped files; ``events`` is empty (read the directory with ``store.read_events``).

    Raises:
        DataError: as :func:`extract_events`; and a directory that cannot be written, is not a parts directory,
            or was extracted with other settings.
    """
    from editfollower.data import store  # here: the store loads pyarrow, which an import of the package need not

    criteria = criteria or Criteria()
    module = _checked_module(source, engine, options)
    directory = store.check_output(directory, parts=True)
    # an absolute input path: a rerun from another folder resumes the same directory
    identity = store.extraction_metadata(source, path if is_uri(path) else Path(path).resolve(), criteria, options)
    store.require_same_settings(directory, identity)
    store.remove_stale_part_temporaries(directory)
    tasks, ignored = plan_units(source, path, module)
    names = [store.part_name(task.key) for task in tasks]
    present = {p.name for p in store.part_files(directory)}
    for stale in present - set(names):  # a unit no longer in the input: its part would be read by pyarrow
        (directory / stale).unlink()
    base = {**(metadata or {}), **identity}
    store.write_manifest(directory, base)  # before the first part: marks the directory as a parts directory
    part_metadata = {k: v for k, v in identity.items() if k != "path"}  # parts do not depend on where input lies

    def write(task: UnitTask, events: list[Event]) -> None:
        store.write_events(directory / names[task.index], events, {**part_metadata, "unit": task.key})

    todo = [task for task, name in zip(tasks, names, strict=True) if name not in present]
    skipped = _drive(
        source,
        todo,
        write,
        criteria,
        options,
        engine=engine,
        workers=workers,
        progress=progress,
        strict=strict,
        done=len(tasks) - len(todo),
        total=len(tasks),
    )
    done = [name for name in names if (directory / name).is_file()]
    ids = [i for name in done for i in store.read_event_ids(directory / name)]
    skipped = ignored + skipped
    store.write_skipped_table(store.skipped_table_path(directory, parts=True), [s.row() for s in skipped])
    _require_some(len(ids), skipped, len(tasks), path, criteria, module, options)
    _require_unique(ids, path)
    final = {**base, "skipped": [s.row() for s in skipped]}
    store.write_manifest(directory, final, parts=done, complete=True)
    return Extraction([], len(ids), len(tasks), skipped, resumed=len(tasks) - len(todo))


# --------------------------------------------------------------------------------------------------------- driving


def _drive(
    source: str,
    tasks: Sequence[UnitTask],
    consume: Callable[[UnitTask, list[Event]], None],
    criteria: Criteria,
    options: dict[str, Any],
    *,
    engine: str,
    workers: int | None,
    progress: bool,
    strict: bool,
    done: int = 0,
    total: int | None = None,
) -> list[Skipped]:
    """Run ``tasks`` on ``engine``, hand each unit's events to ``consume`` as it finishes; the skipped files in
    unit order. ``done`` of ``total`` units were done before (the bar starts there)."""
    bar = tqdm(desc=f"extract {source}", unit="file", total=total or len(tasks), initial=done, disable=not progress)
    skipped: dict[int, Skipped] = {}
    by_index = {task.index: task for task in tasks}  # a resumed run's indices have holes
    results = unit_results(tasks, criteria, options, engine, workers)
    with bar, contextlib.closing(results):
        for result in results:
            bar.update(1)
            if result.fatal is not None:
                raise MissingDependencyError(result.fatal)
            if result.skipped is None:
                consume(by_index[result.index], result.events)
                continue
            if strict:
                _raise_strict(result)
            skipped[result.index] = result.skipped
            bar.set_postfix_str(f"{len(skipped)} skipped", refresh=False)
    return [skipped[i] for i in sorted(skipped)]


def _raise_strict(result: UnitResult) -> None:
    assert result.skipped is not None
    if result.skipped.kind == DATA_ERROR:
        raise DataError(f"{result.skipped.reason} (--strict: stopped at the first file that cannot be used)")
    raise RuntimeError(f"{result.skipped.exception}: {result.skipped.reason}\n{result.trace}")


# ---------------------------------------------------------------------------------------------------------- checks


def _checked_module(source: str, engine: str, options: dict[str, Any]) -> ModuleType:
    """The source's module, after refusing an unknown engine or option (before any file is read)."""
    if engine not in ENGINES:
        raise DataError(f"unknown engine {engine!r}; engines: {', '.join(ENGINES)}")
    module = loader_module(source)
    known = loader_options(source)
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise DataError(
            f"unknown option(s) {', '.join(unknown)} for source {source!r}; "
            f"its options are: {', '.join(known) or 'none'}"
        )
    if hasattr(module, "check_options"):  # a bad value: one error now, not one per file
        module.check_options(options)
    if engine == "ray":
        import_ray()
    return module


def _require_some(
    n_events: int,
    skipped: list[Skipped],
    units: int,
    path: str | Path,
    criteria: Criteria,
    module: ModuleType,
    options: dict[str, Any],
) -> None:
    """No event at all: the first file's error when files could not be used, else ``NoEventsError``."""
    if n_events:
        return
    problems = [s for s in skipped if s.kind not in SET_ASIDE]
    if problems:
        more = f" ({len(problems)} of {units} files could not be used, none gave an event)" if units > 1 else ""
        raise DataError(problems[0].reason + more)
    hint = module.no_events_hint(criteria, options) if hasattr(module, "no_events_hint") else ""
    require_events([], path, criteria, hint)


def _require_unique(ids: list[str], path: str | Path) -> None:
    seen: set[str] = set()
    for event_id in ids:
        if event_id in seen:
            raise DataError(f"two events share the id {event_id!r}: the same file was given twice?", path)
        seen.add(event_id)
