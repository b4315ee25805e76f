"""Hostile input for the readers of event stores and parts directories, NGSIM units, the extraction's workers, the
Follower's observations and the training of stores too short for a window.

Each case makes the file or call a hostile user would (stores crafted with pyarrow, a manifest edited by hand, an
NGSIM file in mph, a ``kill -9``) and asserts one clear outcome: an ``EditFollowerError`` naming the file, or for
the CLI exit status 2 with one ``error: <file>: <problem>`` line and no traceback; nothing written beside the
input; no process left behind.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from editfollower.control.follower import Follower
from editfollower.control.observations import ObservationError
from editfollower.core.errors import DataError, SchemaError
from editfollower.core.types import Event
from editfollower.data import store
from editfollower.data.common import Criteria
from editfollower.data.ngsim import load_unit as load_ngsim
from editfollower.data.store import events_to_table, read_event_ids, read_events, read_metadata, write_events
from editfollower.data.synthetic import idm_population
from editfollower.data.windows import Normalization, make_windows
from editfollower.models import ModelConfig, build_model
from editfollower.models.checkpoint import checkpoint_payload, save_checkpoint
from tests.helpers import make_event
from tests.test_data_ngsim import Scene, pair
from tests.test_data_ngsim import write as write_ngsim

ROOT = Path(__file__).resolve().parents[1]
CLI_TIMEOUT_S = 120


def events(n: int = 3, samples: int = 160) -> list[Event]:
    """``n`` plausible events with distinct ids and recordings."""
    return [make_event(f"test/rec{i}/1-2/0", n=samples, recording=f"rec{i}", seed=i) for i in range(n)]


def crafted(path: Path, edit: Callable[[pa.Table], pa.Table], n: int = 3) -> Path:
    """A store file as the writer makes it, with ``edit`` applied to its table (the schema stamp kept)."""
    table = events_to_table(events(n), {"source": "test"})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(edit(table), path)
    return path


def replace(name: str, values: pa.Array | list, type_: pa.DataType | None = None) -> Callable[[pa.Table], pa.Table]:
    """An edit that replaces column ``name`` by ``values`` (of ``type_``), keeping the schema's metadata."""

    def edit(table: pa.Table) -> pa.Table:
        array = values if isinstance(values, pa.Array) else pa.array(values, type_ or table.schema.field(name).type)
        i = table.schema.get_field_index(name)
        out = table.set_column(i, pa.field(name, array.type), array)
        return out.replace_schema_metadata(table.schema.metadata)

    return edit


def snapshot(folder: Path) -> dict[str, int]:
    """Every file under ``folder`` with its modification time [ns]."""
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*")}


def refused(read: Callable[[], object], path: Path, match: str, error: type[Exception] = DataError) -> None:
    """``read()`` raises one ``error`` naming ``path`` and matching ``match``; nothing under its folder changes."""
    before = snapshot(path.parent)
    with pytest.raises(error, match=match) as info:
        read()
    assert str(path) in str(info.value), info.value
    assert snapshot(path.parent) == before


def cli(*args: str, timeout: float = CLI_TIMEOUT_S) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "editfollower.cli", *args], capture_output=True, text=True, timeout=timeout, env=env
    )


