"""The vehicles of an OpenACC run, for :mod:`editfollower.data.openacc`: their names and ids (``Vehicle_order``),
their positions, the campaign's specification sheets (``*_veh_specifications.csv``: one vehicle per row, its name
first, or transposed, per column, with its length among the other columns), the ZalaZone lookup table of
long-setting vehicles and the per-event facts (``meta``)."""

from __future__ import annotations

import atexit
import csv
import math
import re
import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from editfollower.core.errors import DataError

EARTH_RADIUS = 6_371_000.0  # [m]

#: Vehicle lengths a specification sheet may give [m]: a small city car to a long articulated truck. A value
#: outside means the sheet's unit or column was misread.
VEHICLE_LENGTH_RANGE = (2.0, 25.0)  # [m]
LENGTH_UNITS = {"mm": 1000.0, "cm": 100.0, "m": 1.0}  # units per metre
LENGTH_UNIT = re.compile(r"[(\[]\s*(mm|cm|m)\s*[)\]]", re.IGNORECASE)
NUMBER = re.compile(r"[-+]?\d+(?:\.\d*)?")


def vehicle_names(metadata: dict[str, list[str]], highest: int) -> list[str]:
    """Name of each vehicle 1..``highest`` from ``Vehicle_order`` (``""`` each when it lists fewer names)."""
    names = next((values for key, values in metadata.items() if key.lower() == "vehicle_order"), [])
    return names[:highest] if len(names) >= highest else [""] * highest


def vehicle_ids(names: list[str]) -> list[str]:
    """Id of each vehicle 1..n: its number, plus its name (made safe for ids) when it has one."""
    safe = [re.sub(r"[^A-Za-z0-9.]+", "_", name).strip("_") for name in names]
    return [f"{i}_{name}" if name else str(i) for i, name in enumerate(safe, start=1)]


def position_kind(columns: dict[str, np.ndarray], i: int) -> str:
    """``"EN"`` or ``"LatLon"``: which positions vehicle ``i`` has (E/N preferred); ``""`` for none."""
    if f"E{i}" in columns and f"N{i}" in columns:
        return "EN"
    if f"Lat{i}" in columns and f"Lon{i}" in columns:
        return "LatLon"
    return ""


def lat_lon_radians(columns: dict[str, np.ndarray], i: int) -> tuple[np.ndarray, np.ndarray]:
    """(N,) latitude and longitude of vehicle ``i`` [rad]: the notes say radians; degrees are unmistakable."""
    lat, lon = columns[f"Lat{i}"], columns[f"Lon{i}"]
    finite = lat[np.isfinite(lat)]
    if finite.size and np.abs(finite).max() > np.pi / 2:
        return np.radians(lat), np.radians(lon)
    return lat, lon


def step_distance(columns: dict[str, np.ndarray], i: int) -> np.ndarray | None:
    """(N-1,) distance [m] vehicle ``i`` covers between consecutive rows, from E/N or Lat/Lon; None without."""
    kind = position_kind(columns, i)
    if kind == "EN":
        return np.hypot(np.diff(columns[f"E{i}"]), np.diff(columns[f"N{i}"]))
    if kind == "LatLon":
        lat, lon = lat_lon_radians(columns, i)
        north = np.diff(lat) * EARTH_RADIUS
        east = np.diff(lon) * EARTH_RADIUS * np.cos(lat[:-1])
        return np.hypot(north, east)
    return None


def position_distance(columns: dict[str, np.ndarray], a: int, b: int) -> np.ndarray:
    """(N,) distance [m] between the positions of vehicles ``a`` and ``b`` (same kind of positions), NaN where
    either has no fix."""
    if position_kind(columns, a) == "EN":
        return np.hypot(columns[f"E{a}"] - columns[f"E{b}"], columns[f"N{a}"] - columns[f"N{b}"])
    lat_a, lon_a = lat_lon_radians(columns, a)
    lat_b, lon_b = lat_lon_radians(columns, b)
    north = (lat_a - lat_b) * EARTH_RADIUS  # local plane: vehicles tens of metres apart
    east = (lon_a - lon_b) * EARTH_RADIUS * np.cos((lat_a + lat_b) / 2)
    return np.hypot(north, east)


def name_key(name: str) -> str:
    """A vehicle name as both files spell it: ``"Audi (A8)"``, ``"AUDI_A8"`` -> ``"audia8"``."""
    return re.sub(r"[^0-9a-z]", "", name.lower())


def units_per_metre(label: str, values: list[float], sheet: Path) -> float:
    """Units per metre of a length column: from its label (``"Length (mm)"``), else from the values' size."""
    unit = LENGTH_UNIT.search(label)
    if unit:
        return LENGTH_UNITS[unit.group(1).lower()]
    finite = [v for v in values if math.isfinite(v)]
    if not finite:
        raise DataError(f"the {label!r} column holds no number", sheet)
    typical = float(np.median(finite))
    return 1000.0 if typical > 1000 else 100.0 if typical > 100 else 1.0  # mm, cm or m for 2-25 m vehicles


