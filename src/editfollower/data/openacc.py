"""OpenACC platoon experiments (JRC's open database of car-following tests with commercial ACC systems).

Release layout: one folder per campaign (``AstaZero``, ``Casale``, ``JRC low speed``, ``ZalaZone``...) holding one
CSV per platoon run (``ASta_040719_platoon5.csv``, ``handling_part12.csv``) beside files that are not runs: the
vehicle specification sheet (``AstaZero_veh_specifications.csv`` or ``Veh_specifications.csv``: one row per
vehicle, its name first, its length among the other columns; no ``Time`` header), the campaign notes
(``*_notes.txt``), README and copyright files. :func:`classify` tells a run from the rest by the file name;
:func:`discover` lists the runs only, and :func:`load_unit` refuses a file that is not one.

A run starts with metadata lines, one ``key,value,...`` per line (``Date,DD,MM,YYYY``,
``Vehicle_order,<name 1>,<name 2>,...``, ``Number_of_vehicles,5``, ``ACC,1``, ``Distance_setting,shortest``;
padded with empty fields; ``ACC`` is 0, 1, 2 (mixed) or blank and is not used), then a header line starting with
``Time`` and one row per 0.1 s with, for each recorded vehicle ``i`` in platoon order (vehicle 1 drives in
front): ``Speed{i}`` [m/s, GNSS Doppler], ``IVS{i}`` [m] and positions ``E{i}, N{i}, U{i}`` [m, a local ENU plane
shared by all vehicles] or ``Lat{i}, Lon{i}`` [rad per the notes; degrees in some campaigns, told apart by their
size] and ``Alt{i}`` [m], and in some campaigns ``Driver{i}`` (``Human`` or ``ACC``). The header line is found by
its first field, so any number of metadata lines works.

Vehicles and pairs: a file holds the columns of the vehicles that were recorded, and their numbers may skip (the
ZalaZone campaign: ``Speed2, Speed4, ..., Speed10`` with ``IVS4 ... IVS9``). ``IVS{i}`` is the
bumper-to-bumper gap between vehicles ``i`` and ``i + 1``, that is the gap *in front of* vehicle ``i + 1`` (the
database's notes: "Inter Vehicle Spacing ... after bumper to bumper correction"; published analyses compute the
time gap of vehicle ``i + 1`` as ``IVS{i} / Speed{i+1}``). A pair ``i -> i + 1`` is read when ``Speed{i}``,
``Speed{i+1}`` and ``IVS{i}`` exist; other pairs are left out, and a file with no such pair is refused. With the
option ``gap="positions"``, a pair of recorded vehicles without an ``IVS{i}`` column gets the gap from the positions
instead: the distance between the two vehicles' positions minus half of each vehicle's length from the specification
sheet beside the file (this takes each GNSS antenna to sit mid-vehicle). Such events carry ``/positions/`` in their
``event_id`` (``openacc/<run>/<follower>-<leader>/positions/<frame>``); every other event's gap is ``IVS``.
Pairs whose vehicles the sheet does not list are left out.

Ids: ``follower_id`` and ``leader_id`` are the vehicle numbers (``"2"``), followed by the vehicle's name from the
``Vehicle_order`` metadata line when that line names at least as many vehicles as the highest number
(``"2_Tesla_Model_3"``); the line may list more names than ``Number_of_vehicles``. ``recording`` is
``<campaign folder>/<file stem>`` (``ZalaZone/handling_part12``) and the event id starts with it, so campaigns
whose files share names stay apart.
Where ``Driver{i}`` columns exist, the leader's driver is a run key, so each event has one ``leader_type``
(``"HV"`` for ``Human``, ``"ACC"``). Vehicle lengths come from the specification sheet where it names the vehicle
(NaN otherwise; a sheet that cannot be read leaves them NaN unless ``gap="positions"`` needs them, which is then
an error); accelerations are not recorded (NaN). ``meta`` keeps the run's ``acc`` and ``distance_setting`` (in an
``SL`` run, ``L`` for the vehicles the ZalaZone lookup table beside it names, else ``S``) and the follower's name
and make (:func:`~editfollower.data.openacc_vehicles.event_meta`).

Invalid samples: an empty or NaN ``Speed``/``IVS``/position cell of either vehicle (a vehicle without a fix
leaves its cells blank) breaks a run, and so does a missing time step. A speed a little below 0 (Doppler noise,
a spline's undershoot at standstill) is a measurement of standstill and is stored as 0; one further below than
the standstill tolerance of :mod:`editfollower.data.plausibility` is a damaged file. With
``require_valid=False``, NaN stretches of at most ``max_fill`` seconds with valid values on both sides are filled
by linear interpolation first (the JRC already did so for gaps up to 1 s in some campaigns); longer ones still
break runs, since an event cannot hold NaN.

Damaged files are refused with a :class:`~editfollower.core.errors.DataError` naming the file: every speed must be
plausible m/s and every stored value plausible (:mod:`editfollower.data.plausibility`), and where positions exist
the distance the vehicles cover per step must match their speed within a factor of 2 (a speed column in km/h
moves 3.6 times too fast). A NaN ``Time`` or a time axis off the 0.1 s grid (beyond a tenth of a step: stamps
that drift in their last digits are on it) is an error, not an invalid sample; rows empty in every column
(separator-only padding) are skipped. A 0-byte file is refused as an empty file; NUL padding after the last
complete row (an interrupted copy) is cut off and the rows before it are read. A file with a single vehicle is
refused as having no leader. A step where the gap jumps (its change departs from the relative speed's by more than
:data:`GAP_JUMP`, or from the positions' by more than :data:`IVS_POSITION_JUMP`) starts a new run.
"""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from editfollower.core.errors import DataError
from editfollower.core.types import Event
from editfollower.data.common import Criteria, find_runs, list_files, require_finite
from editfollower.data.openacc_vehicles import (
    event_meta,
    expand_zip,
    name_key,
    position_distance,
    position_kind,
    read_lengths,
    read_long_setting,
    step_distance,
    vehicle_ids,
    vehicle_names,
)
from editfollower.data.plausibility import check_events, check_plausible, speed_along_travel