def clean_cli_error(run: subprocess.CompletedProcess, path: Path, match: str) -> None:
    """Exit status 2, one ``error: <path>: ...`` line matching ``match``, no traceback."""
    assert run.returncode == 2, (run.returncode, run.stderr[-2000:])
    assert "Traceback" not in run.stderr, run.stderr[-2000:]
    errors = [line for line in run.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1, run.stderr
    assert errors[0].startswith(f"error: {path}") and match in errors[0], errors[0]


# --------------------------------------------------------------------------------------- crafted store files

LIST = pa.large_list(pa.float64())
CRAFTED_FILES = {
    "null event_id": (replace("event_id", ["a", None, "c"]), "column event_id holds 1 null"),
    "null source": (replace("source", [None, None, None]), "column source holds 3 null"),
    "null t0": (replace("t0", [0.0, None, 1.0]), "column t0 holds 1 null"),
    "null gap list": (replace("gap", pa.array([[20.0] * 160, None, [20.0] * 160], LIST)), "column gap holds 1 null"),
    "null inside a gap list": (
        replace("gap", pa.array([[20.0] * 159 + [None], [20.0] * 160, [20.0] * 160], LIST)),
        "column gap holds 1 null",
    ),
    "gap as list of int64": (
        replace("gap", pa.array([[20] * 160] * 3, pa.large_list(pa.int64()))),
        "column gap is of type large_list<.*int64>",
    ),
    "gap as string": (replace("gap", pa.array(["20"] * 3, pa.string())), "column gap is of type string"),
    "t0 as string": (replace("t0", pa.array(["0"] * 3, pa.string())), "column t0 is of type string"),
    "duplicate event ids": (replace("event_id", ["a", "b", "a"]), "event id 'a' occurs more than once"),
    "t0 infinite": (replace("t0", [0.0, float("inf"), 0.0]), "start time t0 = inf"),
    "t0 NaN": (replace("t0", [float("nan"), 0.0, 0.0]), "start time t0 = nan"),
    "follower length -1e6": (replace("follower_length", [4.5, -1e6, 4.5]), "follower_length -1e\\+06 m"),
    "leader length infinite": (replace("leader_length", [4.5, 4.5, float("inf")]), "leader_length inf m"),
    "leader length zero": (replace("leader_length", [0.0, 4.5, 4.5]), "leader_length 0 m"),
}


@pytest.mark.parametrize("edit, match", CRAFTED_FILES.values(), ids=CRAFTED_FILES.keys())
def test_a_crafted_store_is_refused_on_read(tmp_path, edit, match):
    path = crafted(tmp_path / "in" / "events.parquet", edit)
    error = SchemaError if "is of type" in match else DataError
    refused(lambda: read_events(path), path, match, error)


def test_the_writer_refuses_what_the_reader_refuses(tmp_path):
    bad = make_event("test/rec/1-2/0")
    object.__setattr__(bad, "follower_length", -1e6)
    with pytest.raises(DataError, match="follower_length"):
        write_events(tmp_path / "events.parquet", [bad])
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    "stamp, match",
    [("{not json", "metadata stamp is not JSON"), ("[1, 2]", "metadata stamp is a JSON list, not an object")],
    ids=["not JSON", "a list"],
)
def test_a_malformed_metadata_stamp_is_a_data_error(tmp_path, stamp, match):
    def edit(table: pa.Table) -> pa.Table:
        return table.replace_schema_metadata({**table.schema.metadata, b"editfollower.metadata": stamp.encode()})

    path = crafted(tmp_path / "in" / "events.parquet", edit)
    refused(lambda: read_metadata(path), path, match)
    refused(lambda: read_events(path), path, match)


def test_the_resume_reader_of_event_ids_refuses_nulls_and_duplicates(tmp_path):
    nulls = crafted(tmp_path / "in" / "nulls.parquet", replace("event_id", ["a", None, "c"]))
    refused(lambda: read_event_ids(nulls), nulls, "column event_id holds 1 null")
    twice = crafted(tmp_path / "in" / "twice.parquet", replace("event_id", ["a", "a", "c"]))
    refused(lambda: read_event_ids(twice), twice, "occurs more than once")


def test_cli_info_on_a_store_with_a_null_event_id_and_a_gap_of_another_type(tmp_path):
    null_id = crafted(tmp_path / "in" / "null.parquet", replace("event_id", ["a", None, "c"]))
    strings = crafted(tmp_path / "in" / "strings.parquet", replace("gap", pa.array(["20"] * 3, pa.string())))
    before = snapshot(tmp_path)
    for path, match in ((null_id, "column event_id holds 1 null"), (strings, "column gap is of type string")):
        clean_cli_error(cli("info", str(path), "--png", str(tmp_path / "out.png")), path, match)
    assert snapshot(tmp_path) == before


# ------------------------------------------------------------------------------------------ parts directories


@pytest.fixture
def parts(tmp_path) -> Path:
    """A finished parts directory of two parts, as extract --parts writes it."""
    directory = tmp_path / "in" / "parts"
    names = [store.part_name(unit) for unit in ("a.csv", "b.csv")]
    for i, name in enumerate(names):
        write_events(directory / name, [make_event(f"test/rec{i}/1-2/0", recording=f"rec{i}", seed=i)])
    store.write_manifest(directory, {"source": "test"}, names, complete=True)
    assert len(read_events(directory)) == 2
    return directory


def edit_manifest(directory: Path, **fields: object) -> Path:
    path = directory / store.MANIFEST_NAME
    manifest = json.loads(path.read_text())
    path.write_text(json.dumps({**manifest, **fields}))
    return path


