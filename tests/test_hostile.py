"""Hostile input: every loader, the event store and the checkpoint, fed truncated, bit-flipped, reshuffled,
rescaled and crafted files.

Each case must end in one of two outcomes: a clean error (an ``EditFollowerError`` whose message names the file),
or a valid store (every stored value plausible by :mod:`editfollower.data.plausibility`, the events round-trip
through the event store). Never another exception type, an implausible stored value, code run from a file, or a
stray file in the input or output folder. The explicit cases are parametrized; the properties corrupt the same
files at random with ``hypothesis`` (a fixed number of examples, derandomized, so every run is the same). The
count of each outcome is printed at the end of the module.
"""

from __future__ import annotations

import math
import pickle
import tempfile
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from editfollower.bundled import bundled
from editfollower.core.errors import DataError, EditFollowerError
from editfollower.core.types import Event
from editfollower.data import Criteria, load_events, tfrecord, waymo_protos
from editfollower.data.plausibility import check_events
from editfollower.data.store import events_to_table, read_events, write_events
from editfollower.data.windows import Normalization, make_windows
from editfollower.models import ModelConfig, build_model
from editfollower.models.checkpoint import checkpoint_payload, load_checkpoint, save_checkpoint
from tests.helpers import make_event
from tests.test_data_follownet import event as follownet_event
from tests.test_data_follownet import save_objects
from tests.test_data_highd import CRITERIA as HIGHD_CRITERIA
from tests.test_data_ngsim import Scene, pair
from tests.test_data_ngsim import write as write_ngsim
from tests.test_data_openacc import platoon
from tests.test_data_openacc import write as write_openacc
from tests.test_data_waymo import N_FRAMES as WAYMO_FRAMES
from tests.test_data_waymo import TRACKS as MOTION_TRACKS
from tests.test_data_waymo import make_frame, make_scenario

CLEAN, VALID = "clean error", "valid store"
OUTCOMES: Counter[str] = Counter()
FHWA_PAIR = bundled("fhwa").path / "HV" / "run-1-veh-68-pair-100.csv"  # 546 samples, one event
MOTION_CRITERIA = Criteria(min_duration=8.0)
PROPERTY = settings(
    max_examples=20,
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)


@pytest.fixture(scope="module", autouse=True)
def report_outcomes(request):
    """Print how many cases ended in each outcome once the module's tests have run."""
    yield
    plugins = request.config.pluginmanager
    reporter, capture = plugins.get_plugin("terminalreporter"), plugins.get_plugin("capturemanager")
    if reporter is not None and capture is not None:
        with capture.global_and_fixture_disabled():  # teardown output is captured otherwise
            reporter.write_line(f"\nhostile input outcomes: {dict(sorted(OUTCOMES.items()))}")


def snapshot(folder: Path) -> set[str]:
    """Relative paths of every file under ``folder`` (empty when it does not exist)."""
    return {str(p.relative_to(folder)) for p in folder.rglob("*")} if folder.exists() else set()


def settle(load: Callable[[], list[Event]], case: Path, *names: str) -> str:
    """Run one case: ``load()`` reads files under ``case / "in"``; return its outcome, failing on any other end.

    Args:
        load: reads the (corrupted) input and returns the events it would store.
        case: the case's folder; a valid result is written to ``case / "out" / "events.parquet"``.
        names: file names, one of which a clean error must name.
    """
    inputs = snapshot(case / "in")
    try:
        events = load()
    except EditFollowerError as error:
        assert any(name in str(error) for name in names), f"{type(error).__name__} names none of {names}: {error}"
        outcome = CLEAN
    else:
        check_events(case / "in", events)  # every stored value plausible
        assert all(math.isfinite(e.t0) for e in events)
        store = write_events(case / "out" / "events.parquet", events)
        assert read_events(store) == events
        outcome = VALID
    assert snapshot(case / "in") == inputs, "a file appeared or vanished in the input folder"
    assert snapshot(case / "out") <= {"events.parquet"}, "a stray file in the output folder"
    OUTCOMES[outcome] += 1
    return outcome


# ----------------------------------------------------------------------------------------------- corruptions


def truncate(data: bytes, fraction: float) -> bytes:
    """The first ``fraction`` of ``data``."""
    return data[: int(len(data) * fraction)]


def flip(data: bytes, fraction: float, bit: int = 0) -> bytes:
    """``data`` with one bit flipped at ``fraction`` of its length."""
    if not data:
        return data
    out = bytearray(data)
    out[min(int(len(data) * fraction), len(data) - 1)] ^= 1 << bit
    return bytes(out)