def read_lengths(sheet: Path) -> dict[str, float]:
    """Vehicle lengths [m] of one specification sheet, by :func:`name_key` of the vehicle name.

    The sheet has a vehicle per row (names first, a column whose label holds ``length``) or, transposed, a
    vehicle per column (names in the header, a row whose first cell holds ``length``). Vehicles without a
    number are left out.

    Raises:
        DataError: unreadable sheet, no length column, or a length outside :data:`VEHICLE_LENGTH_RANGE`.
    """
    try:
        with open(sheet, newline="", encoding="utf-8-sig", errors="replace") as file:
            rows = [[cell.strip() for cell in row] for row in csv.reader(file) if any(cell.strip() for cell in row)]
    except (OSError, csv.Error) as error:
        raise DataError(f"cannot read the specification sheet ({error})", sheet) from None
    if not rows:
        raise DataError("empty specification sheet", sheet)
    header = rows[0]
    column = next((k for k, label in enumerate(header) if k > 0 and "length" in label.lower()), None)
    if column is not None:
        label, cells = header[column], [(row[0], row[column]) for row in rows[1:] if len(row) > column]
    else:
        row = next((r for r in rows[1:] if "length" in r[0].lower()), None)
        if row is None:
            raise DataError("specification sheet has no vehicle length column", sheet)
        label, cells = row[0], list(zip(header[1:], row[1:], strict=False))
    numbers = [NUMBER.search(value.replace(",", "")) for _, value in cells]
    values = [float(m.group()) if m else math.nan for m in numbers]
    per_metre = units_per_metre(label, values, sheet)
    lengths = {}
    low, high = VEHICLE_LENGTH_RANGE
    for (name, _), value in zip(cells, values, strict=True):
        if not (name and math.isfinite(value)):
            continue
        if not low <= value / per_metre <= high:
            raise DataError(f"vehicle {name!r} is {value / per_metre:.2f} m long by column {label!r}", sheet)
        lengths.setdefault(name_key(name), value / per_metre)
    return lengths


def read_long_setting(table: Path) -> dict[str, set[str]]:
    """The ZalaZone lookup table of mixed-setting runs: file stem -> :func:`name_key` of each long-setting vehicle.

    The table has a header (``filename,Long timegap setting``) and one row per run, vehicles joined by ``/``
    (``handling_part12,BMW_I3/MERCEDES_GLE450``).

    Raises:
        DataError: an unreadable table.
    """
    try:
        with open(table, newline="", encoding="utf-8-sig", errors="replace") as file:
            rows = [[cell.strip() for cell in row] for row in csv.reader(file) if any(cell.strip() for cell in row)]
    except (OSError, csv.Error) as error:
        raise DataError(f"cannot read the lookup table of long-setting vehicles ({error})", table) from None
    return {row[0]: {name_key(n) for n in row[1].split("/") if n.strip()} for row in rows[1:] if len(row) > 1}


def event_meta(metadata: dict[str, list[str]], name: str, long_setting: set[str] | None) -> dict[str, str]:
    """The per-event facts of a follower named ``name`` (``Vehicle_order``; ``""`` unknown) in a run with header
    ``metadata``: ``acc`` (``ACC`` line), ``distance_setting`` (``S``, ``M``, ``L``; in an ``SL`` run ``L`` for the
    vehicles of ``long_setting``, the lookup table's set for the run, else ``S``), ``follower_vehicle`` and
    ``follower_make`` (the name's first word). Facts the file does not give are left out."""
    first = {key.lower(): values[0] if values else "" for key, values in metadata.items()}
    meta = {"acc": first.get("acc", ""), "follower_vehicle": name, "follower_make": re.split(r"[_\s(]", name)[0]}
    setting = first.get("distance_setting", "").upper()
    if setting == "SL" and long_setting is not None and name:
        setting = "L" if name_key(name) in long_setting else "S"
    meta["distance_setting"] = setting
    return {key: value for key, value in meta.items() if value}


MAX_ARCHIVE_BYTES = 8 << 30  # [bytes] uncompressed: a whole OpenACC release is a few GB; more is a zip bomb


def expand_zip(archive: Path) -> Path:
    """A ``.zip`` release (a campaign folder zipped, as the JRC and its mirrors ship it) unpacked into a new
    temporary folder, removed when the process exits: ``<new folder>/<zip stem>``, holding the members (files at
    the archive's top thus sit in a folder named like the archive, their campaign).

    Raises:
        DataError: not a readable zip, or one that unpacks to more than :data:`MAX_ARCHIVE_BYTES`.
    """
    try:
        with zipfile.ZipFile(archive) as zipped:
            size = sum(member.file_size for member in zipped.infolist())
            if size > MAX_ARCHIVE_BYTES:
                raise DataError(f"the archive unpacks to {size / 2**30:.1f} GiB, more than a release holds", archive)
            folder = Path(tempfile.mkdtemp(prefix="editfollower-zip-"))
            atexit.register(shutil.rmtree, folder, ignore_errors=True)
            zipped.extractall(folder / archive.stem)  # extractall drops ".." and absolute member names
    except (zipfile.BadZipFile, OSError, EOFError) as error:
        raise DataError(f"cannot read as a zip archive ({error})", archive) from None
    return folder / archive.stem