DT = 0.1  # [s] every OpenACC campaign is resampled to 10 Hz
MAX_METADATA_LINES = 200
COLUMN = re.compile(r"^(speed|ivs|e|n|u|lat|lon|alt|driver)(\d+)$", re.IGNORECASE)
CANONICAL = {"speed": "Speed", "ivs": "IVS", "e": "E", "n": "N", "u": "U", "lat": "Lat", "lon": "Lon", "alt": "Alt",
             "driver": "Driver"}  # fmt: skip
LEADER_TYPES = {"human": "HV", "acc": "ACC"}
SPEED_POSITION_RATIO = (0.5, 2.0)  # accepted range of (distance covered) / (speed * dt)
GAP_JUMP = 8.0  # [m] per 0.1 s step beyond the relative speed's share: 80 m/s, far above GNSS noise
#: [m] largest change in one step of (distance between the positions - IVS), which is the two half lengths, a
#: constant: a larger one is an IVS that jumps where the positions do not
IVS_POSITION_JUMP = 1.0
GAP_OPTIONS = ("ivs", "positions")
#: the extraction sets aside a run whose bytes repeat an earlier run's (a campaign copied twice into a release)
SKIP_DUPLICATES = True

#: What :func:`classify` answers for a platoon run; every other answer starts with ``"note: "``.
DATA = "data"
SPEC_SHEET = "note: vehicle specification sheet"
DOCUMENTATION = "note: documentation (README or campaign notes)"
LICENCE = "note: licence or copyright file"
LOOKUP_TABLE = "note: metadata (lookup table of the long-setting vehicles in mixed-setting runs)"
NOT_CSV = "note: not a CSV file"
DOC_SUFFIXES = {".pdf", ".md", ".txt", ".rst", ".html", ".htm", ".doc", ".docx", ".odt", ".rtf"}
LICENCE_NAME = re.compile(r"^(licen[cs]e|copying|copyright)", re.IGNORECASE)


