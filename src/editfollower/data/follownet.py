"""Car-following events released as NumPy arrays by FollowNet and TransFollower.

Two layouts, told apart by the array itself:

- **object array** (TransFollower's ``train_SH.npy`` style, and FollowNet's per-dataset releases): a 1-D array
  of events, each a ``(T, 4)`` float array with columns ``[spacing, follower speed, relative speed, leader
  speed]``, relative speed = leader - follower [m, m/s]; default ``dt`` 0.1 s (10 Hz, the rate of those
  releases).
- **FollowNet HighD array**: one float array of shape ``(N, 4, T)`` (``T = 375``: 15 s at 25 Hz), the same four
  states along axis 1 (``raw_data.size = (num_event, dim_state, num_time_step)``, ``states: (spacing,
  self_speed, relative_speed, lead_speed)``); default ``dt`` 0.04 s.

``spacing`` is taken as the gap as released; the arrays do not say whether a vehicle length was subtracted, so
this loader cannot check it. Each array entry is one recording, ``recording = "<file stem>/<index>"``, so the
split keeps all events of one entry together; the vehicles have no ids in these files, so ``follower_id`` is
``"follower"`` and ``leader_id`` ``"leader"``. Runs within an entry still follow the criteria: samples with
``gap <= min_gap`` break them and runs shorter than ``min_duration`` are dropped (a HighD entry of 375
samples at 25 Hz lasts exactly 15 s). The arrays carry no accelerations or lengths (NaN).

The releases are cleaned data: a file that does not fit is refused as a whole, and the message says which check
failed (layout, column count, NaN, negative or implausible speed, relative speed not leader - follower, any
value beyond :mod:`editfollower.data.plausibility`). A speed a little below 0 is a measurement of standstill
(the tolerance of :mod:`editfollower.data.plausibility`): it is checked against the relative speed as released
and stored as 0. ``require_valid`` has nothing to act on here.

Security: an object array is stored with pickle, and a pickle may name any Python callable to run while it loads.
This loader never lets it: it reads object arrays with :class:`ArrayUnpickler`, which admits only NumPy's array,
dtype and scalar reconstruction (:data:`PICKLE_GLOBALS`), so every release of this format loads and a file that
asks for anything else (a crafted pickle) is refused before anything runs. Plain numeric arrays never use pickle.
Each admitted callable builds its value from the file's own bytes (:data:`PICKLE_BUILDERS`): an array is an empty
``_reconstruct`` filled by ``__setstate__`` with its data, a scalar needs its bytes, and NumPy's ``ndarray``
constructor, which hands out uninitialised memory of any declared shape, is never called.

Memory: what a file may make this loader allocate is bounded by its size. A numeric array's header shape is
checked against the bytes that follow it; an object array's entries must each be a (T, 4) table of numbers, and
together they may hold at most :data:`MAX_EXPANSION` times the file's bytes (pickle's memo can repeat one entry
or row any number of times for two bytes each, so a small file could otherwise declare terabytes).
"""

from __future__ import annotations

import math
import pickle
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from editfollower.core.errors import DataError
from editfollower.core.types import Event
from editfollower.data.common import Criteria, find_runs, list_files
from editfollower.data.plausibility import check_events, check_plausible, speed_along_travel

DT_OBJECT = 0.1  # [s] TransFollower / FollowNet object arrays are 10 Hz
DT_STACKED = 0.04  # [s] FollowNet's HighD (N, 4, 375) array is 25 Hz
COLUMNS = ("spacing", "follower speed", "relative speed", "leader speed")
GAP, V_FOLLOWER, DV, V_LEADER = range(4)
FOLLOWER_ID, LEADER_ID = "follower", "leader"
NPY_MAGIC = b"\x93NUMPY"
#: .npy format versions this loader reads (those NumPy writes)
NPY_VERSIONS = ((1, 0), (2, 0), (3, 0))
#: The only globals an object array's pickle may name: NumPy's reconstruction of arrays, dtypes and scalars (both
#: spellings: NumPy 2 moved ``numpy.core`` to ``numpy._core``), and the builtins of plain containers of numbers
#: (``_codecs.encode`` rebuilds bytes in protocol-2 pickles). None of them runs code that the file chooses, and
#: each is resolved to its entry in :data:`PICKLE_BUILDERS`.
PICKLE_GLOBALS: dict[str, frozenset[str]] = {
    "numpy": frozenset({"ndarray", "dtype"}),
    "numpy.core.multiarray": frozenset({"_reconstruct", "scalar"}),
    "numpy._core.multiarray": frozenset({"_reconstruct", "scalar"}),
    "numpy.core.numeric": frozenset({"_frombuffer"}),
    "numpy._core.numeric": frozenset({"_frombuffer"}),
    "builtins": frozenset({"complex", "set", "frozenset"}),
    "_codecs": frozenset({"encode"}),
}
#: Most memory [bytes] an array's events may take as float64, per byte of the file (object-array entries and the
#: stacked array alike). A real release stores every number once (8 bytes of array data, or a 9-byte pickled
#: float); float16 values widen four times.
MAX_EXPANSION = 4
#: Spellings of the one encoding a protocol-2 pickle rebuilds bytes with (``_codecs.encode(text, "latin1")``).
_LATIN1 = frozenset({"latin1", "latin-1", "iso-8859-1", "iso8859-1", "l1"})