MANIFESTS = {
    "parts [1, 2]": ({"parts": [1, 2]}, "names 1, not a part file"),
    "parts null": ({"parts": None}, "'parts' is None, not a list"),
    "parts a string": ({"parts": "part-a.parquet"}, "not a list of part file names"),
    "a part outside its folder": ({"parts": ["../events.parquet"]}, "names '../events.parquet', not a part file"),
    "an absolute part": ({"parts": ["/etc/passwd"]}, "names '/etc/passwd', not a part file"),
    "a part named twice": ({"parts": "twice"}, "names a part more than once"),
    "complete a string": ({"complete": "yes"}, "'complete' is 'yes', not true or false"),
    "metadata a list": ({"metadata": [1]}, "'metadata' is not a JSON object"),
}


@pytest.mark.parametrize("fields, match", MANIFESTS.values(), ids=MANIFESTS.keys())
def test_a_crafted_manifest_is_refused(parts, fields, match):
    if fields.get("parts") == "twice":
        fields = {"parts": [store.part_files(parts)[0].name] * 2}
    manifest = edit_manifest(parts, **fields)
    refused(lambda: read_events(parts), manifest, match)
    refused(lambda: read_metadata(parts), manifest, match)


def test_a_part_that_links_outside_its_folder_is_refused(parts, tmp_path):
    outside = write_events(tmp_path / "elsewhere" / "events.parquet", [make_event("test/x/1-2/0", recording="x")])
    name = store.part_name("c.csv")
    (parts / name).symlink_to(outside)
    manifest = edit_manifest(parts, parts=[p.name for p in store.part_files(parts) if p.name != name] + [name])
    refused(lambda: read_events(parts), manifest, f"names '{name}', not a part file inside")


def test_event_ids_repeated_across_parts_are_refused(parts):
    _, second = store.part_files(parts)
    write_events(second, [make_event("test/rec0/1-2/0", recording="rec1")])  # the first part's id
    refused(lambda: read_events(parts), parts, "event id 'test/rec0/1-2/0' occurs more than once")


def test_cli_info_on_a_manifest_whose_parts_are_numbers(parts, tmp_path):
    manifest = edit_manifest(parts, parts=[1, 2])
    before = snapshot(tmp_path)
    clean_cli_error(cli("info", str(parts), "--png", str(tmp_path / "out.png")), manifest, "names 1, not a part")
    assert snapshot(tmp_path) == before


def test_cli_simulate_with_a_lead_from_a_store_of_duplicate_ids_is_refused(follower_checkpoint, tmp_path):
    path = crafted(tmp_path / "in" / "twice.parquet", replace("event_id", ["a", "b", "a"]))
    out = tmp_path / "sim"
    run = cli("simulate", str(follower_checkpoint), "--lead", f"event:{path}#a", "--out", str(out))
    clean_cli_error(run, path, "event id 'a' occurs more than once")
    assert not out.exists()


# -------------------------------------------------------------------------------------------------- NGSIM units


@pytest.mark.parametrize(
    "factor, unit", [(3600 / 5280, "mph"), (0.3048, "m/s")], ids=["mph beside feet", "m/s beside feet"]
)
def test_ngsim_speeds_in_another_unit_than_the_positions_are_refused_by_name(tmp_path, factor, unit):
    def edit(rows: list[dict]) -> list[dict]:
        return [{**r, "v_Vel": round(r["v_Vel"] * factor, 3)} for r in rows]

    (tmp_path / "in").mkdir()
    path = write_ngsim(tmp_path / "in" / "trajectories.csv", [pair(Scene())], edit=edit)
    refused(lambda: load_ngsim(path, Criteria()), path, f"what {unit} beside feet gives")


def test_ngsim_speeds_in_feet_per_second_still_load(tmp_path):
    path = write_ngsim(tmp_path / "trajectories.csv", [pair(Scene())])
    (event,) = load_ngsim(path, Criteria())
    np.testing.assert_allclose(event.v_follower, 50 * 0.3048)  # 50 ft/s = 15.24 m/s


# ---------------------------------------------------------------------------------------------------- workers