def split_csv(data: bytes) -> tuple[list[str], list[list[str]]]:
    """Header cells and data rows of a plain (unquoted) CSV."""
    lines = data.decode("utf-8", errors="surrogateescape").rstrip("\n").split("\n")
    return lines[0].split(","), [line.split(",") for line in lines[1:]]


def join_csv(header: list[str], rows: list[list[str]]) -> bytes:
    """The CSV of ``header`` and ``rows``."""
    text = "\n".join(",".join(cells) for cells in [header, *rows]) + "\n"
    return text.encode("utf-8", errors="surrogateescape")


def row_at(rows: list, fraction: float) -> int:
    """The row at ``fraction`` of ``rows``."""
    return min(int(fraction * len(rows)), len(rows) - 1)


def drop_row(data: bytes, fraction: float) -> bytes:
    """``data`` without the data row at ``fraction`` of the rows."""
    header, rows = split_csv(data)
    if rows:
        del rows[row_at(rows, fraction)]
    return join_csv(header, rows)


def duplicate_row(data: bytes, fraction: float) -> bytes:
    """``data`` with the data row at ``fraction`` of the rows written twice."""
    header, rows = split_csv(data)
    i = row_at(rows, fraction)
    return join_csv(header, rows[: i + 1] + rows[i:])


def column_index(header: list[str], column: str | int) -> int:
    """Index of a column given by name or by any integer (taken modulo the column count)."""
    return header.index(column) if isinstance(column, str) else column % len(header)


def drop_column(data: bytes, column: str | int) -> bytes:
    """``data`` without one column (header and cells)."""
    header, rows = split_csv(data)
    j = column_index(header, column)
    return join_csv(header[:j] + header[j + 1 :], [row[:j] + row[j + 1 :] for row in rows])


def duplicate_column(data: bytes, column: str | int) -> bytes:
    """``data`` with one column repeated at the end, under the same name."""
    header, rows = split_csv(data)
    j = column_index(header, column)
    return join_csv([*header, header[j]], [[*row, row[j]] if j < len(row) else row for row in rows])


def scale_column(data: bytes, column: str | int, factor: float) -> bytes:
    """Every numeric cell of a column times ``factor`` (others unchanged)."""
    header, rows = split_csv(data)
    j = column_index(header, column)
    for row in rows:
        try:
            row[j] = repr(float(row[j]) * factor)
        except (ValueError, IndexError):
            continue
    return join_csv(header, rows)


def set_cell(data: bytes, column: str, fraction: float, value: str) -> bytes:
    """``data`` with the cell of ``column`` in the row at ``fraction`` set to ``value`` (a whole file)."""
    header, rows = split_csv(data)
    rows[row_at(rows, fraction)][header.index(column)] = value
    return join_csv(header, rows)


CSV_OPS: dict[str, Callable[..., bytes]] = {
    "truncate": truncate,
    "flip": flip,
    "drop_row": drop_row,
    "duplicate_row": duplicate_row,
    "drop_column": drop_column,
    "duplicate_column": duplicate_column,
    "scale": scale_column,
}
fractions = st.floats(0.0, 1.0)
csv_corruption = st.one_of(
    st.tuples(st.just("truncate"), fractions),
    st.tuples(st.just("flip"), fractions, st.integers(0, 7)),
    st.tuples(st.just("drop_row"), fractions),
    st.tuples(st.just("duplicate_row"), fractions),
    st.tuples(st.just("drop_column"), st.integers(0, 63)),
    st.tuples(st.just("duplicate_column"), st.integers(0, 63)),
    st.tuples(st.just("scale"), st.integers(0, 63), st.sampled_from([1000.0, -1.0, 1e-3, 3.6, 1e300])),
)
binary_corruption = st.one_of(
    st.tuples(st.just("truncate"), fractions),
    st.tuples(st.just("flip"), fractions, st.integers(0, 7)),
)


def corrupt(data: bytes, operations: list[tuple]) -> bytes:
    """``data`` after each ``(name, *arguments)`` of ``operations`` in turn (names of :data:`CSV_OPS`)."""
    for name, *arguments in operations:
        data = CSV_OPS[name](data, *arguments)
    return data


def put(case: Path, files: dict[str, bytes]) -> Path:
    """Write ``files`` (relative name -> content) under ``case / "in"``; return that folder."""
    folder = case / "in"
    folder.mkdir(parents=True, exist_ok=True)
    for name, content in files.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(content)
    return folder


# ------------------------------------------------------------------------------------------ pristine inputs