def discover(path: Path) -> list[Path]:
    """Every ``.npy`` file under ``path`` (or ``path`` itself)."""
    return list_files(path, ["*.npy"], "FollowNet/TransFollower .npy arrays")


def no_events_hint(criteria: Criteria, options: dict) -> str:
    """Advice when nothing was found."""
    return (
        "FollowNet/TransFollower entries are single events: a min_duration above an entry's length "
        f"(375 samples at {DT_STACKED:g} s last 15 s) drops it; check the dt option too"
    )


class RefusedGlobal(pickle.UnpicklingError):
    """A pickle named a global outside :data:`PICKLE_GLOBALS`."""


class NotFromData(pickle.UnpicklingError):
    """An allowed global was called in a way that would not build its value from the file's bytes."""


class _ArrayType:
    """What the name ``numpy.ndarray`` resolves to: only a marker for ``_reconstruct``, never called.

    ``ndarray(shape)`` returns uninitialised memory of the declared shape; a pickle names the type only as the
    first argument of ``_reconstruct``, and calling it (REDUCE or NEWOBJ) fails on this marker.
    """

    def __repr__(self) -> str:
        return "numpy.ndarray"

    def __call__(self, *arguments: Any) -> None:
        raise NotFromData(f"numpy.ndarray{arguments!r}: uninitialised memory of a declared shape")


ARRAY_TYPE = _ArrayType()


def _reconstruct(subtype: Any, shape: Any, dtype: Any) -> np.ndarray:
    """NumPy's array reconstruction, for an empty array only: ``__setstate__`` then fills it from the file."""
    if subtype is not ARRAY_TYPE:
        raise NotFromData(f"_reconstruct of {subtype!r}, not numpy.ndarray")
    if not isinstance(shape, tuple) or not all(isinstance(n, int) for n in shape) or math.prod(shape) != 0:
        raise NotFromData(f"_reconstruct with shape {shape!r}: an array not filled from the file's bytes")
    return _numpy_global("numpy.core.multiarray", "_reconstruct")(np.ndarray, shape, dtype)


def _scalar(dtype: Any, *data: Any) -> Any:
    """NumPy's scalar reconstruction, only from the scalar's own bytes (no bytes would give a zeroed scalar)."""
    if not isinstance(dtype, np.dtype) or len(data) != 1:
        raise NotFromData("scalar without its data")
    if not dtype.hasobject and not (isinstance(data[0], bytes) and len(data[0]) == dtype.itemsize):
        raise NotFromData(f"scalar of {dtype} from {type(data[0]).__name__} data of the wrong size")
    return _numpy_global("numpy.core.multiarray", "scalar")(dtype, *data)


def _encode(text: Any, encoding: Any = "latin1") -> bytes:
    """``_codecs.encode`` as protocol-2 pickles use it: text to bytes in latin-1, one byte per character."""
    if not isinstance(text, str) or not isinstance(encoding, str) or encoding.lower() not in _LATIN1:
        raise NotFromData(f"_codecs.encode with encoding {encoding!r}")
    return text.encode("latin1")


def _numpy_global(module: str, name: str) -> Any:
    """``module.name`` of this NumPy (NumPy 2 spells ``numpy.core`` as ``numpy._core``; the old one warns)."""
    import importlib

    for spelling in ("numpy._core." + module.split(".")[-1], module):
        try:
            return getattr(importlib.import_module(spelling), name)
        except (ImportError, AttributeError):
            continue
    raise RefusedGlobal(f"{module}.{name}")


