"""The units of work of an extraction: finding them under an input, and running one.

A unit is what a loader's ``discover`` returns (a file, a recording): :func:`plan_units` turns an input, local or
on object storage, into :class:`UnitTask` entries, and :func:`run_unit` extracts one of them wherever it runs (this
process, a worker process, a Ray task: both are importable top-level names, so they pickle by reference). Every
exception of a unit becomes part of its :class:`UnitResult`, so one file never stops the others.
"""

from __future__ import annotations

import hashlib
import tempfile
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path, PurePosixPath
from types import ModuleType
from typing import Any

from editfollower.core.errors import DataError, MissingDependencyError
from editfollower.core.types import Event
from editfollower.data.common import Criteria
from editfollower.data.remote import Remote, fetch, is_uri, list_remote
from editfollower.data.sources import loader_module, non_data_note

#: kinds of :class:`Skipped` entries
DATA_ERROR = "data error"
INTERNAL_ERROR = "internal error"
NOT_DATA = "not data"
DUPLICATE = "duplicate"  # a local unit with the bytes of an earlier one (loaders with SKIP_DUPLICATES)
#: kinds that list a file without counting it as a problem (no exit status 3, nothing for ``--strict`` to stop)
SET_ASIDE = frozenset({NOT_DATA, DUPLICATE})


@dataclass(frozen=True)
class Skipped:
    """A file that gave no events: which, what kind of problem (:data:`DATA_ERROR`, :data:`INTERNAL_ERROR`) or
    why it was set aside (:data:`SET_ASIDE`), why, and the exception's type (empty for files set aside)."""

    file: str
    kind: str
    reason: str
    exception: str = ""

    def row(self) -> dict[str, str]:
        """The entry as a row of the skipped-file table."""
        return asdict(self)


@dataclass(frozen=True)
class UnitTask:
    """One unit of work, small and picklable: it travels to worker processes and Ray tasks."""

    source: str
    index: int
    key: str  # path relative to the input, with '/': names the unit's part
    path: str  # local path of the unit; for a remote input, its path relative to ``remote.base``
    display: str  # what messages and the skipped-file table call the unit
    remote: Remote | None = None
    fetch: tuple[str, ...] = ()  # remote: the files to copy, relative to ``remote.base``


@dataclass
class UnitResult:
    """What one unit gave: events, or why it was skipped, or a problem that stops the whole job."""

    index: int
    events: list[Event] = field(default_factory=list)
    skipped: Skipped | None = None
    fatal: str | None = None
    trace: str = ""  # the traceback of an internal error, for --strict


# ------------------------------------------------------------------------------------------------------ planning


def plan_units(source: str, path: str | Path, module: ModuleType) -> tuple[list[UnitTask], list[Skipped]]:
    """The units to run under ``path`` (local or a URI), and the discovered files set aside as not data.

    Raises:
        DataError: the loader's ``discover`` found nothing, or a directory holds only non-data files.
    """
    if is_uri(path):
        return _plan_remote(source, str(path), module)
    given = Path(path)
    root = module.expand(given) if hasattr(module, "expand") else given  # an archive: a local folder for it
    units = module.discover(root)
    base = root if root.is_dir() else root.parent
    tasks: list[UnitTask] = []
    ignored: list[Skipped] = []
    for unit in units:
        key = unit.relative_to(base).as_posix() if unit.is_relative_to(base) else unit.name
        display = str(unit) if root == given else f"{given}/{key}"  # inside an archive: named by the archive
        note = non_data_note(module, unit) if root.is_dir() else None
        if note:
            ignored.append(Skipped(display, NOT_DATA, note))
            continue
        tasks.append(UnitTask(source, len(tasks), key, str(unit), display))
    _require_data(tasks, ignored, path)
    if not getattr(module, "SKIP_DUPLICATES", False):
        return tasks, ignored
    tasks, duplicates = _set_aside_duplicates(tasks, module)
    return tasks, ignored + duplicates