@pytest.fixture(scope="module")
def fhwa_bytes() -> bytes:
    """The bundled FHWA pair file."""
    return FHWA_PAIR.read_bytes()


@pytest.fixture(scope="module")
def ngsim_bytes(tmp_path_factory) -> bytes:
    """An NGSIM portal CSV: a leader and two followers for 20 s."""
    scene = pair(Scene())
    scene.drive(3, range(100, 300), 100.0, 50.0, preceding=2, length=16.0)  # a second follower, 35 ft behind
    return write_ngsim(tmp_path_factory.mktemp("ngsim") / "a.csv", [scene]).read_bytes()


@pytest.fixture(scope="module")
def follownet_files(tmp_path_factory) -> dict[str, bytes]:
    """An object array of two events and a stacked (N, 4, T) array of two."""
    folder = tmp_path_factory.mktemp("follownet")
    objects = save_objects(folder / "objects.npy", [follownet_event(200), follownet_event(180, gap=30.0)])
    stacked = folder / "stacked.npy"
    np.save(stacked, np.stack([follownet_event(375).T, follownet_event(375, gap=40.0).T]))
    return {"objects.npy": objects.read_bytes(), "stacked.npy": stacked.read_bytes()}


@pytest.fixture(scope="module")
def waymo_bytes(tmp_path_factory) -> dict[str, bytes]:
    """The simulated perception segment and Motion scenario file of tests/test_data_waymo.py."""
    messages = waymo_protos.messages()
    folder = tmp_path_factory.mktemp("waymo")
    segment = folder / "segment-sim_0001_with_camera_labels.tfrecord"
    tfrecord.write_records(segment, [make_frame(k, messages) for k in range(WAYMO_FRAMES)])
    motion = folder / "training.tfrecord-00000-of-01000"
    tfrecord.write_records(motion, [make_scenario(messages, "scn-a", MOTION_TRACKS)])
    return {"perception": segment.read_bytes(), "motion": motion.read_bytes()}


@pytest.fixture(scope="module")
def store_bytes(tmp_path_factory) -> bytes:
    """An event store of three FHWA events."""
    events = load_events("fhwa", bundled("fhwa").path / "HV", progress=False)[:3]
    return write_events(tmp_path_factory.mktemp("store") / "events.parquet", events).read_bytes()


@pytest.fixture(scope="module")
def checkpoint_bytes(tmp_path_factory) -> bytes:
    """A checkpoint of a small LSTM."""
    events = [make_event(f"test/r{i}/{i}-x/0", n=60, recording=f"r{i}", follower=str(i), seed=i) for i in range(2)]
    windows = make_windows(events, history_s=1.0, horizon_s=2.0, stride_s=1.0)
    model = build_model(ModelConfig("lstm", hidden=4), Normalization.fit(windows))
    path = tmp_path_factory.mktemp("checkpoint") / "model.pt"
    return save_checkpoint(path, checkpoint_payload(model, {"epochs": 1}, "fingerprint")).read_bytes()


# --------------------------------------------------------------------------------------------------- FHWA

FHWA_CASES = {
    **{f"truncate-{f:g}": ("truncate", f) for f in (0.0, 0.02, 0.3, 0.5, 0.77, 0.999)},
    **{f"flip-{f:g}-bit{b}": ("flip", f, b) for f, b in ((0.0, 0), (0.01, 5), (0.25, 1), (0.5, 3), (0.9, 6))},
    **{f"drop-row-{f:g}": ("drop_row", f) for f in (0.0, 0.5, 1.0)},
    **{f"duplicate-row-{f:g}": ("duplicate_row", f) for f in (0.5, 1.0)},
    **{f"drop-{c}": ("drop_column", c) for c in ("vFollowerReal", "spacing", "timestamp", "leader_id")},
    "duplicate-vLeaderReal": ("duplicate_column", "vLeaderReal"),
    **{f"scale-{c}-x{k:g}": ("scale", c, k) for c in ("vFollowerReal", "spacing", "timestamp") for k in (1000.0, -1.0)},
    "scale-aLeaderReal-x1000": ("scale", "aLeaderReal", 1000.0),
}


@pytest.mark.parametrize("operation", FHWA_CASES.values(), ids=FHWA_CASES.keys())
def test_fhwa_corrupted(tmp_path, fhwa_bytes, operation):
    path = put(tmp_path, {"HV/pair.csv": corrupt(fhwa_bytes, [operation])}) / "HV" / "pair.csv"
    settle(lambda: load_events("fhwa", path, progress=False), tmp_path, "pair.csv")


