"""Dataset loaders and the extraction driver: raw files -> :class:`~editfollower.core.types.Event` lists or stores.

The package's face: the names callers use, re-exported from the modules that define them.

- :mod:`~editfollower.data.sources`: the registry :data:`SOURCES` and the loader protocol (``discover``,
  ``load_unit`` and the optional hooks); one module per source (``fhwa``, ``highd``, ``ngsim``...).
- :mod:`~editfollower.data.extract`: the driver, :func:`extract_events`, :func:`extract_parts`,
  :func:`load_events`, and what they return (:class:`Extraction`).
- :mod:`~editfollower.data.units`: the units of work, planned and run one by one (:class:`Skipped`).
- :mod:`~editfollower.data.engines`: where units run (:data:`ENGINES`: a process pool or Ray).
- :mod:`~editfollower.data.remote`: inputs on object storage, through ``pyarrow.fs``.
- :mod:`~editfollower.data.common` (:class:`Criteria`, the event definition), :mod:`~editfollower.data.store`
  (the event store), :mod:`~editfollower.data.split` and :mod:`~editfollower.data.plausibility`.
"""

from __future__ import annotations

from editfollower.data.common import Criteria
from editfollower.data.engines import ENGINES, import_ray
from editfollower.data.extract import Extraction, SkippedFilesWarning, extract_events, extract_parts, load_events
from editfollower.data.remote import is_uri
from editfollower.data.sources import NON_DATA_NAMES, SOURCES, loader_module, loader_options, non_data_note
from editfollower.data.units import DATA_ERROR, INTERNAL_ERROR, NOT_DATA, Skipped, plan_units, run_unit

__all__ = [
    "DATA_ERROR",
    "ENGINES",
    "INTERNAL_ERROR",
    "NON_DATA_NAMES",
    "NOT_DATA",
    "SOURCES",
    "Criteria",
    "Extraction",
    "Skipped",
    "SkippedFilesWarning",
    "extract_events",
    "extract_parts",
    "import_ray",
    "is_uri",
    "load_events",
    "loader_module",
    "loader_options",
    "non_data_note",
    "plan_units",
    "run_unit",
]