def _set_aside_duplicates(tasks: list[UnitTask], module: ModuleType) -> tuple[list[UnitTask], list[Skipped]]:
    """The local units without the ones whose files hold the same bytes as an earlier unit's (the same file given
    twice, a campaign copied into two folders), re-indexed, and a :data:`DUPLICATE` entry for each left out.

    Only units of the same total size are hashed, so a folder without duplicates costs a ``stat`` per file;
    empty units are never duplicates (each is refused with its own reason).
    """
    files = {t.index: module.unit_files(Path(t.path)) if hasattr(module, "unit_files") else [Path(t.path)]
             for t in tasks}  # fmt: skip
    sizes = {i: sum(f.stat().st_size for f in fs if f.is_file()) for i, fs in files.items()}
    same_size: dict[int, list[UnitTask]] = {}
    for task in tasks:
        if sizes[task.index]:
            same_size.setdefault(sizes[task.index], []).append(task)
    first_of: dict[str, UnitTask] = {}
    duplicates: dict[int, Skipped] = {}
    for group in (g for g in same_size.values() if len(g) > 1):
        for task in group:
            digest = hashlib.sha256()
            for f in files[task.index]:
                if f.is_file():
                    with open(f, "rb") as file:  # in blocks: units can be gigabytes
                        for block in iter(lambda file=file: file.read(1 << 20), b""):
                            digest.update(block)
            first = first_of.setdefault(digest.hexdigest(), task)
            if first is not task:
                duplicates[task.index] = Skipped(task.display, DUPLICATE, f"the same content as {first.display}")
    if not duplicates:
        return tasks, []
    kept = [t for t in tasks if t.index not in duplicates]
    kept = [UnitTask(t.source, k, t.key, t.path, t.display, t.remote, t.fetch) for k, t in enumerate(kept)]
    return kept, [duplicates[i] for i in sorted(duplicates)]


def _require_data(tasks: list[UnitTask], ignored: list[Skipped], path: str | Path) -> None:
    if not tasks and ignored:
        notes = ", ".join(sorted({s.reason.removeprefix("note: ") for s in ignored}))
        raise DataError(f"directory holds no data file, only: {notes}", path)


def _plan_remote(source: str, uri: str, module: ModuleType) -> tuple[list[UnitTask], list[Skipped]]:
    """List the input through ``pyarrow.fs``; ``discover`` runs on a local tree of empty stand-in files."""
    remote, relative, named = list_remote(uri)
    with tempfile.TemporaryDirectory(prefix="editfollower-listing-") as listing:
        tree = Path(listing)
        for name in relative:
            (tree / name).parent.mkdir(parents=True, exist_ok=True)
            (tree / name).touch()
        start = tree / named if named else tree
        try:
            units = module.discover(start)
        except DataError as error:
            raise DataError(str(error).replace(str(tree), remote.display_root)) from None
        tasks: list[UnitTask] = []
        ignored: list[Skipped] = []
        for unit in units:
            layout = unit.relative_to(tree).as_posix()
            display = f"{remote.display_root}/{layout}"
            if not named and (note := non_data_note(module, unit)):
                ignored.append(Skipped(display, NOT_DATA, note))
                continue
            key = unit.name if named else layout  # as for a local input: relative to the folder named
            reads = module.unit_files(unit) if hasattr(module, "unit_files") else [unit]
            present = [f.relative_to(tree).as_posix() for f in reads if f.is_relative_to(tree) and f.is_file()]
            fetch_names = tuple(dict.fromkeys(present))
            tasks.append(UnitTask(source, len(tasks), key, layout, display, remote, fetch_names))
    _require_data(tasks, ignored, uri)
    return tasks, ignored


# ------------------------------------------------------------------------------------------------ running a unit


def run_unit(task: UnitTask, criteria: Criteria, options: dict[str, Any]) -> UnitResult:
    """Extract one unit; every exception becomes part of the result, so one file never stops the others."""
    try:
        module = loader_module(task.source)
        if task.remote is None and task.display == task.path:
            return UnitResult(task.index, events=module.load_unit(Path(task.path), criteria, **options))
        if task.remote is None:  # a file unpacked from an archive: messages name it inside the archive
            try:
                return UnitResult(task.index, events=module.load_unit(Path(task.path), criteria, **options))
            except Exception as error:
                error.args = tuple(str(a).replace(task.path, task.display) for a in error.args)
                raise
        with tempfile.TemporaryDirectory(prefix="editfollower-fetch-") as local:
            # under a folder named like the remote one: a loader that reads the file's folder name (OpenACC's
            # campaign) sees the same name as for a local copy, never the temporary one's
            folder = Path(local) / (PurePosixPath(task.remote.base).name or "input")
            try:
                fetch(task.remote, task.fetch, folder, task.display)
                events = module.load_unit(folder / task.path, criteria, **options)
            except Exception as error:  # name the remote file, not the temporary copy
                error.args = tuple(str(a).replace(str(folder), task.remote.display_root) for a in error.args)
                raise
        return UnitResult(task.index, events=events)
    except MissingDependencyError as error:
        return UnitResult(task.index, fatal=str(error))
    except DataError as error:
        return UnitResult(task.index, skipped=Skipped(task.display, DATA_ERROR, str(error), type(error).__name__))
    except Exception as error:  # a bug in a loader: listed with its type, the job goes on
        skipped = Skipped(task.display, INTERNAL_ERROR, f"{task.display}: {error}", type(error).__name__)
        return UnitResult(task.index, skipped=skipped, trace=traceback.format_exc())