FHWA_BEYOND_PHYSICS = {
    "negative-speed": ("vFollowerReal", "-5.0", "speed -5 m/s"),
    "gap-1e308": ("spacing", "1e308", "gap 1e\\+308 m"),
    "acceleration-500": ("aLeaderReal", "500", "acceleration 500 m/s"),
    "acceleration-1e308": ("aFollowerReal", "1e308", "acceleration 1e\\+308"),
    "speed-infinite": ("vLeaderReal", "inf", "vLeaderReal has 1 NaN or infinite"),
    "timestamp-1e308": ("timestamp", "1e308", "timestamp 1e\\+308 s is not on the 0.1 s grid"),
}


@pytest.mark.parametrize(("column", "value", "message"), FHWA_BEYOND_PHYSICS.values(), ids=FHWA_BEYOND_PHYSICS.keys())
def test_fhwa_value_beyond_physics_is_a_corrupt_file(tmp_path, fhwa_bytes, column, value, message):
    path = put(tmp_path, {"pair.csv": set_cell(fhwa_bytes, column, 0.5, value)}) / "pair.csv"
    with pytest.raises(DataError, match=message):
        load_events("fhwa", path, progress=False)
    assert settle(lambda: load_events("fhwa", path, progress=False), tmp_path, "pair.csv") == CLEAN


@PROPERTY
@given(operations=st.lists(csv_corruption, min_size=1, max_size=3))
def test_fhwa_property(fhwa_bytes, operations):
    with tempfile.TemporaryDirectory() as folder:
        case = Path(folder)
        path = put(case, {"pair.csv": corrupt(fhwa_bytes, operations)}) / "pair.csv"
        settle(lambda: load_events("fhwa", path, progress=False), case, "pair.csv")


# -------------------------------------------------------------------------------------------------- highD

HIGHD_CASES = {
    **{f"tracks-truncate-{f:g}": ("01_tracks.csv", ("truncate", f)) for f in (0.0, 0.4, 0.999)},
    **{f"tracks-flip-{f:g}": ("01_tracks.csv", ("flip", f, 2)) for f in (0.0, 0.3, 0.8)},
    "tracks-drop-row": ("01_tracks.csv", ("drop_row", 0.5)),
    "tracks-duplicate-row": ("01_tracks.csv", ("duplicate_row", 0.5)),
    "tracks-drop-xVelocity": ("01_tracks.csv", ("drop_column", "xVelocity")),
    "tracks-duplicate-x": ("01_tracks.csv", ("duplicate_column", "x")),
    "tracks-xVelocity-x1000": ("01_tracks.csv", ("scale", "xVelocity", 1000.0)),
    "tracks-xVelocity-x-1": ("01_tracks.csv", ("scale", "xVelocity", -1.0)),
    "tracks-xAcceleration-x1000": ("01_tracks.csv", ("scale", "xAcceleration", 1000.0)),
    "tracks-x-x1000": ("01_tracks.csv", ("scale", "x", 1000.0)),
    "tracksMeta-truncate": ("01_tracksMeta.csv", ("truncate", 0.5)),
    "tracksMeta-drop-row": ("01_tracksMeta.csv", ("drop_row", 0.5)),
    "tracksMeta-width-x-1": ("01_tracksMeta.csv", ("scale", "width", -1.0)),
    "recordingMeta-frameRate-x1e9": ("01_recordingMeta.csv", ("scale", "frameRate", 1e9)),
    "recordingMeta-frameRate-x1e-3": ("01_recordingMeta.csv", ("scale", "frameRate", 1e-3)),
    "recordingMeta-frameRate-x-1": ("01_recordingMeta.csv", ("scale", "frameRate", -1.0)),
}


#: the files of one recording: an error about any of them names it
HIGHD_FILES = ("01_tracks.csv", "01_tracksMeta.csv", "01_recordingMeta.csv")


def load_highd(tracks: Path) -> list[Event]:
    """The events of the recording of ``tracks`` (4 s criteria: the simulated recording lasts 16 s)."""
    return load_events("highd", tracks, HIGHD_CRITERIA, progress=False)


@pytest.mark.parametrize(("name", "operation"), HIGHD_CASES.values(), ids=HIGHD_CASES.keys())
def test_highd_corrupted(tmp_path, highd_files, name, operation):
    files = dict(highd_files)
    files[name] = corrupt(files[name], [operation])
    tracks = put(tmp_path, files) / "01_tracks.csv"
    settle(lambda: load_highd(tracks), tmp_path, *HIGHD_FILES)


