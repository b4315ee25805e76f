"""The registry of data sources and what the driver asks of a loader module.

Each source is a module with two functions, imported only when that source is asked for (trajdata's habit:
heavy, dataset-specific dependencies such as protobuf load lazily):

- ``discover(path: Path) -> list[Path]``: the units of work under ``path`` (a CSV, a TFRecord, a HighD
  recording's ``NN_tracks.csv``...); raises :class:`~editfollower.core.errors.DataError` when there is none.
- ``load_unit(unit: Path, criteria: Criteria, **options) -> list[Event]``: the events of one unit; a file that
  cannot be used raises :class:`~editfollower.core.errors.DataError` naming the file and the problem.

and optionally:

- ``no_events_hint(criteria: Criteria, options: dict) -> str``: advice when nothing was found.
- ``classify(path: Path) -> str``: ``"data"`` for a unit, or a note starting with ``"note: "`` for a file that
  ships with the data but is not data (a specification sheet, a README). Without it, :data:`NON_DATA_NAMES`
  decide. Only files found in a directory are classified: a file named on its own is always loaded.
- ``check_options(options: dict) -> None``: refuse a bad option value with a
  :class:`~editfollower.core.errors.DataError` before any file is read, so it is reported once.
- ``SKIP_DUPLICATES = True``: a local unit whose files hold the same bytes as an earlier unit's is set aside as a
  duplicate (listed, not a problem) rather than extracted twice; for sources whose ids come from the file's place
  (OpenACC), where a copy would otherwise give a second set of events.
- ``expand(path: Path) -> Path``: a local folder standing for the input (OpenACC: a ``.zip`` release unpacked);
  the driver discovers in it and names each file as ``<input>/<path inside>``.
- ``unit_files(unit: Path) -> list[Path]``: every file one unit reads (default: the unit alone); what is copied
  when the input is on object storage (a HighD recording reads two meta files beside its tracks).
"""

from __future__ import annotations

import fnmatch
import importlib
import inspect
from pathlib import Path
from types import ModuleType
from typing import Any

from editfollower.core.errors import DataError

#: source name -> module implementing it. A plain dict: adding a source is one line here.
SOURCES: dict[str, str] = {
    "fhwa": "editfollower.data.fhwa",
    "highd": "editfollower.data.highd",
    "waymo": "editfollower.data.waymo",
    "waymo-motion": "editfollower.data.waymo_motion",
    "ngsim": "editfollower.data.ngsim",
    "openacc": "editfollower.data.openacc",
    "follownet": "editfollower.data.follownet",
}

#: file names (case-insensitive globs) that ship beside datasets and are not data, for loaders without ``classify``
NON_DATA_NAMES: dict[str, str] = {
    "readme*": "note: documentation (README)",
    "*.pdf": "note: documentation (PDF)",
    "*.txt": "note: text notes",
    "licen[cs]e*": "note: licence file",
    "*specification*": "note: specification sheet",
}


def loader_module(source: str) -> ModuleType:
    """Import the module of ``source``; an unknown name is a :class:`DataError` listing the known ones."""
    if source not in SOURCES:
        raise DataError(f"unknown source {source!r}; known sources: {', '.join(SOURCES)}")
    return importlib.import_module(SOURCES[source])


def loader_options(source: str) -> dict[str, Any]:
    """The keyword options of ``source``'s loader with their defaults."""
    signature = inspect.signature(loader_module(source).load_unit)
    return {
        name: p.default
        for name, p in signature.parameters.items()
        if p.kind is inspect.Parameter.KEYWORD_ONLY and p.default is not inspect.Parameter.empty
    }


def non_data_note(module: ModuleType, path: Path) -> str | None:
    """Why ``path`` is not data (``"note: ..."``), by the loader's ``classify`` or else :data:`NON_DATA_NAMES`;
    None for a data file."""
    if hasattr(module, "classify"):
        answer = module.classify(path)
        return None if answer == "data" else answer
    name = path.name.lower()
    return next((note for pattern, note in NON_DATA_NAMES.items() if fnmatch.fnmatchcase(name, pattern)), None)