def classify(path: str | Path) -> str:
    """What a file of a release folder is, from its name: :data:`DATA` for a platoon run, else a note.

    Returns:
        ``"data"``, or one of ``"note: vehicle specification sheet"`` (``*specification*``), ``"note: licence or
        copyright file"`` (``LICENSE*``, ``LICENCE*``, ``COPYING*``, ``copyright*``), ``"note: documentation
        (README or campaign notes)"`` (``README*``, ``*notes*``, ``.pdf``, ``.md``, ``.txt``...) and ``"note: not
        a CSV file"``; the ZalaZone lookup table of long-setting vehicles (``Long_setting_vehs_*``) is metadata.
        Only the name is read, so damaged runs still classify as data (and fail to load).
    """
    name = Path(path).name
    stem, suffix = Path(name).stem.lower(), Path(name).suffix.lower()
    if "specification" in stem:
        return SPEC_SHEET
    if stem.startswith("long_setting") or stem.startswith("long setting"):
        return LOOKUP_TABLE
    if LICENCE_NAME.match(name):
        return LICENCE
    if stem.startswith("readme") or "notes" in stem or suffix in DOC_SUFFIXES:
        return DOCUMENTATION
    if suffix != ".csv":
        return NOT_CSV
    return DATA


def is_data_file(path: str | Path) -> bool:
    """True when :func:`classify` takes ``path`` for a platoon run."""
    return classify(path) == DATA


def discover(path: Path) -> list[Path]:
    """Every file under ``path`` (or ``path`` itself): the platoon CSVs and the files beside them (notes, sheets,
    licences, the lookup table), which the extraction sets aside and lists with :func:`classify`'s note.

    Raises:
        DataError: no such path, or a directory without any platoon CSV.
    """
    files = list_files(path, ["*"], "OpenACC platoon CSV files")
    if Path(path).is_file():
        return files
    files = [f for f in files if not f.name.startswith(".")]  # .DS_Store and the like: not part of a release
    if not any(is_data_file(f) for f in files):
        notes = ", ".join(sorted({classify(f)[len("note: ") :] for f in files}))
        raise DataError(f"directory holds no OpenACC platoon CSV files, only: {notes}", path)
    return files


def check_options(options: dict) -> None:
    """Refuse a bad option value once, before any file is read (the driver calls this; so does :func:`load_unit`).

    Raises:
        DataError: ``gap`` not one of :data:`GAP_OPTIONS`, or ``max_fill`` [s] not a finite number >= 0.
    """
    gap = options.get("gap", "ivs")
    if gap not in GAP_OPTIONS:
        raise DataError(f"option gap must be one of {', '.join(GAP_OPTIONS)}, got {gap!r}")
    max_fill = options.get("max_fill", 1.0)
    if isinstance(max_fill, bool) or not isinstance(max_fill, int | float) or not 0 <= max_fill < math.inf:
        raise DataError(f"option max_fill must be a number of seconds >= 0, got {max_fill!r}")


def expand(path: Path) -> Path:
    """The local folder that stands for the input ``path``: a ``.zip`` release unpacked (the driver reads the
    folder and names the files inside the archive), anything else as it is."""
    return expand_zip(path) if path.is_file() and path.suffix.lower() == ".zip" else path


def no_events_hint(criteria: Criteria, options: dict) -> str:
    """Advice when nothing was found."""
    hint = "OpenACC runs are often split by NaN stretches"
    if criteria.require_valid:
        hint += "; criteria.require_valid=False fills stretches up to max_fill seconds"
    if options.get("gap", "ivs") == "ivs":
        hint += "; gap=positions also reads pairs without an IVS column"
    return hint + ", or try a shorter min_duration"


def split_header(path: Path) -> tuple[dict[str, list[str]], list[str], int]:
    """Metadata lines, the header's column names and the number of lines before the header.

    Returns:
        ``(metadata, names, skip)``: metadata maps each key to its values, trailing empty fields dropped (inner
        empty fields stay, so the ``Vehicle_order`` names keep their positions).
    """
    metadata: dict[str, list[str]] = {}
    try:
        if path.stat().st_size == 0:
            raise DataError("empty file (0 bytes)", path)
        with open(path, newline="", encoding="utf-8-sig", errors="replace") as file:
            for skip, fields in enumerate(csv.reader(file)):
                fields = [f.strip() for f in fields]
                if fields and fields[0].lower() == "time":
                    return metadata, fields, skip
                if skip >= MAX_METADATA_LINES:
                    break
                if fields and fields[0]:
                    values = fields[1:]
                    while values and not values[-1]:
                        values.pop()
                    metadata[fields[0]] = values
    except (OSError, csv.Error) as error:
        raise DataError(f"cannot read ({error})", path) from None
    raise DataError("no header line starting with Time (not an OpenACC platoon file?)", path)