def _children(pid: int) -> list[int]:
    """The live child processes of ``pid`` (from /proc: psutil may not be installed)."""
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid and fields[0] != "Z":
                found.append(int(entry))
    return found


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_kill_9_of_a_two_worker_extraction_leaves_no_worker(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "OMP_NUM_THREADS": "1"}
    command = [
        sys.executable,
        "-m",
        "editfollower.cli",
        "extract",
        "fhwa",
        "bundled",
        "-o",
        str(tmp_path / "e.parquet"),
    ]
    process = subprocess.Popen([*command, "--workers", "2"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while len(workers) < 2 and process.poll() is None and time.monotonic() < deadline:
            workers = _children(process.pid)
            time.sleep(0.02)
        assert len(workers) >= 2 and process.poll() is None, "the extraction ended before its workers were seen"
        os.kill(process.pid, signal.SIGKILL)
        process.wait(timeout=10)
        deadline = time.monotonic() + 5
        while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [pid for pid in workers if _alive(pid)], "a pool worker outlived its killed parent"
    finally:
        for pid in [process.pid, *workers]:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        process.wait(timeout=10)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_kill_9_of_a_ray_extraction_leaves_no_ray_process(tmp_path):
    pytest.importorskip("ray")
    from editfollower.data.reaper import descendants

    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "OMP_NUM_THREADS": "1"}
    env.pop("RAY_ADDRESS", None)  # a local Ray, started by the extraction
    command = [sys.executable, "-m", "editfollower.cli", "extract", "fhwa", "bundled", "-o", str(tmp_path / "p")]
    process = subprocess.Popen(
        [*command, "--parts", "--engine", "ray", "--workers", "1", "-q"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    started: dict[int, int] = {}
    try:
        deadline = time.monotonic() + 90
        # the GCS, the raylet, its agents and a worker: a Ray that is up, not one still starting
        while len(started) < 5 and process.poll() is None and time.monotonic() < deadline:
            started.update({pid: t for pid, t in descendants(process.pid).items() if _alive(pid)})
            time.sleep(0.1)
        assert len(started) >= 5 and process.poll() is None, f"no local Ray was seen: {started}"
        os.kill(process.pid, signal.SIGKILL)
        process.wait(timeout=10)
        deadline = time.monotonic() + 10
        while any(_alive(pid) for pid in started) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [pid for pid in started if _alive(pid)], "a Ray process outlived the killed extraction"
    finally:
        for pid in [process.pid, *started]:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        process.wait(timeout=10)


# ---------------------------------------------------------------------------------------------------- follower


@pytest.fixture(scope="module")
def follower_checkpoint(tmp_path_factory) -> Path:
    population, _ = idm_population(8, duration_s=16.0, seed=3)
    model = build_model(ModelConfig("lstm_idm", hidden=8), Normalization.fit(make_windows(population))).eval()
    train = {"hz": 10.0, "history_s": 4.0, "horizon_s": 11.0}
    return save_checkpoint(tmp_path_factory.mktemp("follower") / "m.pt", checkpoint_payload(model, train, "test"))


@pytest.mark.parametrize(
    "gap, v_follower, v_leader",
    [(np.array([]), np.array([]), np.array([])), (np.zeros(0), 5.0, 5.0), ([], [], [])],
    ids=["empty arrays", "an empty gap beside scalars", "empty lists"],
)
def test_follower_step_on_empty_arrays_is_an_observation_error(follower_checkpoint, gap, v_follower, v_leader):
    follower = Follower.load(follower_checkpoint)
    with pytest.raises(ObservationError, match="empty"):
        follower.step(gap, v_follower, v_leader)
    assert np.isfinite(follower.step(20.0, 10.0, 10.0))  # nothing of the refused step was kept


def test_follower_reset_to_a_history_of_no_vehicle_is_an_observation_error(follower_checkpoint):
    with pytest.raises(ObservationError, match=r"got shape \(0, 40, 4\)"):
        Follower.load(follower_checkpoint).reset(np.zeros((0, 40, 4)))


# ---------------------------------------------------------------------------------------- stores too short


def test_train_on_a_store_of_one_sample_events_says_so_cleanly(tmp_path):
    samples = dict(dt=0.1, t0=0.0, gap=np.array([20.0]), v_follower=np.array([10.0]), v_leader=np.array([10.0]))
    one = [Event(f"test/r{i}/1-2/0", "test", f"r{i}", "1", "2", **samples) for i in range(40)]
    path = write_events(tmp_path / "in" / "one.parquet", one)
    out = tmp_path / "run"
    run = cli("train", str(path), "--model", "lstm", "--courtesy", "none", "--out", str(out), "--epochs", "1")
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr[-2000:]
    (line,) = [line for line in run.stderr.splitlines() if line.startswith("error: ")]
    assert "no event is long enough for a window of 4 s history" in line and "lasts 0.1 s" in line
    assert not out.exists() or not any(out.iterdir())
    bench = tmp_path / "bench"
    run = cli("benchmark", str(path), "--out", str(bench), "--seeds", "1", "--models", "lstm", "--epochs", "1")
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr[-2000:]
    assert run.stderr.startswith("error: ") and run.stderr.count("\n") == 1
    assert "no event is long enough for a window of 4 s history" in run.stderr
    assert not bench.exists()  # nothing of a run that never started: no run.json, no empty folders
