"""Event store (Parquet) and the grouped, seeded, stable split."""

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from editfollower.core.errors import DataError, SchemaError
from editfollower.core.types import event_key
from editfollower.data import store
from editfollower.data.split import FRACTIONS, SPLITS, assign_splits, split_events
from tests.helpers import make_event


def _events(k=5):
    return [make_event(f"test/r{i % 2}/{i}-2/0", recording=f"r{i % 2}", follower=str(i), seed=i) for i in range(k)]


def test_round_trip_is_bit_identical(tmp_path):
    events = _events()
    path = store.write_events(tmp_path / "ev.parquet", events, {"criteria": {"min_duration": 15.0}})
    back = store.read_events(path)
    assert [event_key(e) for e in back] == [event_key(e) for e in events]
    assert back[0].a_leader.size == events[0].n_samples  # NaN-filled arrays survive too
    assert store.read_metadata(path) == {"criteria": {"min_duration": 15.0}}
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind


def test_foreign_and_other_version_files_are_refused(tmp_path):
    foreign = tmp_path / "foreign.parquet"
    pq.write_table(pa.table({"x": [1, 2]}), foreign)
    with pytest.raises(SchemaError, match="foreign.parquet: not an editfollower event store"):
        store.read_events(foreign)
    table = store.events_to_table(_events(1))
    meta = dict(table.schema.metadata)
    meta[b"editfollower.schema_version"] = b"99"
    old = tmp_path / "v99.parquet"
    pq.write_table(table.replace_schema_metadata(meta), old)
    with pytest.raises(SchemaError, match="schema version 99"):
        store.read_events(old)


def test_truncated_and_missing_files(tmp_path):
    path = store.write_events(tmp_path / "ev.parquet", _events())
    data = path.read_bytes()
    cut = tmp_path / "cut.parquet"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match="cut.parquet: not a readable Parquet file"):
        store.read_events(cut)
    with pytest.raises(DataError, match="no such event store"):
        store.read_events(tmp_path / "absent.parquet")


def test_failed_write_keeps_the_old_store(tmp_path, monkeypatch):
    path = store.write_events(tmp_path / "ev.parquet", _events(2))
    before = path.read_bytes()

    def broken(table, where, **kwargs):
        Path(where).write_bytes(b"PAR1 half")
        raise OSError("disk full")

    monkeypatch.setattr(store.pq, "write_table", broken)
    with pytest.raises(OSError, match="disk full"):
        store.write_events(path, _events(4))
    assert path.read_bytes() == before
    assert list(tmp_path.iterdir()) == [path]


def test_duplicate_ids_are_refused(tmp_path):
    event = make_event()
    with pytest.raises(DataError, match="duplicate event ids"):
        store.write_events(tmp_path / "ev.parquet", [event, event])


def _population(n_groups, events_per_group=2, recording_of=lambda g: f"rec{g % 7}"):
    return [
        make_event(f"test/{recording_of(g)}/{g}-x/{k}", n=20, recording=recording_of(g), follower=str(g), seed=g)
        for g in range(n_groups)
        for k in range(events_per_group)
    ]


def test_split_groups_followers_and_is_seeded():
    events = _population(300)
    names = assign_splits(events, seed=0)
    by_group = {}
    for event, name in zip(events, names, strict=True):
        by_group.setdefault(event.group, set()).add(name)
    assert all(len(v) == 1 for v in by_group.values())
    assert assign_splits(events, seed=0) == names
    assert assign_splits(events, seed=1) != names
    shares = [names.count(s) / len(names) for s in SPLITS]
    assert shares == pytest.approx(FRACTIONS, abs=0.06)


def test_split_is_stable_when_another_recording_grows():
    events = _population(100)
    before = dict(zip([e.event_id for e in events], assign_splits(events, seed=3), strict=True))
    extra = [make_event(f"test/new/{g}-x/0", n=20, recording="new", follower=str(g)) for g in range(50)]
    grown = events[:40] + extra + events[40:]
    after = dict(zip([e.event_id for e in grown], assign_splits(grown, seed=3), strict=True))
    assert all(after[k] == v for k, v in before.items())
    parts = split_events(grown, seed=3)
    assert sum(len(p) for p in parts.values()) == len(grown)


def test_bad_fractions():
    with pytest.raises(ValueError, match="fractions"):
        assign_splits(_events(), fractions=(0.5, 0.5, 0.5))


def test_atomic_write_gives_a_normal_file_mode(tmp_path):
    import os

    from editfollower.core.files import atomic_write

    old = os.umask(0o022)
    try:
        path = atomic_write(tmp_path / "out.txt", lambda tmp: tmp.write_text("x"))
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o644 and path.read_text() == "x"
