"""Hostile input against the readers' memory: tiny files that declare huge sizes.

Each case writes a file in its true format (a .npy array, a Waymo TFRecord, a CSV of a tabular source) whose
declared sizes (array shapes, time spans, record lengths, track counts, pickle references) ask for far more memory
than the file holds, then runs the real ``editfollower extract`` on it in a subprocess limited to a 2 GB address
space and 5 s. The contract is ``extract``'s: the file is skipped with a data error, the CLI exits with
``EXIT_SKIPPED`` (3) and the skipped-file table gives the reason; with ``--strict`` it exits 2 with one
``error: <file>: <reason>`` line. Never a traceback, a MemoryError, a hang or a stray file.
"""

from __future__ import annotations

import csv
import gzip
import io
import math
import os
import re
import resource
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from editfollower.bundled import bundled
from editfollower.cli_commands import EXIT_SKIPPED
from editfollower.data import tfrecord, waymo_protos
from editfollower.data.corridor import MAX_VEHICLES_PER_FRAME
from editfollower.data.follownet import read_array
from editfollower.data.units import DATA_ERROR
from tests.test_data_follownet import event as follownet_event
from tests.test_data_ngsim import Scene, pair
from tests.test_data_ngsim import write as write_ngsim
from tests.test_data_openacc import platoon
from tests.test_data_openacc import write as write_openacc
from tests.test_data_waymo import make_frame

SRC = Path(__file__).resolve().parents[1] / "src"
MEMORY_LIMIT = 2 * 2**30  # [bytes] address space of each case
TIME_LIMIT = 5.0  # [s] wall clock of each case, interpreter start included


def limit_memory() -> None:
    """In the child, before it runs: cap its address space (a huge allocation fails instead of swapping)."""
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def run_cli(*args: str) -> subprocess.CompletedProcess:
    """``editfollower *args`` in a fresh interpreter under the memory and time limits."""
    env = {**os.environ, "PYTHONPATH": str(SRC), "OMP_NUM_THREADS": "1"}
    start = time.monotonic()
    done = subprocess.run(
        [sys.executable, "-m", "editfollower.cli", *args],
        capture_output=True,
        text=True,
        env=env,
        preexec_fn=limit_memory,
        timeout=TIME_LIMIT,
    )
    assert time.monotonic() - start < TIME_LIMIT
    for stream in (done.stdout, done.stderr):
        assert "Traceback" not in stream and "MemoryError" not in stream, stream
    return done