def test_highd_acceleration_beyond_physics_is_a_corrupt_file(tmp_path, highd_files):
    files = dict(highd_files)
    files["01_tracks.csv"] = set_cell(files["01_tracks.csv"], "xAcceleration", 0.3, "1e308")
    tracks = put(tmp_path, files) / "01_tracks.csv"
    with pytest.raises(DataError, match=r"01_tracks\.csv: column xAcceleration has acceleration 1e\+308 m/s\^2"):
        load_highd(tracks)
    assert settle(lambda: load_highd(tracks), tmp_path, "01_tracks.csv") == CLEAN


@settings(PROPERTY, max_examples=8)
@given(name=st.sampled_from(["01_tracks.csv", "01_tracksMeta.csv"]), operations=st.lists(csv_corruption, max_size=2))
def test_highd_property(highd_files, name, operations):
    with tempfile.TemporaryDirectory() as folder:
        case = Path(folder)
        files = dict(highd_files)
        files[name] = corrupt(files[name], operations)
        tracks = put(case, files) / "01_tracks.csv"
        settle(lambda: load_highd(tracks), case, *HIGHD_FILES)


# -------------------------------------------------------------------------------------------------- NGSIM

NGSIM_CASES = {
    **{f"truncate-{f:g}": ("truncate", f) for f in (0.0, 0.5, 0.999)},
    **{f"flip-{f:g}": ("flip", f, 4) for f in (0.0, 0.2, 0.6)},
    "drop-row": ("drop_row", 0.4),
    "duplicate-row-verbatim": ("duplicate_row", 0.4),
    "drop-Local_Y": ("drop_column", "Local_Y"),
    "duplicate-v_Vel": ("duplicate_column", "v_Vel"),
    "v_Vel-x1000": ("scale", "v_Vel", 1000.0),
    "v_Vel-x-1": ("scale", "v_Vel", -1.0),
    "Local_Y-x1000": ("scale", "Local_Y", 1000.0),
    "Space_Headway-x-1": ("scale", "Space_Headway", -1.0),
    "Frame_ID-x1e300": ("scale", "Frame_ID", 1e300),
    "Vehicle_ID-x1e300": ("scale", "Vehicle_ID", 1e300),
}


@pytest.mark.parametrize("operation", NGSIM_CASES.values(), ids=NGSIM_CASES.keys())
def test_ngsim_corrupted(tmp_path, ngsim_bytes, operation):
    path = put(tmp_path, {"a.csv": corrupt(ngsim_bytes, [operation])}) / "a.csv"
    settle(lambda: load_events("ngsim", path, progress=False), tmp_path, "a.csv")


def test_ngsim_conflicting_duplicate_row_is_a_corrupt_file(tmp_path, ngsim_bytes):
    header, rows = split_csv(ngsim_bytes)
    twin = list(rows[150])
    twin[header.index("Local_Y")] = repr(float(twin[header.index("Local_Y")]) + 3.0)  # same time, 3 ft further
    path = put(tmp_path, {"a.csv": join_csv(header, [*rows, twin])}) / "a.csv"
    with pytest.raises(DataError, match=r"a\.csv: vehicle \d+ has two different rows at frame \d+ .*: Local_Y is"):
        load_events("ngsim", path, progress=False)
    assert settle(lambda: load_events("ngsim", path, progress=False), tmp_path, "a.csv") == CLEAN


def test_ngsim_acceleration_beyond_physics_is_a_corrupt_file(tmp_path, ngsim_bytes):
    path = put(tmp_path, {"a.csv": set_cell(ngsim_bytes, "v_Acc", 0.5, "1e308")}) / "a.csv"
    with pytest.raises(DataError, match=r"a\.csv: column v_Acc has acceleration 3\.048e\+307 m/s\^2"):
        load_events("ngsim", path, progress=False)
    assert settle(lambda: load_events("ngsim", path, progress=False), tmp_path, "a.csv") == CLEAN


@settings(PROPERTY, max_examples=15)
@given(operations=st.lists(csv_corruption, min_size=1, max_size=3))
def test_ngsim_property(ngsim_bytes, operations):
    with tempfile.TemporaryDirectory() as folder:
        case = Path(folder)
        path = put(case, {"a.csv": corrupt(ngsim_bytes, operations)}) / "a.csv"
        settle(lambda: load_events("ngsim", path, progress=False), case, "a.csv")


# ------------------------------------------------------------------------------------ FollowNet / TransFollower