def complete_rows(path: Path) -> bytes:
    """The file's bytes, cut before NUL padding (an interrupted copy pads with NUL) at the last complete line."""
    try:
        data = path.read_bytes()
    except OSError as error:
        raise DataError(f"cannot read ({error})", path) from None
    nul = data.find(b"\x00")
    if nul < 0:
        return data
    end = data.rfind(b"\n", 0, nul)
    return data[: end + 1] if end >= 0 else b""


def read_platoon(path: Path) -> tuple[dict[str, list[str]], dict[str, np.ndarray]]:
    """Metadata and columns of one platoon file.

    Returns:
        ``(metadata, columns)``: numeric columns as (N,) float64 (NaN where empty), ``Driver{i}`` as (N,) str,
        under canonical names (``Time``, ``Speed1``, ``IVS1``, ``E1``...).
    """
    metadata, names, skip = split_header(path)
    wanted: dict[str, str] = {}  # canonical -> name in the file
    for name in names:
        match = COLUMN.match(name)
        if name.lower() == "time":
            canonical = "Time"
        elif match:
            canonical = f"{CANONICAL[match.group(1).lower()]}{int(match.group(2))}"
        else:
            continue
        if canonical in wanted:
            raise DataError(f"column {name} appears twice in the header", path)
        wanted[canonical] = name
    if not any(c.startswith("Speed") for c in wanted) and any(n.lower() == "speed" for n in names):
        raise DataError("no leader: a single-vehicle file (one Speed column, no Speed{i} of a platoon)", path)
    types = {name: pa.string() if canonical.startswith("Driver") else pa.float64() for canonical, name in
             wanted.items()}  # fmt: skip
    try:
        table = pacsv.read_csv(
            pa.BufferReader(complete_rows(path)),
            read_options=pacsv.ReadOptions(skip_rows=skip),
            convert_options=pacsv.ConvertOptions(include_columns=list(wanted.values()), column_types=types),
        )
    except (pa.ArrowException, OSError) as error:
        raise DataError(f"cannot read as an OpenACC CSV ({error})", path) from None
    if table.num_rows == 0:
        raise DataError("file has a header but no data rows", path)
    columns = {}
    for canonical, name in wanted.items():
        values = table.column(name).to_numpy(zero_copy_only=False)
        if canonical.startswith("Driver"):
            columns[canonical] = np.array(["" if v is None else str(v).strip() for v in values], dtype=object)
        else:
            columns[canonical] = values.astype(np.float64, copy=False)
    return metadata, columns


def recorded_vehicles(columns: dict[str, np.ndarray], path: Path) -> list[int]:
    """Numbers of the vehicles with a ``Speed{i}`` column, ascending; a file without ``Time`` or any is refused."""
    if "Time" not in columns:
        raise DataError("missing column(s) Time", path)
    vehicles = sorted(int(name[5:]) for name in columns if name.startswith("Speed"))
    if not vehicles:
        raise DataError("missing column(s) Speed1, Speed2 (no Speed{i} columns)", path)
    if len(vehicles) == 1:
        raise DataError(f"no leader: only vehicle {vehicles[0]} is recorded (Speed{vehicles[0]})", path)
    return vehicles


