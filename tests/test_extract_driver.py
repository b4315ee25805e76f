"""The extraction driver at scale: bad files skipped and listed, non-data files set aside, --strict, loader
bugs, object-storage inputs through pyarrow.fs, and the Ray engine."""

from __future__ import annotations

import dataclasses
import shutil
import sys
from pathlib import Path

import pytest

from editfollower import data
from editfollower.bundled import bundled
from editfollower.core.errors import DataError, MissingDependencyError
from editfollower.core.types import event_key
from editfollower.data import (
    DATA_ERROR,
    INTERNAL_ERROR,
    NOT_DATA,
    SkippedFilesWarning,
    extract_events,
    load_events,
    non_data_note,
)
from editfollower.data import fhwa as fhwa_module

FHWA = bundled("fhwa").path
GOOD = sorted((FHWA / "HV").glob("run-1-veh-*.csv"))[:5]


def keys(events):
    return [event_key(e) for e in events]


@pytest.fixture()
def folder(tmp_path: Path) -> Path:
    """Five good FHWA pair files, a truncated one and a specification sheet, as a release folder might hold."""
    root = tmp_path / "in"
    (root / "HV").mkdir(parents=True)
    for path in GOOD:
        shutil.copy(path, root / "HV" / path.name)
    text = GOOD[0].read_text()
    (root / "HV" / "run-9-veh-1-pair-2.csv").write_text(text[: len(text) // 3])  # cut mid-row
    (root / "HV" / "vehicle_specifications.csv").write_text("vehicle,length\nA,4.5\n")
    return root


@pytest.fixture(scope="module")
def good_events():
    return [event for path in GOOD for event in fhwa_module.load_unit(path, data.Criteria())]


def test_a_bad_file_is_skipped_and_listed_and_the_rest_extracted(folder, good_events):
    result = extract_events("fhwa", folder, progress=False)
    assert keys(result.events) == keys(good_events) and result.n_events == len(good_events) > 0
    assert result.units == 6  # the specification sheet is not a unit
    assert [(Path(s.file).name, s.kind, s.exception) for s in result.skipped] == [
        ("vehicle_specifications.csv", NOT_DATA, ""),
        ("run-9-veh-1-pair-2.csv", DATA_ERROR, "DataError"),
    ]
    assert "run-9-veh-1-pair-2.csv: cannot read as CSV" in result.skipped[1].reason
    assert result.summary().startswith("1 of 6 file(s) skipped (1 data error); 1 non-data file(s) set aside")
    with pytest.warns(SkippedFilesWarning, match="1 of 6 file.*the first: .*run-9-veh-1-pair-2.csv: cannot read"):
        assert keys(load_events("fhwa", folder, progress=False)) == keys(good_events)


def test_strict_stops_at_the_first_bad_file(folder):
    with pytest.raises(DataError, match=r"run-9-veh-1-pair-2\.csv: cannot read as CSV.*--strict"):
        extract_events("fhwa", folder, progress=False, strict=True)


def test_worker_processes_give_the_same_events_and_table(folder):
    one = extract_events("fhwa", folder, progress=False)
    two = extract_events("fhwa", folder, progress=False, workers=2)
    assert keys(two.events) == keys(one.events) and two.skipped == one.skipped


def test_a_loader_bug_is_listed_with_its_type_and_strict_shows_its_traceback(folder, monkeypatch):
    real = fhwa_module.load_unit

    def buggy(path, criteria, **options):
        if path.name == GOOD[1].name:
            return 1 / 0
        return real(path, criteria, **options)

    monkeypatch.setattr(fhwa_module, "load_unit", buggy)
    result = extract_events("fhwa", folder, progress=False)  # in this process: the patched loader runs
    bug = next(s for s in result.skipped if s.kind == INTERNAL_ERROR)
    assert (Path(bug.file).name, bug.exception) == (GOOD[1].name, "ZeroDivisionError")
    assert "division by zero" in bug.reason and len(result.problems) == 2
    with pytest.raises(RuntimeError, match=r"ZeroDivisionError: .*division by zero(.|\n)*Traceback"):
        extract_events("fhwa", folder / "HV" / GOOD[1].name, progress=False, strict=True)


def test_a_missing_extra_stops_the_whole_job(folder, monkeypatch):
    def needs_extra(path, criteria, **options):
        raise MissingDependencyError("this source needs protobuf: pip install 'editfollower[waymo]'")

    monkeypatch.setattr(fhwa_module, "load_unit", needs_extra)
    with pytest.raises(MissingDependencyError, match="pip install"):
        extract_events("fhwa", folder, progress=False)


def test_every_file_bad_raises_the_first_error(tmp_path):
    for name in ("a.csv", "b.csv"):
        (tmp_path / name).write_text("x,y\n1,2\n")
    with pytest.raises(DataError, match=r"a\.csv: missing column.*\(2 of 2 files could not be used"):
        extract_events("fhwa", tmp_path, progress=False)


def test_non_data_names_and_a_folder_of_notes_only(tmp_path):
    plain = sys.modules[__name__]  # a module without classify: the generic names decide
    names = ("README.md", "readme_first.csv", "manual.PDF", "notes.txt", "LICENSE", "Veh_specifications.csv")
    notes = {name: non_data_note(plain, Path(name)) for name in names}
    assert all(note and note.startswith("note: ") for note in notes.values()), notes
    assert non_data_note(plain, Path("run-1-veh-68-pair-100.csv")) is None
    (tmp_path / "README.csv").write_text("not data\n")
    (tmp_path / "AstaZero_veh_specifications.csv").write_text("vehicle,length\n")
    with pytest.raises(DataError, match="holds no data file, only: documentation .README., specification sheet"):
        extract_events("fhwa", tmp_path, progress=False)
    # a file named on its own is always loaded: its own error, not a note
    with pytest.raises(DataError, match=r"README\.csv: missing column"):
        extract_events("fhwa", tmp_path / "README.csv", progress=False)


def test_unknown_engine_is_refused_before_any_file_is_read():
    with pytest.raises(DataError, match="unknown engine 'spark'; engines: pool, ray"):
        extract_events("fhwa", "does/not/matter", engine="spark", progress=False)


def test_ray_not_installed_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    with pytest.raises(MissingDependencyError, match=r"pip install 'editfollower\[dist\]'"):
        extract_events("fhwa", FHWA, engine="ray", progress=False)


# ------------------------------------------------------------------------------------ object storage (pyarrow.fs)


def test_a_file_uri_gives_the_local_events_and_names_remote_files(folder, good_events, tmp_path, monkeypatch):
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    monkeypatch.setattr("tempfile.tempdir", str(scratch))  # where the copies for the loader go
    uri = folder.as_uri()
    result = extract_events("fhwa", uri, progress=False)
    assert keys(result.events) == keys(good_events)
    assert [s.file for s in result.skipped] == [
        f"{uri}/HV/vehicle_specifications.csv",
        f"{uri}/HV/run-9-veh-1-pair-2.csv",
    ]
    assert result.skipped[1].reason.startswith(f"{uri}/HV/run-9-veh-1-pair-2.csv: cannot read as CSV")
    assert list(scratch.iterdir()) == []  # every temporary copy removed
    one = extract_events("fhwa", (folder / "HV" / GOOD[1].name).as_uri(), progress=False)  # 546 samples
    assert keys(one.events) == keys(fhwa_module.load_unit(GOOD[1], data.Criteria()))
    assert one.events[0].leader_type == "HV"  # the layout is kept: FHWA reads HV/ACC from the folder name
    with pytest.raises(DataError, match=r"file:///.*/nowhere: no such file or directory"):
        extract_events("fhwa", (tmp_path / "nowhere").as_uri(), progress=False)


# A source defined here: a unit ``NAME.pair`` reads ``NAME.meta`` beside it, which unit_files() declares.


def discover(path: Path) -> list[Path]:
    """Every ``*.pair`` file under ``path``."""
    return sorted(path.rglob("*.pair")) if path.is_dir() else [path]


def unit_files(unit: Path) -> list[Path]:
    """A unit reads its meta file too."""
    return [unit, unit.with_suffix(".meta")]


def load_unit(path: Path, criteria: data.Criteria) -> list:
    """One event per unit, whose leader id is the meta file's text."""
    from tests.helpers import make_event

    meta = path.with_suffix(".meta")
    if not meta.is_file():
        raise DataError("missing meta file", meta)
    event = make_event(f"test/{path.stem}/1-2/0", recording=path.stem)
    return [dataclasses.replace(event, leader_id=meta.read_text())]


def test_unit_files_are_copied_together_from_object_storage(tmp_path, monkeypatch):
    monkeypatch.setitem(data.SOURCES, "pairs", __name__)
    for name in ("a", "b"):
        (tmp_path / f"{name}.pair").write_text("")
        (tmp_path / f"{name}.meta").write_text(f"leader-{name}")
    (tmp_path / "b.meta").unlink()
    result = extract_events("pairs", tmp_path.as_uri(), progress=False)
    assert [e.leader_id for e in result.events] == ["leader-a"]
    assert result.skipped[0].reason == f"{tmp_path.as_uri()}/b.meta: missing meta file"


def test_highd_recordings_over_a_uri_bring_their_meta_files(tmp_path, monkeypatch):
    from tests.test_data_highd import CRITERIA, write_recording

    write_recording(tmp_path, "01")
    local = extract_events("highd", tmp_path, CRITERIA, progress=False)
    remote = extract_events("highd", tmp_path.as_uri(), CRITERIA, progress=False)
    assert keys(remote.events) == keys(local.events) and not remote.skipped
    one = extract_events("highd", (tmp_path / "01_tracks.csv").as_uri(), CRITERIA, progress=False)
    assert keys(one.events) == keys(local.events)


# ----------------------------------------------------------------------------------------------------------- Ray


def test_ray_engine_gives_the_pool_s_events_table_and_parts(folder, tmp_path):
    ray = pytest.importorskip("ray", reason="the [dist] extra (ray) is not installed")
    from editfollower.data import extract_parts, store

    pool = extract_events("fhwa", folder, progress=False, workers=2)
    extract_parts("fhwa", folder, tmp_path / "pool", progress=False, workers=2)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)  # as on a cluster: the driver joins it
    try:
        on_ray = extract_events("fhwa", folder.as_uri(), progress=False, engine="ray")
        extract_parts("fhwa", folder, tmp_path / "ray", progress=False, engine="ray")
        assert ray.is_initialized()  # a Ray the driver did not start is left running
    finally:
        ray.shutdown()
    assert keys(on_ray.events) == keys(pool.events)
    assert [(Path(s.file).name, s.kind) for s in on_ray.skipped] == [(Path(s.file).name, s.kind) for s in pool.skipped]
    parts = {p.name: p.read_bytes() for p in store.part_files(tmp_path / "ray")}
    assert parts == {p.name: p.read_bytes() for p in store.part_files(tmp_path / "pool")} and parts
