"""Resumable extraction into a parts directory: one atomic Parquet part per unit, readable as one store and as a
pyarrow dataset; a rerun after kill -9 removes its stale temporaries and ends with byte-identical parts."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pyarrow.dataset as ds
import pytest

from editfollower.bundled import bundled
from editfollower.core.errors import DataError
from editfollower.core.types import event_key
from editfollower.data import Criteria, extract_events, extract_parts, fhwa, store

FHWA = bundled("fhwa").path
FILES = sorted((FHWA / "HV").glob("run-1-veh-*.csv"))[:8]


@pytest.fixture()
def folder(tmp_path: Path) -> Path:
    """Eight FHWA pair files and a truncated one."""
    root = tmp_path / "in"
    (root / "HV").mkdir(parents=True)
    for path in FILES:
        shutil.copy(path, root / "HV" / path.name)
    text = FILES[1].read_text()
    (root / "HV" / "run-9-veh-1-pair-2.csv").write_text(text[: len(text) // 3])
    return root


def parts_bytes(directory: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in store.part_files(directory)}


def test_a_parts_directory_reads_as_the_single_store_does(folder, tmp_path):
    result = extract_parts("fhwa", folder, tmp_path / "parts", progress=False, metadata={"command": "test"})
    single = extract_events("fhwa", folder, progress=False)
    assert (result.units, result.n_events, result.resumed) == (9, single.n_events, 0)
    assert result.skipped == single.skipped and len(result.problems) == 1
    events = store.read_events(tmp_path / "parts")
    assert [event_key(e) for e in events] == [event_key(e) for e in single.events]
    assert len(store.part_files(tmp_path / "parts")) == 8  # one per file that could be read, even without events
    table = ds.dataset(tmp_path / "parts", format="parquet").to_table()  # the manifest and table are skipped
    assert table.num_rows == len(events) and sorted(table.column("event_id").to_pylist()) == sorted(
        e.event_id for e in events
    )
    metadata = store.read_metadata(tmp_path / "parts")
    assert metadata["command"] == "test" and metadata["source"] == "fhwa" and metadata["criteria"]["min_gap"] == 0
    assert [row["kind"] for row in metadata["skipped"]] == ["data error"]
    skipped = (tmp_path / "parts" / "_skipped.csv").read_text().splitlines()
    assert skipped[0] == "file,kind,exception,reason" and "run-9-veh-1-pair-2.csv" in skipped[1]


DIE_AT_THE_FOURTH_PART = """
import os, signal, sys
from editfollower.data import extract_parts, store

real = store.pq.write_table
calls = []

def dying(table, where, **kwargs):
    calls.append(where)
    if len(calls) == 4:  # half a part in its temporary, then kill -9
        with open(where, "wb") as file:
            file.write(b"PAR1 half a part")
        os.kill(os.getpid(), signal.SIGKILL)
    real(table, where, **kwargs)