def extract_skips(source: str, path: Path, reason: str, good: tuple[str, bytes], strict: bool = False) -> str:
    """Run ``extract`` on the folder of ``path`` with a good file beside it, and assert the contract.

    ``extract`` keeps the good file's events, lists ``path`` in the skipped-file table as a data error whose
    reason matches the regular expression ``reason``, and exits with ``EXIT_SKIPPED``; with ``--strict`` it exits
    2 with one ``error: <path>: <reason>`` line and writes no store. Nothing else appears in the input folder.

    Args:
        good: (name, content) of a file of the same source that gives events.
        strict: also run with ``--strict`` (once per reader: each run costs an interpreter start).

    Returns:
        The reason in the table.
    """
    folder = path.parent
    (folder / good[0]).write_bytes(good[1])
    before = set(folder.iterdir())
    store = folder.parent / f"{folder.name}-events.parquet"
    done = run_cli("extract", source, str(folder), "-o", str(store), "--quiet", "--min-duration", "1")
    assert done.returncode == EXIT_SKIPPED, done.stdout + done.stderr
    with open(store.with_name(store.name + ".skipped.csv"), newline="") as table:
        (row,) = list(csv.DictReader(table))
    assert row["kind"] == DATA_ERROR and row["exception"] == "DataError", row
    assert row["file"] == str(path) and re.search(reason, row["reason"]), row
    assert "events from" in done.stdout and "1 of 2 file(s) skipped" in done.stdout, done.stdout
    if strict:
        out = folder.parent / f"{folder.name}-strict.parquet"
        done = run_cli("extract", source, str(folder), "-o", str(out), "--quiet", "--min-duration", "1", "--strict")
        assert done.returncode == 2, done.stdout + done.stderr
        lines = [line for line in done.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith(f"error: {path}: ") and re.search(reason, lines[0]), lines
        assert not out.exists()
    assert set(folder.iterdir()) == before, "a file appeared or vanished in the input folder"
    return row["reason"]


# ------------------------------------------------------------------------------------------- good neighbours


@pytest.fixture(scope="module")
def good_npy(tmp_path_factory) -> tuple[str, bytes]:
    """A FollowNet object array of one event."""
    from tests.test_data_follownet import save_objects

    path = save_objects(tmp_path_factory.mktemp("good") / "good.npy", [follownet_event(200)])
    return path.name, path.read_bytes()


@pytest.fixture(scope="module")
def good_motion(tmp_path_factory) -> tuple[str, bytes]:
    """The Motion scenario file of tests/test_data_waymo.py."""
    from tests.test_data_waymo import TRACKS, make_scenario

    path = tmp_path_factory.mktemp("good") / "good.tfrecord"
    tfrecord.write_records(path, [make_scenario(waymo_protos.messages(), "scn-good", TRACKS)])
    return path.name, path.read_bytes()


@pytest.fixture(scope="module")
def good_segment(tmp_path_factory) -> tuple[str, bytes]:
    """The perception segment of tests/test_data_waymo.py."""
    from tests.test_data_waymo import N_FRAMES

    messages = waymo_protos.messages()
    path = tmp_path_factory.mktemp("good") / "segment-good_with_camera_labels.tfrecord"
    tfrecord.write_records(path, [make_frame(k, messages) for k in range(N_FRAMES)])
    return path.name, path.read_bytes()


FHWA_GOOD = bundled("fhwa").path / "HV" / "run-1-veh-68-pair-100.csv"


# ------------------------------------------------------------------------------------------------ .npy files


def npy_of_pickle(path: Path, payload: bytes, shape: tuple[int, ...] = (1,)) -> Path:
    """A .npy file of an object array of ``shape`` whose data is the raw pickle ``payload``."""
    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(buffer, {"descr": "|O", "fortran_order": False, "shape": shape})
    path.write_bytes(buffer.getvalue() + payload)
    return path


def npy_of_objects(path: Path, entries: list) -> Path:
    """A .npy file written by NumPy of an object array holding ``entries`` (pickled by reference: memoized)."""
    array = np.empty(len(entries), dtype=object)
    for k, entry in enumerate(entries):
        array[k] = entry
    np.save(path, array, allow_pickle=True)
    return path


class Reduces:
    """An object pickled as the call ``function(*arguments)`` (what a crafted release asks the unpickler for)."""

    def __init__(self, function, *arguments) -> None:
        self.reduce = (function, arguments)

    def __reduce__(self):
        return self.reduce


def reconstruct():
    """NumPy's ``_reconstruct``, as this NumPy spells it."""
    from numpy._core import multiarray

    return multiarray._reconstruct


def test_npy_ndarray_constructor_of_three_gib_is_refused(tmp_path, good_npy):
    # The 349-byte file: the pickle calls numpy.ndarray((100_000_000, 4)), 2.98 GiB of float64.
    path = npy_of_objects(tmp_path / "big.npy", [Reduces(np.ndarray, (100_000_000, 4))])
    assert path.stat().st_size < 400
    extract_skips("follownet", path, r"refused: the object array's pickle calls numpy\.ndarray", good_npy, strict=True)


def test_npy_uninitialised_memory_is_never_data(tmp_path, good_npy):
    # numpy.ndarray((2000, 4)) hands out heap bit patterns: not one event may come of it, on any run.
    path = npy_of_objects(tmp_path / "heap.npy", [Reduces(np.ndarray, (2000, 4)), follownet_event(200)])
    reason = extract_skips("follownet", path, r"does not build an array from the file's own bytes", good_npy)
    assert "numpy.ndarray" in reason


def test_npy_reconstruct_of_a_filled_shape_is_refused(tmp_path, good_npy):
    # _reconstruct itself allocates the shape it is given; only the empty array __setstate__ then fills is data.
    path = npy_of_objects(tmp_path / "shape.npy", [Reduces(reconstruct(), np.ndarray, (100_000_000, 4), b"d")])
    extract_skips("follownet", path, r"_reconstruct with shape \(100000000, 4\)", good_npy)


def test_npy_scalar_without_its_bytes_is_refused(tmp_path, good_npy):
    # scalar(dtype) without data gives a zeroed scalar of the dtype's size: a 1.9 GiB void here.
    from numpy._core import multiarray

    path = npy_of_objects(tmp_path / "scalar.npy", [Reduces(multiarray.scalar, np.dtype("V2000000000"))])
    extract_skips("follownet", path, r"scalar without its data", good_npy)


def test_npy_nested_references_are_refused_before_conversion(tmp_path, good_npy):
    # A few kB of pickle: a list of 1000 references to a list of 1000 references to ... a row of 4 numbers.
    # np.asarray would allocate (1000, 1000, 1000, 4) float64 = 30 GiB before any shape check.
    row = [20.0, 15.0, 1.0, 16.0]
    nested = [[[row] * 1000] * 1000] * 1000
    path = npy_of_objects(tmp_path / "nested.npy", [nested])
    assert path.stat().st_size < 20_000
    extract_skips("follownet", path, r"entry 0 has a row of 1000 values, expected 4", good_npy)


def test_npy_one_entry_repeated_by_reference_is_refused(tmp_path, good_npy):
    # One 3.2 MB entry referenced 1000 times: 3.2 GB once the entries are stacked.
    entry = np.tile(follownet_event(1), (100_000, 1))
    path = npy_of_objects(tmp_path / "repeated.npy", [entry] * 1000)
    assert path.stat().st_size < 4 * 2**20
    extract_skips("follownet", path, r"more numbers than the file's \d+ bytes can store", good_npy)


@pytest.mark.parametrize("length", [2**40, 2**62])
def test_npy_pickle_bytes_of_a_declared_huge_length_are_refused(tmp_path, length, good_npy):
    # BINBYTES8: the unpickler allocates the declared length before it reads a byte of it.
    payload = b"\x80\x04\x8e" + struct.pack("<Q", length) + b"abc."
    path = npy_of_pickle(tmp_path / "bytes.npy", payload)
    extract_skips(
        "follownet", path, r"declares an object larger than the memory available|cannot read as a \.npy", good_npy
    )


def test_npy_header_shape_beyond_the_data_is_refused(tmp_path, good_npy):
    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(buffer, {"descr": "<f8", "fortran_order": False, "shape": (10**9, 4, 375)})
    path = tmp_path / "header.npy"
    path.write_bytes(buffer.getvalue() + bytes(100))
    extract_skips("follownet", path, r"truncated: 100 data bytes, the header needs 12000000000000", good_npy)


def test_npy_header_length_beyond_the_file_is_refused(tmp_path, good_npy):
    # A version 2 header may declare 4 GiB of itself; NumPy would allocate that before reading it.
    path = tmp_path / "header.npy"
    path.write_bytes(b"\x93NUMPY\x02\x00" + struct.pack("<I", 0xFFFFFFF0) + b"{'descr': '<f8'")
    extract_skips("follownet", path, r"the header declares 4294967280 bytes, the file holds 15 more", good_npy)


def test_npy_object_header_shape_must_match_its_pickle(tmp_path, good_npy):
    path = npy_of_objects(tmp_path / "shape.npy", [follownet_event(200)])
    data = path.read_bytes().replace(b"'shape': (1,)", b"'shape': (9,)")
    path.write_bytes(data)
    extract_skips("follownet", path, r"the header declares shape \(9,\), the data holds \(1,\)", good_npy)


def test_npy_stacked_array_of_bytes_widening_past_the_file_is_refused(tmp_path, good_npy):
    # int8 states: every byte of the file becomes 8 of float64 (and again in the events): refused by size first.
    path = tmp_path / "int8.npy"
    np.save(path, np.ones((200, 4, 375), dtype=np.int8))
    extract_skips("follownet", path, r"a int8 array of shape \(200, 4, 375\) widens to more than 4 times", good_npy)


def test_npy_real_arrays_still_load_through_the_builders(tmp_path):
    # Every builder on its legitimate path: arrays, float scalars, lists of rows, protocol 2 (_codecs.encode).
    rows = follownet_event(200)
    array = np.empty(3, dtype=object)
    array[0], array[1], array[2] = rows, rows.tolist(), [[np.float64(x) for x in r] for r in rows]
    for protocol in (2, 3, 4, 5):
        path = tmp_path / f"p{protocol}.npy"
        with open(path, "wb") as file:
            np.lib.format.write_array_header_1_0(file, {"descr": "|O", "fortran_order": False, "shape": (3,)})
            import pickle

            pickle.dump(array, file, protocol=protocol)
        loaded = read_array(path)
        for entry in loaded:
            np.testing.assert_array_equal(np.asarray(entry, dtype=np.float64), rows)


# ------------------------------------------------------------------------------------------------ Waymo Motion


def varint(value: int) -> bytes:
    """Protobuf base-128 varint of a non-negative ``value``."""
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


def field(number: int, payload: bytes) -> bytes:
    """A length-delimited protobuf field."""
    return varint(number << 3 | 2) + varint(len(payload)) + payload


def state(x: float, valid: bool = True) -> bytes:
    """One serialized ``ObjectState``: a 4.5 m box at (x, 0) heading along x at 10 m/s (empty when invalid)."""
    if not valid:
        return b""
    messages = waymo_protos.messages()
    return messages.ObjectState(
        center_x=x, center_y=0.0, length=4.5, width=1.9, height=1.5, heading=0.0, velocity_x=10.0, valid=True
    ).SerializeToString()


def scenario_bytes(times: list[float], tracks: list[bytes], scenario_id: str = "scn") -> bytes:
    """A serialized ``Scenario`` of ``times`` and the serialized ``tracks``, assembled field by field (fast)."""
    packed = struct.pack(f"<{len(times)}d", *times)
    return field(1, packed) + b"".join(field(2, t) for t in tracks) + field(5, scenario_id.encode())


def track_bytes(track_id: int, states: list[bytes]) -> bytes:
    """A serialized vehicle ``Track`` of the serialized ``states``."""
    return varint(1 << 3) + varint(track_id) + varint(2 << 3) + varint(1) + b"".join(field(3, s) for s in states)


def motion_file(path: Path, scenario: bytes, compress: bool = False) -> Path:
    """A Waymo Motion TFRecord file of one scenario."""
    tfrecord.write_records(path, [scenario])
    if compress:
        path.write_bytes(gzip.compress(path.read_bytes()))
    return path


@pytest.mark.parametrize("last", [2e6, 1e12])
def test_motion_timestamps_spanning_far_beyond_a_scenario_are_refused(tmp_path, last, good_motion):
    # The 372-byte file: with time stamps to 2e6 s the grid took 3.9 GB; to 1e12 s it asks for 146 TiB.
    times = [0.0, 0.1, last]
    tracks = [track_bytes(k, [state(20.0 * k + 0.1 * i) for i in range(3)]) for k in (1, 2)]
    path = motion_file(tmp_path / "training.tfrecord-00000-of-00001", scenario_bytes(times, tracks))
    assert path.stat().st_size < 400
    extract_skips(
        "waymo-motion",
        path,
        re.escape(f"timestamps span {last:.6g} s, longer than the 599.9 s"),
        good_motion,
        strict=True,
    )


def test_motion_20000_one_state_tracks_are_refused(tmp_path, good_motion):
    # The 12 MB file of 200,000 one-state tracks asked for 149 GiB in the pairwise leader search; a tenth
    # of them (1.2 MB) still asks for 1.5 GiB per array.
    one = field(3, state(0.0))
    tracks = [varint(8) + varint(k) + b"\x10\x01" + one for k in range(20_000)]
    path = motion_file(tmp_path / "crowd.tfrecord", scenario_bytes([0.0], tracks))
    extract_skips(
        "waymo-motion", path, rf"frame 0 holds 20000 vehicles, more than the {MAX_VEHICLES_PER_FRAME}", good_motion
    )


def test_motion_vehicles_times_frames_beyond_a_recording_are_refused(tmp_path, good_motion):
    # 6000 frames of 700 tracks, each seen once: 4.2 million cells of several (A, T) arrays from an 8 MB file.
    n_frames, n_tracks = 6000, 700
    empty = field(3, b"")
    tracks = []
    for k in range(n_tracks):
        tracks.append(
            varint(8) + varint(k) + b"\x10\x01" + empty * k + field(3, state(0.0)) + empty * (n_frames - k - 1)
        )
    path = motion_file(tmp_path / "cells.tfrecord", scenario_bytes([0.1 * i for i in range(n_frames)], tracks))
    extract_skips(
        "waymo-motion", path, r"700 vehicles over 6000 frames make 4200000 samples, more than the 4000000", good_motion
    )


def test_motion_vehicles_that_come_and_go_keep_the_leader_search_bounded(tmp_path, good_motion):
    # Two vehicles in each of 400 frames, a new pair every frame: the leader search's chunk of frames once held
    # every vehicle of the recording, (400, 800, 800) float32 = 1 GB per array. Now it shrinks: the file is read.
    n_frames = 400
    empty = field(3, b"")
    tracks = []
    for k in range(n_frames):
        for j, x in enumerate((0.0, 30.0)):
            states = empty * k + field(3, state(x)) + empty * (n_frames - k - 1)
            tracks.append(varint(8) + varint(2 * k + j) + b"\x10\x01" + states)
    path = motion_file(tmp_path / "churn.tfrecord", scenario_bytes([0.1 * i for i in range(n_frames)], tracks))
    store = tmp_path / "churn.parquet"
    done = run_cli("extract", "waymo-motion", str(path), "-o", str(store), "--quiet", "--min-duration", "0.1")
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"{n_frames} events" in done.stdout  # one follower-leader pair per frame, one sample each


# ------------------------------------------------------------------------------------------- TFRecord lengths


def gzip_tfrecord(path: Path, length: int) -> Path:
    """A gzip'd TFRecord whose first header declares ``length`` data bytes (with a valid CRC), then 10 bytes."""
    header = struct.pack("<Q", length)
    record = header + struct.pack("<I", tfrecord.masked_crc32c(header)) + bytes(10)
    path.write_bytes(gzip.compress(record))
    return path


@pytest.mark.parametrize("length", [2**63, 2**40, 2**31])
def test_gzip_tfrecord_length_beyond_the_limit_is_refused(tmp_path, length, good_motion):
    # 2^63: an OverflowError once; 2^40: a MemoryError with an empty message; 2^31: 2 GiB read at once.
    path = gzip_tfrecord(tmp_path / "scenario.tfrecord.gz", length)
    extract_skips(
        "waymo-motion",
        path,
        rf"record 0 declares {length} data bytes, more than the {tfrecord.MAX_RECORD_BYTES}",
        good_motion,
        strict=length == 2**63,
    )


def test_gzip_tfrecord_length_within_the_limit_but_past_the_stream_is_truncated(tmp_path, good_motion):
    # 60 MiB declared, 10 bytes there: read in chunks, so memory follows the stream, and the end is named.
    path = gzip_tfrecord(tmp_path / "scenario.tfrecord.gz", 60 * 2**20)
    extract_skips("waymo-motion", path, r"record 0 is truncated: the file ends inside its data", good_motion)


def test_gzip_bomb_within_the_limit_is_read_and_refused_by_its_content(tmp_path, good_motion):
    # 60 MiB of zeros in a 60 kB file, with valid checksums: read within the limit, then no Scenario.
    data = bytes(60 * 2**20)
    header = struct.pack("<Q", len(data))
    record = header + struct.pack("<I", tfrecord.masked_crc32c(header)) + data
    path = tmp_path / "bomb.tfrecord.gz"
    path.write_bytes(gzip.compress(record + struct.pack("<I", tfrecord.masked_crc32c(data)), compresslevel=1))
    assert path.stat().st_size < 2**20
    extract_skips("waymo-motion", path, r"record 0 is not a valid Scenario protobuf message", good_motion)


def test_plain_tfrecord_length_beyond_the_file_is_truncated(tmp_path, good_motion):
    header = struct.pack("<Q", 2**62)
    path = tmp_path / "scenario.tfrecord"
    path.write_bytes(header + struct.pack("<I", tfrecord.masked_crc32c(header)) + bytes(10))
    extract_skips("waymo-motion", path, r"record 0 is truncated: it needs 4611686018427387904 data bytes", good_motion)


def test_a_record_too_large_to_parse_is_a_data_error(tmp_path, monkeypatch):
    # Millions of empty sub-messages parse to far more memory than their bytes: a MemoryError names the record.
    from editfollower.core.errors import DataError

    message = type(waymo_protos.messages().Scenario())

    def exhausted(self, data):
        raise MemoryError

    monkeypatch.setattr(message, "ParseFromString", exhausted)
    with pytest.raises(DataError, match=r"x\.tfrecord: record 3 \(2 bytes\) needs more memory to parse"):
        waymo_protos.parse("Scenario", b"\x12\x00", tmp_path / "x.tfrecord", 3)


# ------------------------------------------------------------------------------------------ Waymo perception


def test_perception_frame_clock_jumping_to_1e9_s_is_refused(tmp_path, good_segment):
    messages = waymo_protos.messages()
    frames = []
    for k in range(3):
        frame = messages.Frame()
        frame.ParseFromString(make_frame(k, messages))
        if k == 2:
            frame.timestamp_micros += 10**15  # 1e9 s later: a grid of 1e10 frames at 10 Hz
        frames.append(frame.SerializeToString())
    path = tmp_path / "segment-jump_with_camera_labels.tfrecord"
    tfrecord.write_records(path, frames)
    extract_skips("waymo", path, r"timestamps span 1e\+09 s, longer than the 599\.9 s", good_segment, strict=True)


# -------------------------------------------------------------------- tabular sources: a time column to 1e9 s


def csv_with_cell(data: bytes, column: str, row: int, value: str) -> bytes:
    """CSV ``data`` with the cell of ``column`` in data row ``row`` set to ``value``."""
    lines = data.decode().splitlines()
    header = lines[0].split(",")
    cells = lines[row + 1].split(",")
    cells[header.index(column)] = value
    lines[row + 1] = ",".join(cells)
    return ("\n".join(lines) + "\n").encode()


SPANS = r"spans {} s, beyond the 86400 s \(a day\) the longest recording lasts"


def test_fhwa_timestamp_jumping_to_1e9_s(tmp_path):
    path = tmp_path / "run-1-veh-68-pair-100.csv"
    path.write_bytes(csv_with_cell(FHWA_GOOD.read_bytes(), "timestamp", 545, "1000000000.0"))
    extract_skips(
        "fhwa", path, "column timestamp " + SPANS.format(r"1e\+09"), ("good.csv", FHWA_GOOD.read_bytes()), strict=True
    )


def test_openacc_time_jumping_to_1e9_s(tmp_path):
    good = write_openacc(tmp_path / "ASta_040719_platoon6.csv", platoon()).read_bytes()
    path = write_openacc(tmp_path / "ASta_040719_platoon5.csv", platoon())
    lines = path.read_text().splitlines()
    last = lines[-1].split(",")
    last[0] = "1000000000.0"
    lines[-1] = ",".join(last)
    path.write_text("\n".join(lines) + "\n")
    extract_skips(
        "openacc",
        path,
        "column Time " + SPANS.format(r"9\.99999e\+08"),
        ("ASta_040719_platoon6.csv", good),
        strict=True,
    )


def test_ngsim_frame_jumping_to_1e9(tmp_path):
    good = write_ngsim(tmp_path / "b.csv", [pair(Scene())]).read_bytes()
    path = write_ngsim(tmp_path / "a.csv", [pair(Scene())])
    data = path.read_bytes()
    path.write_bytes(csv_with_cell(data, "Frame_ID", len(data.decode().splitlines()) - 2, "1000000000"))
    extract_skips("ngsim", path, "column Frame_ID " + SPANS.format(r"1e\+08"), ("b.csv", good), strict=True)


def test_highd_frame_jumping_to_1e9(tmp_path, highd_files):
    for name, content in highd_files.items():
        data = csv_with_cell(content, "frame", 10, "1000000000") if name.endswith("_tracks.csv") else content
        (tmp_path / name).write_bytes(data)
        (tmp_path / name.replace("01_", "02_")).write_bytes(content)
    good = "02_tracks.csv", (tmp_path / "02_tracks.csv").read_bytes()
    extract_skips("highd", tmp_path / "01_tracks.csv", "column frame " + SPANS.format(r"4e\+07"), good, strict=True)


def test_the_limits_leave_room_for_real_recordings():
    # A 20 s Motion scenario (201 states) of 1000 vehicles, all seen at once, passes every stated limit.
    from editfollower.data.corridor import MAX_CELLS, MAX_FRAMES

    assert MAX_CELLS >= 201 * 1000 and MAX_FRAMES >= 201 and MAX_VEHICLES_PER_FRAME >= 1000
    assert tfrecord.MAX_RECORD_BYTES >= 64 * 2**20 and math.isfinite(MAX_CELLS)