#: What a name of :data:`PICKLE_GLOBALS` resolves to (by name: the two spellings share one entry). A name not
#: listed is NumPy's own callable, which builds from the data it is given (``dtype``; ``_frombuffer``: a view of
#: bytes of the file, reshaped only to their size), or a builtin container of numbers.
PICKLE_BUILDERS: dict[str, Any] = {
    "ndarray": ARRAY_TYPE,
    "_reconstruct": _reconstruct,
    "scalar": _scalar,
    "encode": _encode,
}


class ArrayUnpickler(pickle.Unpickler):
    """An unpickler that resolves only :data:`PICKLE_GLOBALS`, each to a builder that reads the file's data, so
    loading can build arrays but never run code or hand out uninitialised memory."""

    def find_class(self, module: str, name: str) -> Any:
        """The allowed global ``module.name`` (its :data:`PICKLE_BUILDERS` entry, else the callable under the
        spelling this NumPy has); anything else is refused."""
        if name not in PICKLE_GLOBALS.get(module, ()):
            raise RefusedGlobal(f"{module}.{name}")
        if name in PICKLE_BUILDERS:
            return PICKLE_BUILDERS[name]
        spellings = [module]
        if module.startswith("numpy.core."):  # NumPy 2 spelling first: the old one warns there
            spellings.insert(0, "numpy._core." + module[len("numpy.core.") :])
        elif module.startswith("numpy._core."):  # a file written by NumPy 2, read by NumPy 1
            spellings.append("numpy.core." + module[len("numpy._core.") :])
        for spelling in spellings[:-1]:
            try:
                return super().find_class(spelling, name)
            except (ImportError, AttributeError):
                continue
        return super().find_class(spellings[-1], name)


def read_array(path: Path) -> np.ndarray:
    """The array stored in ``path``; an object array is unpickled by :class:`ArrayUnpickler` (never runs code).

    Raises:
        DataError: not a .npy file, a truncated or corrupt one, or an object array whose pickle names anything but
            NumPy array data (a crafted file).
    """
    try:
        with open(path, "rb") as file:
            if file.read(len(NPY_MAGIC)) != NPY_MAGIC:
                # np.load would unpickle any other file when allowed to: refuse everything that is not .npy first.
                raise DataError("cannot read as a .npy array (no .npy header; a raw pickle or another format?)", path)
            file.seek(0)
            version = np.lib.format.read_magic(file)
            if version not in NPY_VERSIONS:
                raise DataError(f"cannot read as a .npy array (unknown format version {version})", path)
            # Version 3 differs from 2 only in allowing UTF-8 field names, which these arrays do not have.
            read_header = (
                np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            )
            _check_header_length(file, 2 if version == (1, 0) else 4, path)
            shape, _, dtype = read_header(file)
            if dtype.hasobject:
                try:
                    array = ArrayUnpickler(file, encoding="latin1").load()
                except MemoryError:  # a counted opcode (bytes, a string) declares its length; pickle allocates it
                    raise DataError(
                        "cannot read as a .npy array: its pickle declares an object larger than the memory "
                        f"available, far beyond the file's {path.stat().st_size} bytes (a crafted or damaged file)",
                        path,
                    ) from None
                if isinstance(array, np.ndarray) and array.shape != tuple(shape):
                    raise DataError(
                        f"cannot read as a .npy array (the header declares shape {tuple(shape)}, the data holds "
                        f"{array.shape})",
                        path,
                    )
            else:
                needed = math.prod(shape) * dtype.itemsize
                available = path.stat().st_size - file.tell()
                if available < needed:
                    raise DataError(
                        f"cannot read as a .npy array (truncated: {available} data bytes, the header needs {needed})",
                        path,
                    )
                file.seek(0)
                array = np.lib.format.read_array(file, allow_pickle=False)
    except DataError:
        raise
    except RefusedGlobal as error:
        raise DataError(
            f"refused: the object array's pickle asks for {error}, which is not NumPy array data, so loading it "
            "could run code (a crafted file?)",
            path,
        ) from None
    except NotFromData as error:
        raise DataError(
            f"refused: the object array's pickle calls {error}, which does not build an array from the file's own "
            "bytes (uninitialised memory or a crafted file?)",
            path,
        ) from None
    except Exception as error:  # a damaged header or pickle raises many types; the unpickler runs no foreign code
        raise DataError(f"cannot read as a .npy array ({type(error).__name__}: {error})", path) from None
    if not isinstance(array, np.ndarray):
        raise DataError(f"holds a {type(array).__name__}, not a single .npy array", path)
    return array