store.pq.write_table = dying
extract_parts("fhwa", sys.argv[1], sys.argv[2], progress=False)
"""


def test_kill_9_then_rerun_extracts_only_the_missing_parts_byte_identical(folder, tmp_path):
    reference = tmp_path / "reference"
    extract_parts("fhwa", folder, reference, progress=False)
    killed = tmp_path / "killed"
    run = subprocess.run(
        [sys.executable, "-c", DIE_AT_THE_FOURTH_PART, str(folder), str(killed)], capture_output=True, timeout=300
    )
    assert run.returncode == -signal.SIGKILL, run.stderr.decode()
    orphans = [p.name for p in killed.iterdir() if p.name.startswith(".")]
    assert len(orphans) == 1 and orphans[0].startswith(".part-") and orphans[0].endswith(".tmp.parquet")
    assert len(store.part_files(killed)) == 3
    with pytest.raises(DataError, match="has not finished .*extract the missing parts"):
        store.read_events(killed)
    assert ds.dataset(killed, format="parquet").to_table().num_rows >= 0  # the orphan is invisible to pyarrow

    result = extract_parts("fhwa", folder, killed, progress=False)
    assert result.resumed == 3 and result.units == 9
    assert not [p for p in killed.iterdir() if p.name.startswith(".")]
    assert parts_bytes(killed) == parts_bytes(reference)
    assert store.read_manifest(killed)["parts"] == store.read_manifest(reference)["parts"]
    assert [event_key(e) for e in store.read_events(killed)] == [event_key(e) for e in store.read_events(reference)]


def test_a_rerun_retries_skipped_files_and_drops_parts_of_removed_ones(folder, tmp_path):
    parts = tmp_path / "parts"
    first = extract_parts("fhwa", folder, parts, progress=False)
    shutil.copy(FILES[1], folder / "HV" / "run-9-veh-1-pair-2.csv")  # the damaged file, repaired
    (folder / "HV" / FILES[2].name).unlink()
    second = extract_parts("fhwa", folder, parts, progress=False)
    assert (second.resumed, second.units, second.problems) == (7, 8, [])
    names = {p.name for p in store.part_files(parts)}
    assert store.part_name(f"HV/{FILES[2].name}") not in names and store.part_name("HV/run-9-veh-1-pair-2.csv") in names
    assert not (parts / "_skipped.csv").exists()  # nothing skipped any more: no stale table
    gained, lost = (len(fhwa.load_unit(path, Criteria())) for path in (FILES[1], FILES[2]))
    assert second.n_events == first.n_events + gained - lost


def test_a_rerun_with_other_settings_is_refused(folder, tmp_path):
    parts = tmp_path / "parts"
    extract_parts("fhwa", folder, parts, progress=False)
    with pytest.raises(DataError, match=r"other settings \(criteria: .*min_duration.*15.0.* there, .*10.0"):
        extract_parts("fhwa", folder, parts, Criteria(min_duration=10.0), progress=False)


def test_stale_temporaries_are_ours_only(tmp_path):
    ours = [".events.parquet.k2j_9x0a.tmp.parquet", ".events.parquet.skipped.csv.abcdefgh.tmp"]
    theirs = [".events.parquet.notmine", "events.parquet.k2j_9x0a.tmp.parquet", ".other.parquet.abcdefgh.tmp", "x.tmp"]
    for name in ours + theirs:
        (tmp_path / name).write_bytes(b"x")
    removed = store.remove_stale_temporaries(tmp_path, ["events.parquet", "events.parquet.skipped.csv"])
    assert sorted(p.name for p in removed) == sorted(ours)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(theirs)


def test_output_paths_are_checked_before_any_input_is_read(tmp_path):
    (tmp_path / "file").write_text("x")
    (tmp_path / "dir").mkdir()
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    cases = [
        (tmp_path / "dir", False, "dir: is a directory .name a .parquet file, or add --parts"),
        (tmp_path / "file" / "events.parquet", False, "cannot write here: .*file is a file, not a directory"),
        (tmp_path / "file" / "deeper" / "events.parquet", False, "file is a file, not a directory"),
        (tmp_path / "file", True, "file: is a file, not a parts directory"),
        (tmp_path / "foreign", True, "foreign: is a directory of other files"),
    ]
    for path, parts, message in cases:
        with pytest.raises(DataError, match=message):
            store.check_output(path, parts=parts)
    assert store.check_output(tmp_path / "new" / "events.parquet", parts=False).parent.is_dir()
    assert store.check_output(tmp_path / "dir", parts=True) == tmp_path / "dir"  # an empty directory will do


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_an_unwritable_folder_is_one_clean_error(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        with pytest.raises(DataError, match="locked/events.parquet: cannot write here"):
            store.check_output(locked / "events.parquet", parts=False)
    finally:
        locked.chmod(0o700)


def test_part_names_are_stable_and_distinct():
    assert store.part_name("HV/run-1.csv") == store.part_name("HV/run-1.csv")
    assert store.part_name("HV/run-1.csv") != store.part_name("HV_run-1.csv")  # same slug, other path
    assert store.part_name("../we ird/ä.csv").startswith("part-we_ird_.csv-")


def test_a_directory_that_is_not_a_finished_parts_store_is_refused(tmp_path):
    with pytest.raises(DataError, match="no such event store: a directory without _editfollower.json"):
        store.read_events(tmp_path)
    store.write_manifest(tmp_path, {"source": "fhwa"})
    with pytest.raises(DataError, match="has not finished"):
        store.read_metadata(tmp_path)
    manifest = tmp_path / "_editfollower.json"
    manifest.write_text(manifest.read_text().replace('"schema_version": 2', '"schema_version": 99'))
    with pytest.raises(DataError, match="parts directory of schema version 99"):
        store.read_events(tmp_path)
