"""The bundled ZalaZone event store: listed, read as ``bundled:zalazone``, its metadata kept, rebuilt bit for bit."""

from __future__ import annotations

import collections
import subprocess
import sys
from pathlib import Path

import pytest

from editfollower.bundled import BUNDLED, bundled
from editfollower.cli import main
from editfollower.cli_commands import _read_store
from editfollower.data.store import read_events, read_metadata

ROOT = Path(__file__).resolve().parents[1]
ZIP = ROOT / ".." / "shared" / "data" / "openacc-zalazone" / "ZalaZone.zip"


def test_the_store_ships_with_its_notice_and_stays_small():
    dataset = bundled("zalazone")
    store = dataset.path / dataset.store
    assert store.stat().st_size <= 10_000_000
    notice = (dataset.path / "NOTICE.md").read_text()
    assert "Joint Research Centre (JRC), OpenACC database" in notice and "converted to an event store" in notice
    assert "CC BY 4.0" in (dataset.path / "copyright.txt").read_text()
    assert read_metadata(store)["input"] == "ZalaZone.zip"
    assert BUNDLED["fhwa"].store == ""  # `bundled` stays FHWA's raw files


def test_bundled_zalazone_reads_wherever_a_store_is_asked_and_keeps_the_settings(capsys):
    events = _read_store("bundled:zalazone")
    assert len(events) == 283 and {e.source for e in events} == {"openacc"}
    assert all(e.recording.startswith("ZalaZone/") for e in events)
    settings = collections.Counter(e.meta["distance_setting"] for e in events)
    assert settings == {"S": 206, "L": 71, "M": 6}
    assert {e.meta["acc"] for e in events} == {"1"}
    assert {e.meta["follower_make"] for e in events} >= {"AUDI", "BMW", "TESLA", "MERCEDES"}
    assert [e.event_id for e in _read_store("bundled")] == [e.event_id for e in _read_store("bundled:fhwa")]
    assert main(["datasets"]) == 0
    assert "zalazone source=openacc  an event store" in capsys.readouterr().out


def test_extract_refuses_a_bundled_store(tmp_path, capsys):
    assert main(["extract", "openacc", "bundled:zalazone", "-o", str(tmp_path / "x.parquet"), "-q"]) == 2
    assert "bundled:zalazone is an event store already" in capsys.readouterr().err


@pytest.mark.skipif(not ZIP.is_file(), reason="the ZalaZone zip is not beside the repository")
def test_the_script_rebuilds_the_same_bytes(tmp_path):
    dataset = bundled("zalazone")
    shipped = (dataset.path / dataset.store).read_bytes()
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "make_zalazone_store.py"), str(ZIP)],
                          capture_output=True, text=True, check=False)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert (dataset.path / dataset.store).read_bytes() == shipped
    assert len(read_events(dataset.path / dataset.store)) == 283