def check_speed_matches_positions(
    columns: dict[str, np.ndarray], vehicles: list[int], step: np.ndarray, path: Path
) -> None:
    """Refuse speeds whose unit disagrees with the positions (km/h moves 3.6 times too fast).

    Args:
        vehicles: the recorded vehicle numbers.
        step: (N-1,) True where row i+1 is one time step after row i.
    """
    travelled = implied = 0.0
    used = 0
    for i in vehicles:
        distance = step_distance(columns, i)
        if distance is None:
            continue
        v = columns[f"Speed{i}"]
        mean_v = (v[:-1] + v[1:]) / 2
        usable = step & np.isfinite(distance) & np.isfinite(mean_v) & (mean_v > 1.0)
        travelled += float(distance[usable].sum())
        implied += float(mean_v[usable].sum()) * DT
        used += int(usable.sum())
    if used < 20:
        return
    ratio = travelled / implied
    low, high = SPEED_POSITION_RATIO
    if not low <= ratio <= high:
        raise DataError(
            f"the Speed columns disagree with the positions: vehicles cover {ratio:.2f} times the distance their "
            "speed implies, so the speeds are not in m/s (km/h?)",
            path,
        )


def fill_short_gaps(x: np.ndarray, frame: np.ndarray, max_samples: int) -> np.ndarray:
    """``x`` with NaN stretches of at most ``max_samples`` consecutive frames filled by linear interpolation.

    Only stretches with a finite value on both sides and no missing time step are filled.
    """
    bad = ~np.isfinite(x)
    if max_samples <= 0 or not bad.any() or bad.all():
        return x
    n = len(x)
    edges = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    inner = (starts > 0) & (stops < n)
    starts, stops = starts[inner], stops[inner]
    contiguous = frame[stops] - frame[starts - 1] == stops - starts + 1
    keep = contiguous & (stops - starts <= max_samples)
    marks = np.zeros(n + 1, dtype=np.int64)
    np.add.at(marks, starts[keep], 1)
    np.add.at(marks, stops[keep], -1)
    fill = np.cumsum(marks)[:n] > 0
    out = x.copy()
    out[fill] = np.interp(frame[fill], frame[~bad], x[~bad])
    return out