def _check_header_length(file: BinaryIO, size: int, path: Path) -> None:
    """Refuse a .npy header whose length field (``size`` bytes, at the file's position) runs past the file's end:
    NumPy would allocate the declared length before reading it."""
    start = file.tell()
    declared = int.from_bytes(file.read(size), "little")
    available = path.stat().st_size - start - size
    if declared > available:
        raise DataError(
            f"cannot read as a .npy array (the header declares {declared} bytes, the file holds {available} more)",
            path,
        )
    file.seek(start)


def split_entries(array: np.ndarray, path: Path) -> tuple[list[np.ndarray], float]:
    """The events of ``array`` as (T, 4) float64 arrays, and the layout's default ``dt`` [s]."""
    if array.dtype == object:
        if array.ndim != 1:
            raise DataError(f"an object array must be 1-D (one event per entry), got shape {array.shape}", path)
        budget = MAX_EXPANSION * path.stat().st_size  # [bytes] of float64 the entries may take
        entries = []
        for k, entry in enumerate(array):
            rows = entry_rows(entry, k, path)
            budget -= rows * len(COLUMNS) * 8
            if budget < 0:
                raise DataError(
                    f"the entries up to entry {k} hold more numbers than the file's {path.stat().st_size} bytes can "
                    f"store ({MAX_EXPANSION} bytes of float64 per byte at most): one entry or row repeated by "
                    "reference (a crafted file?)",
                    path,
                )
            try:
                values = np.asarray(entry, dtype=np.float64)
            except (TypeError, ValueError):
                raise DataError(f"entry {k} is not a numeric array ({type(entry).__name__})", path) from None
            entries.append(values)
        default_dt = DT_OBJECT
    elif array.ndim == 3 and np.issubdtype(array.dtype, np.number):
        if array.size * 8 > MAX_EXPANSION * path.stat().st_size:
            raise DataError(
                f"a {array.dtype} array of shape {array.shape} widens to more than {MAX_EXPANSION} times the file's "
                "bytes as float64: store the states as floats",
                path,
            )
        if array.shape[1] != 4:
            raise DataError(
                f"a 3-D array must be (N, 4, T) with the states {', '.join(COLUMNS)} on axis 1, got shape "
                f"{array.shape}",
                path,
            )
        entries = list(np.transpose(array.astype(np.float64), (0, 2, 1)))
        default_dt = DT_STACKED
    else:
        raise DataError(
            f"expected an object array of (T, 4) events or an (N, 4, T) float array, got {array.dtype} array of "
            f"shape {array.shape} (ndim {array.ndim})",
            path,
        )
    if not entries:
        raise DataError("holds no events (empty array)", path)
    return entries, default_dt


def entry_rows(entry: Any, k: int, path: Path) -> int:
    """The number of rows T of object-array entry ``k``, checked to be a (T, 4) table before it is converted.

    Checked on the structure, not through ``np.asarray``, which would first allocate whatever nesting the entry
    declares (a list of a thousand references to a list of a thousand references... is a few kB of pickle).

    Raises:
        DataError: naming the entry, when it is not a (T, 4) array or a sequence of rows of four numbers.
    """
    columns = f"expected 4 ({', '.join(COLUMNS)})"
    if isinstance(entry, np.ndarray):
        if entry.ndim != 2:
            raise DataError(f"entry {k} has shape {entry.shape}, expected (T, 4)", path)
        if entry.shape[1] != 4:
            raise DataError(f"entry {k} has {entry.shape[1]} columns, {columns}", path)
        return entry.shape[0]
    if not isinstance(entry, (list, tuple)):
        raise DataError(f"entry {k} is not a numeric array ({type(entry).__name__})", path)
    for row in entry:
        if not isinstance(row, (list, tuple, np.ndarray)) or (isinstance(row, np.ndarray) and row.ndim != 1):
            raise DataError(f"entry {k} has a row that is not 4 numbers ({type(row).__name__}), expected (T, 4)", path)
        if len(row) != 4:
            raise DataError(f"entry {k} has a row of {len(row)} values, {columns}", path)
        if not all(isinstance(x, (int, float, np.number)) for x in row):
            raise DataError(f"entry {k} has a row holding something other than numbers, expected (T, 4)", path)
    return len(entry)