class RunsCode:
    """An object whose pickle runs code that creates ``marker``: what a crafted release would hold."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return exec, (f"open({str(self.marker)!r}, 'w').close()",)


def crafted_npy(path: Path, marker: Path, inside_array: bool) -> Path:
    """A .npy whose pickle would create ``marker``: the object itself, or one entry of an object array."""
    if inside_array:
        array = np.empty(2, dtype=object)
        array[0], array[1] = follownet_event(200), RunsCode(marker)
        np.save(path, array, allow_pickle=True)
        return path
    with open(path, "wb") as file:
        np.lib.format.write_array_header_1_0(file, {"descr": "|O", "fortran_order": False, "shape": (1,)})
        pickle.dump(RunsCode(marker), file, protocol=3)
    return path


@pytest.mark.parametrize("inside_array", [False, True], ids=["pickle-instead-of-array", "entry-of-object-array"])
def test_follownet_crafted_pickle_is_refused_and_runs_nothing(tmp_path, inside_array):
    marker = tmp_path / "marker"
    path = crafted_npy(put(tmp_path, {}) / "release.npy", marker, inside_array)
    with pytest.raises(DataError, match=r"release\.npy: refused: the object array's pickle asks for builtins\.exec"):
        load_events("follownet", path, progress=False)
    assert settle(lambda: load_events("follownet", path, progress=False), tmp_path, "release.npy") == CLEAN
    assert not marker.exists()
    np.load(path, allow_pickle=True)  # the file is live: NumPy's own unpickler runs it
    assert marker.exists()


FOLLOWNET_CASES = {
    **{
        f"{name}-truncate-{f:g}": (name, ("truncate", f)) for name in ("objects.npy", "stacked.npy") for f in (0.3, 0.9)
    },
    **{
        f"{name}-flip-{f:g}": (name, ("flip", f, 3))
        for name in ("objects.npy", "stacked.npy")
        for f in (0.0, 0.05, 0.5)
    },
    "stacked-header-flip": ("stacked.npy", ("flip", 0.002, 1)),
    "empty": ("objects.npy", ("truncate", 0.0)),
}


@pytest.mark.parametrize(("name", "operation"), FOLLOWNET_CASES.values(), ids=FOLLOWNET_CASES.keys())
def test_follownet_corrupted(tmp_path, follownet_files, name, operation):
    path = put(tmp_path, {name: corrupt(follownet_files[name], [operation])}) / name
    settle(lambda: load_events("follownet", path, progress=False), tmp_path, name)


@pytest.mark.parametrize(
    ("column", "factor"), [(0, 1e306), (0, -1000.0), (1, 1000.0), (3, -1.0)], ids=["gap", "gap-neg", "v_f", "v_l"]
)
def test_follownet_scaled_column(tmp_path, column, factor):
    rows = follownet_event(200)
    rows[:, column] *= factor
    rows[:, 2] = rows[:, 3] - rows[:, 1]  # keep the relative speed consistent: only the scale is wrong
    path = save_objects(put(tmp_path, {}) / "a.npy", [rows])
    assert settle(lambda: load_events("follownet", path, progress=False), tmp_path, "a.npy") == CLEAN


def test_follownet_implausible_dt_option(tmp_path, follownet_files):
    path = put(tmp_path, {"objects.npy": follownet_files["objects.npy"]}) / "objects.npy"
    with pytest.raises(DataError, match=r"objects\.npy: the sample period dt has time step 5 s"):
        load_events("follownet", path, progress=False, dt=5.0)


@PROPERTY
@given(name=st.sampled_from(["objects.npy", "stacked.npy"]), operations=st.lists(binary_corruption, min_size=1))
def test_follownet_property(follownet_files, name, operations):
    with tempfile.TemporaryDirectory() as folder:
        case = Path(folder)
        path = put(case, {name: corrupt(follownet_files[name], operations)}) / name
        settle(lambda: load_events("follownet", path, progress=False), case, name)


# ------------------------------------------------------------------------------------------------ OpenACC


@pytest.fixture(scope="module")
def openacc_bytes(tmp_path_factory) -> bytes:
    """An OpenACC platoon CSV of three vehicles (tests/test_data_openacc.py's writer)."""
    return write_openacc(tmp_path_factory.mktemp("openacc") / "ASta_040719_platoon5.csv", platoon()).read_bytes()


OPENACC_LINES = {
    **{f"truncate-{f:g}": ("truncate", f) for f in (0.0, 0.01, 0.5, 0.999)},
    **{f"flip-{f:g}": ("flip", f, 3) for f in (0.0, 0.02, 0.4, 0.9)},
    "drop-line": ("drop_row", 0.5),
    "duplicate-line": ("duplicate_row", 0.5),
    "duplicate-metadata-line": ("duplicate_row", 0.0),
}


@pytest.mark.parametrize("operation", OPENACC_LINES.values(), ids=OPENACC_LINES.keys())
def test_openacc_corrupted(tmp_path, openacc_bytes, operation):
    path = put(tmp_path, {"platoon.csv": corrupt(openacc_bytes, [operation])}) / "platoon.csv"
    settle(lambda: load_events("openacc", path, progress=False), tmp_path, "platoon.csv")


OPENACC_COLUMNS = {
    "Speed2-x1000": ("Speed2", 1000.0),
    "Speed1-x-1": ("Speed1", -1.0),
    "IVS1-x1e306": ("IVS1", 1e306),
    "IVS2-x-1": ("IVS2", -1.0),
    "E2-x1000": ("E2", 1000.0),
    "Time-x1000": ("Time", 1000.0),
    "Time-x-1": ("Time", -1.0),
}


@pytest.mark.parametrize(("column", "factor"), OPENACC_COLUMNS.values(), ids=OPENACC_COLUMNS.keys())
def test_openacc_scaled_column(tmp_path, column, factor):
    cols = platoon()
    cols[column] = cols[column] * factor
    path = write_openacc(put(tmp_path, {}) / "platoon.csv", cols)
    settle(lambda: load_events("openacc", path, progress=False), tmp_path, "platoon.csv")


@settings(PROPERTY, max_examples=15)
@given(operations=st.lists(binary_corruption, min_size=1, max_size=3))
def test_openacc_property(openacc_bytes, operations):
    with tempfile.TemporaryDirectory() as folder:
        case = Path(folder)
        path = put(case, {"platoon.csv": corrupt(openacc_bytes, operations)}) / "platoon.csv"
        settle(lambda: load_events("openacc", path, progress=False), case, "platoon.csv")


# -------------------------------------------------------------------------------------------------- Waymo


def edit_records(data: bytes, kind: str, edit: Callable, folder: Path) -> bytes:
    """A TFRecord file of ``kind`` messages, each passed through ``edit(message)``, re-serialized."""
    messages = waymo_protos.messages()
    source, target = folder / "source.tfrecord", folder / "target.tfrecord"
    source.write_bytes(data)
    records = []
    for record in tfrecord.iter_records(source):
        message = getattr(messages, kind).FromString(record)
        edit(message)
        records.append(message.SerializeToString())
    tfrecord.write_records(target, records)
    out = target.read_bytes()
    source.unlink()
    target.unlink()
    return out


def set_label(field: str, value: float) -> Callable:
    """An edit setting ``metadata.<field>`` of each frame's first vehicle label."""
    return lambda frame: setattr(next(x for x in frame.laser_labels if x.type == 1).metadata, field, value)


def set_velocity(value: float) -> Callable:
    """An edit setting ``velocity_x`` of the first track's state 40 (a scenario's vehicle)."""
    return lambda scenario: setattr(scenario.tracks[0].states[40], "velocity_x", value)


WAYMO_NAMES = {"perception": "segment-sim_0001_with_camera_labels.tfrecord", "motion": "training.tfrecord-00000"}


def load_waymo(kind: str, path: Path) -> list[Event]:
    """The events of a perception segment or a Motion scenario file (8 s criteria: scenarios last 9.1 s)."""
    if kind == "perception":
        return load_events("waymo", path, progress=False)
    return load_events("waymo-motion", path, MOTION_CRITERIA, progress=False)


WAYMO_CASES = {
    **{f"{kind}-truncate-{f:g}": (kind, ("truncate", f)) for kind in WAYMO_NAMES for f in (0.0, 0.5)},
    **{f"{kind}-flip-{f:g}": (kind, ("flip", f, 6)) for kind in WAYMO_NAMES for f in (0.001, 0.6)},
}


@pytest.mark.parametrize(("kind", "operation"), WAYMO_CASES.values(), ids=WAYMO_CASES.keys())
def test_waymo_corrupted(tmp_path, waymo_bytes, kind, operation):
    name = WAYMO_NAMES[kind]
    path = put(tmp_path, {name: corrupt(waymo_bytes[kind], [operation])}) / name
    settle(lambda: load_waymo(kind, path), tmp_path, name)


WAYMO_BEYOND_PHYSICS = {
    "label-accel-1e308": (
        "perception",
        "Frame",
        set_label("accel_x", 1e308),
        "metadata.accel has acceleration 1e\\+308",
    ),
    "label-speed-1e308": ("perception", "Frame", set_label("speed_x", 1e308), "reaches"),
    "motion-velocity-1e30": ("motion", "Scenario", set_velocity(1e30), "states.velocity in record 0 .* reaches"),
    "motion-velocity-infinite": ("motion", "Scenario", set_velocity(math.inf), "reaches inf m/s"),
}


@pytest.mark.parametrize(("kind", "message", "edit", "match"), WAYMO_BEYOND_PHYSICS.values(), ids=WAYMO_BEYOND_PHYSICS)
def test_waymo_value_beyond_physics_is_a_corrupt_file(tmp_path, waymo_bytes, kind, message, edit, match):
    name = WAYMO_NAMES[kind]
    data = edit_records(waymo_bytes[kind], message, edit, tmp_path)
    path = put(tmp_path, {name: data}) / name
    with pytest.raises(DataError, match=match):
        load_waymo(kind, path)
    assert settle(lambda: load_waymo(kind, path), tmp_path, name) == CLEAN


# -------------------------------------------------------------------------------------- the event store

STORE_CASES = {
    **{f"truncate-{f:g}": ("truncate", f) for f in (0.0, 0.01, 0.5, 0.99)},
    "flip-magic": ("flip", 0.0, 0),
    "flip-footer-magic": ("flip", 0.99999, 0),
}


@pytest.mark.parametrize("operation", STORE_CASES.values(), ids=STORE_CASES.keys())
def test_store_corrupted(tmp_path, store_bytes, operation):
    path = put(tmp_path, {"events.parquet": corrupt(store_bytes, [operation])}) / "events.parquet"
    settle(lambda: read_events(path), tmp_path, "events.parquet")


def test_store_with_implausible_values_is_refused(tmp_path):
    crafted = make_event("test/rec/1-2/0")
    crafted = Event(**{**vars(crafted), "gap": np.full(crafted.n_samples, 1e308)})
    path = write_events(put(tmp_path, {}) / "events.parquet", [crafted])
    settle(lambda: read_events(path), tmp_path, "events.parquet")


def test_store_with_a_damaged_string_is_refused(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = events_to_table([make_event("test/rec/1-2/0")])
    damaged = pa.array([b"\xff\xfe"], pa.binary()).view(pa.string())  # not UTF-8: what a flipped bit leaves
    table = table.set_column(table.schema.get_field_index("recording"), table.schema.field("recording"), damaged)
    path = put(tmp_path, {}) / "events.parquet"
    pq.write_table(table, path)
    settle(lambda: read_events(path), tmp_path, "events.parquet")


# ----------------------------------------------------------------------------------------------- checkpoint


def load_model(path: Path) -> list[Event]:
    """Load a checkpoint; a valid one stores no events."""
    load_checkpoint(path)
    return []


CHECKPOINT_CASES = {
    **{f"truncate-{f:g}": ("truncate", f) for f in (0.0, 0.1, 0.5, 0.9, 0.999)},
    **{f"flip-{f:g}": ("flip", f, 2) for f in (0.0, 0.05, 0.3, 0.6, 0.95, 0.999)},
}


@pytest.mark.parametrize("operation", CHECKPOINT_CASES.values(), ids=CHECKPOINT_CASES.keys())
def test_checkpoint_corrupted(tmp_path, checkpoint_bytes, operation):
    path = put(tmp_path, {"model.pt": corrupt(checkpoint_bytes, [operation])}) / "model.pt"
    settle(lambda: load_model(path), tmp_path, "model.pt")


def test_checkpoint_crafted_pickle_is_refused_and_runs_nothing(tmp_path):
    marker = tmp_path / "marker"
    path = put(tmp_path, {}) / "model.pt"
    torch.save({"format": "editfollower.checkpoint", "state_dict": RunsCode(marker)}, path)
    assert settle(lambda: load_model(path), tmp_path, "model.pt") == CLEAN
    assert not marker.exists()
    torch.load(path, weights_only=False)  # the file is live: an unrestricted load runs it
    assert marker.exists()


@settings(PROPERTY, max_examples=10)
@given(operations=st.lists(binary_corruption, min_size=1, max_size=2))
def test_checkpoint_property(checkpoint_bytes, operations):
    with tempfile.TemporaryDirectory() as folder:
        case = Path(folder)
        path = put(case, {"model.pt": corrupt(checkpoint_bytes, operations)}) / "model.pt"
        settle(lambda: load_model(path), case, "model.pt")
