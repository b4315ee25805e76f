"""The vehicle specification sheets of an OpenACC campaign (``*_veh_specifications.csv``): one vehicle per row
(its name first) or, transposed, per column, with its length among the other columns; read by
:mod:`editfollower.data.openacc`."""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path

import numpy as np

from editfollower.core.errors import DataError

#: Vehicle lengths a specification sheet may give [m]: a small city car to a long articulated truck. A value
#: outside means the sheet's unit or column was misread.
VEHICLE_LENGTH_RANGE = (2.0, 25.0)  # [m]
LENGTH_UNITS = {"mm": 1000.0, "cm": 100.0, "m": 1.0}  # units per metre
LENGTH_UNIT = re.compile(r"[(\[]\s*(mm|cm|m)\s*[)\]]", re.IGNORECASE)
NUMBER = re.compile(r"[-+]?\d+(?:\.\d*)?")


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