def validate(
    values: np.ndarray, owner: np.ndarray, start: np.ndarray, tolerance: float, path: Path
) -> tuple[np.ndarray, np.ndarray]:
    """Refuse stacked samples that break the format, naming the entry and sample of the first bad one.

    Args:
        values: (M, 4) every entry's samples one after the other.
        owner: (M,) entry index of each sample.
        start: (n_entries,) first row of each entry in ``values``.
        tolerance: largest accepted |relative speed - (leader - follower)| [m/s].

    Returns:
        ``(v_follower, v_leader)``: (M,) speeds to store [m/s], standstill noise below 0 read as 0.
    """

    def where(bad: np.ndarray) -> str:
        row = int(np.flatnonzero(bad)[0])
        k = int(owner[row])
        return f"entry {k}, sample {row - int(start[k])}"

    for column, name in enumerate(COLUMNS):
        bad = ~np.isfinite(values[:, column])
        if bad.any():
            raise DataError(f"{name} has {int(bad.sum())} NaN or infinite value(s), first at {where(bad)}", path)
    stored = [speed_along_travel(path, values[:, column], what=COLUMNS[column]) for column in (V_FOLLOWER, V_LEADER)]
    # The relative speed as released is leader - follower of the speeds as released, standstill noise included.
    error = values[:, DV] - (values[:, V_LEADER] - values[:, V_FOLLOWER])
    bad = np.abs(error) > tolerance
    if bad.any():
        flipped = np.abs(values[:, DV] + (values[:, V_LEADER] - values[:, V_FOLLOWER])) <= tolerance
        reason = (
            "it is follower - leader throughout; this format needs leader - follower"
            if flipped.all()
            else f"off by up to {float(np.abs(error).max()):.3f} m/s"
        )
        raise DataError(
            f"relative speed (column 2) is not leader speed - follower speed within {tolerance:g} m/s at "
            f"{where(bad)}: {reason} (is the column order {', '.join(COLUMNS)}?)",
            path,
        )
    return stored[0], stored[1]


def load_unit(
    path: Path,
    criteria: Criteria,
    *,
    dt: float | None = None,
    dv_tolerance: float = 0.05,
) -> list[Event]:
    """Events of one FollowNet / TransFollower ``.npy`` file.

    Args:
        path: the ``.npy`` file.
        criteria: extraction criteria.
        dt: sample period [s]; None takes the layout's default (0.1 s for object arrays, 0.04 s for the
            (N, 4, T) HighD array).
        dv_tolerance: largest accepted |relative speed - (leader speed - follower speed)| [m/s].

    Returns:
        Events in entry order, then time.
    """
    if dt is not None and not (math.isfinite(dt) and dt > 0):
        raise DataError(f"dt must be a positive number of seconds, got {dt}", path)
    entries, default_dt = split_entries(read_array(path), path)
    dt = default_dt if dt is None else float(dt)
    check_plausible(path, dt=dt, what="the sample period dt")
    lengths = np.array([len(e) for e in entries])
    start = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    owner = np.repeat(np.arange(len(entries)), lengths)
    values = np.concatenate(entries, axis=0)
    v_follower, v_leader = validate(values, owner, start, dv_tolerance, path)

    frame = np.arange(len(values)) - start[owner]  # sample index within its entry
    ok = values[:, GAP] > criteria.min_gap
    events = []
    for first, stop in find_runs(frame, [owner], ok, criteria.min_samples(dt)):
        k, rows = int(owner[first]), slice(first, stop)
        recording = f"{path.stem}/{k}"
        events.append(
            Event(
                event_id=f"follownet/{recording}/{FOLLOWER_ID}-{LEADER_ID}/{frame[first]}",
                source="follownet",
                recording=recording,
                follower_id=FOLLOWER_ID,
                leader_id=LEADER_ID,
                dt=dt,
                t0=float(frame[first] * dt),
                gap=values[rows, GAP],
                v_follower=v_follower[rows],
                v_leader=v_leader[rows],
            )
        )
    check_events(path, events)
    return events