def drop_blank_rows(columns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The columns without rows that are empty in every column (separator-only padding lines)."""
    blank = np.ones(len(columns["Time"]), dtype=bool)
    for name, values in columns.items():
        blank &= (values == "") if name.startswith("Driver") else np.isnan(values)
    return columns if not blank.any() else {name: values[~blank] for name, values in columns.items()}


def vehicle_lengths(path: Path, names: list[str], strict: bool) -> dict[int, float]:
    """Length [m] of each named vehicle 1..n that the specification sheets beside ``path`` list.

    Args:
        strict: raise where no sheet gives lengths (``gap="positions"`` needs them); otherwise a missing or
            unreadable sheet just leaves the lengths unknown.
    """
    sheets = side_files(path, SPEC_SHEET)
    known: dict[str, float] = {}
    for sheet in sheets:
        try:
            for key, length in read_lengths(sheet).items():
                known.setdefault(key, length)
        except DataError:
            if strict:
                raise
    if strict and not known:
        raise DataError(
            "gap=positions needs vehicle lengths from a specification sheet (*_veh_specifications.csv) beside "
            "the file; none found",
            path,
        )
    keys = [name_key(name) for name in names]
    return {i: known[key] for i, key in enumerate(keys, start=1) if key and key in known}


def side_files(path: Path, kind: str) -> list[Path]:
    """The files beside ``path`` that :func:`classify` calls ``kind``, sorted (none in an unlistable folder)."""
    try:
        return sorted(p for p in path.parent.iterdir() if classify(p) == kind and p.is_file())
    except OSError:
        return []


def long_setting_vehicles(path: Path) -> set[str] | None:
    """The long-setting vehicles of run ``path`` by the lookup table beside it, None where no table names it."""
    runs = {stem: keys for table in side_files(path, LOOKUP_TABLE) for stem, keys in read_long_setting(table).items()}
    return runs.get(path.stem)


def platoon_pairs(
    columns: dict[str, np.ndarray], vehicles: list[int], gap: str, path: Path
) -> list[tuple[int, int, str]]:
    """The ``(leader, follower, gap source)`` pairs of a file: ``"ivs"``, or ``"positions"`` with that option.

    Raises:
        DataError: no pair of consecutive recorded vehicles with a gap.
    """
    recorded = set(vehicles)
    pairs = []
    for lead in vehicles:
        follow = lead + 1
        if follow not in recorded:
            continue
        kind = position_kind(columns, lead)
        if f"IVS{lead}" in columns:
            pairs.append((lead, follow, "ivs"))
        elif gap == "positions" and kind and kind == position_kind(columns, follow):
            pairs.append((lead, follow, "positions"))
    if not pairs:
        gaps = sorted((name for name in columns if name.startswith("IVS")), key=lambda name: int(name[3:]))
        raise DataError(
            "no vehicle pair i, i+1 with Speed{i}, Speed{i+1} and a gap (IVS{i}"
            + (" or positions" if gap == "positions" else "")
            + f"): vehicles {', '.join(map(str, vehicles))}, gap columns {', '.join(gaps) or 'none'}",
            path,
        )
    return pairs


def read_run(path: Path) -> tuple[dict[str, list[str]], dict[str, np.ndarray], np.ndarray, list[int]]:
    """A platoon file read and checked: time-sorted columns on the 0.1 s grid.

    Returns:
        ``(metadata, columns, frame, vehicles)``: ``frame`` (N,) int64 time step index from the first row,
        ``vehicles`` the recorded vehicle numbers.
    """
    metadata, c = read_platoon(path)
    vehicles = recorded_vehicles(c, path)
    c = drop_blank_rows(c)
    if len(c["Time"]) == 0:
        raise DataError("file has a header but only empty data rows", path)
    require_finite(c["Time"], "Time", path)
    check_plausible(path, duration=float(np.ptp(c["Time"])), what="column Time")
    order = np.argsort(c["Time"], kind="stable")
    c = {name: values[order] for name, values in c.items()}
    ticks = (c["Time"] - c["Time"][0]) / DT
    frame = np.round(ticks).astype(np.int64)
    if np.abs(ticks - frame).max() > 0.1:
        raise DataError(f"Time is not on a {DT:g} s grid (10 Hz)", path)
    if (np.diff(frame) == 0).any():
        raise DataError("Time repeats a value", path)
    for i in vehicles:  # the raw values: a column of the other sign must not pass as a store of 0 m/s
        c[f"Speed{i}"] = speed_along_travel(path, c[f"Speed{i}"], what=f"column Speed{i}")
    check_speed_matches_positions(c, vehicles, np.diff(frame) == 1, path)
    return metadata, c, frame, vehicles


def load_unit(path: Path, criteria: Criteria, *, max_fill: float = 1.0, gap: str = "ivs") -> list[Event]:
    """Events of one OpenACC platoon file: one per run of each consecutive vehicle pair.

    Args:
        path: the CSV file.
        criteria: extraction criteria.
        max_fill: longest NaN stretch [s] filled by linear interpolation when ``criteria.require_valid`` is
            False; ignored otherwise.
        gap: ``"ivs"`` reads the pairs with an ``IVS`` column; ``"positions"`` also reads the pairs without one,
            with the gap from the positions and the specification sheet's lengths (module docstring).

    Returns:
        Events ordered by pair (1-2, 2-3, ...), then time.

    Raises:
        DataError: a file that is not a platoon run, or a damaged one (the message names the file).
    """
    check_options({"max_fill": max_fill, "gap": gap})
    if not is_data_file(path):
        raise DataError(f"{classify(path)[len('note: ') :]}, not an OpenACC platoon run", path)
    metadata, c, frame, vehicles = read_run(path)
    recording = run_name(path)
    pairs = platoon_pairs(c, vehicles, gap, path)
    names = vehicle_names(metadata, vehicles[-1])
    ids = vehicle_ids(names)
    uses_positions = any(source == "positions" for _, _, source in pairs)
    lengths = vehicle_lengths(path, names, strict=uses_positions)
    long_setting = long_setting_vehicles(path)
    max_samples = 0 if criteria.require_valid else round(max_fill / DT)
    events = []
    for lead, follow, source in pairs:
        if source == "ivs":  # the whole column: a corrupt value must not hide in a run too short to keep
            raw_gap = c[f"IVS{lead}"]
            check_plausible(path, gap=raw_gap, what=f"column IVS{lead}")
        elif lead in lengths and follow in lengths:
            raw_gap = position_distance(c, lead, follow) - 0.5 * (lengths[lead] + lengths[follow])
        else:
            continue  # the sheet does not list one of the two vehicles: no gap
        arrays = [fill_short_gaps(x, frame, max_samples) for x in (raw_gap, c[f"Speed{follow}"], c[f"Speed{lead}"])]
        driver = c.get(f"Driver{lead}")
        marker = "positions/" if source == "positions" else ""
        both = source == "ivs" and position_kind(c, lead) and position_kind(c, lead) == position_kind(c, follow)
        centre = position_distance(c, lead, follow) if both else None
        for start, stop, leader_type in pair_runs(arrays, frame, driver, criteria, centre):
            rows = slice(start, stop)
            events.append(
                Event(
                    event_id=f"openacc/{recording}/{ids[follow - 1]}-{ids[lead - 1]}/{marker}{frame[start]}",
                    source="openacc",
                    recording=recording,
                    follower_id=ids[follow - 1],
                    leader_id=ids[lead - 1],
                    dt=DT,
                    t0=float(c["Time"][start]),
                    gap=arrays[0][rows],
                    v_follower=arrays[1][rows],
                    v_leader=arrays[2][rows],
                    follower_length=lengths.get(follow, math.nan),
                    leader_length=lengths.get(lead, math.nan),
                    leader_type=leader_type,
                    meta=event_meta(metadata, names[follow - 1], long_setting),
                )
            )
    check_events(path, events)
    return events


def run_name(path: Path) -> str:
    """``<campaign>/<stem>``: the campaign folder keeps runs of two campaigns apart (``Casale/part4.csv`` and
    ``JRC_low_speed/part4.csv``); a file with no folder above it is just its stem."""
    campaign = path.parent.name
    return f"{campaign}/{path.stem}" if campaign else path.stem


def jump_segments(arrays: list[np.ndarray], frame: np.ndarray, centre: np.ndarray | None) -> np.ndarray:
    """(N,) int64 segment number of each row, one more after each step where a pair's gap jumps: its change
    departs from the relative speed's by more than :data:`GAP_JUMP`, or from the positions' by more than
    :data:`IVS_POSITION_JUMP`.

    Args:
        arrays: (N,) gap [m], follower speed [m/s], leader speed [m/s].
        frame: (N,) time step index.
        centre: (N,) distance between the two vehicles' positions [m] where the gap is IVS and both have
            positions, else None.
    """
    gap, v_follower, v_leader = arrays
    closing = (v_leader - v_follower) * DT
    with np.errstate(invalid="ignore"):  # NaN steps are no jump: NaN samples break runs anyway
        jump = np.abs(np.diff(gap) - (closing[:-1] + closing[1:]) / 2) > GAP_JUMP
        if centre is not None:
            jump |= np.abs(np.diff(centre - gap)) > IVS_POSITION_JUMP
    return np.concatenate([[0], np.cumsum(jump & (np.diff(frame) == 1))])


def pair_runs(
    arrays: list[np.ndarray],
    frame: np.ndarray,
    driver: np.ndarray | None,
    criteria: Criteria,
    centre: np.ndarray | None = None,
) -> list[tuple[int, int, str]]:
    """``(start, stop, leader_type)`` of each run of one pair.

    Args:
        arrays: (N,) gap [m], follower speed [m/s], leader speed [m/s] of the pair.
        frame: (N,) time step index.
        driver: (N,) the leader's ``Driver`` cells, or None: a driver change starts a new run.
        centre: (N,) distance between the positions [m], or None (:func:`jump_segments`): a jump of the gap
            starts a new run.
    """
    gap, v_follower, v_leader = arrays
    segment = jump_segments(arrays, frame, centre)
    with np.errstate(invalid="ignore"):
        ok = (gap > criteria.min_gap) & (v_follower >= 0) & (v_leader >= 0)  # False at NaN
    keys = [segment] if driver is None else [segment, np.unique(driver, return_inverse=True)[1].reshape(-1)]
    runs = []
    for start, stop in find_runs(frame, keys, ok, criteria.min_samples(DT)):
        leader_type = "" if driver is None else LEADER_TYPES.get(driver[start].lower(), driver[start])
        runs.append((start, stop, leader_type))
    return runs
