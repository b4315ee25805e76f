"""Rebuild the bundled ZalaZone event store from the JRC OpenACC ZalaZone campaign as released.

Extracts every car-following event of the campaign's ``ZalaZone.zip`` with the default criteria and writes
``src/editfollower/bundled/openacc-zalazone/events.parquet`` with the campaign's copyright text beside it
(``NOTICE.md`` there says what was changed). Run by hand: ``python scripts/make_zalazone_store.py ZIP``; the same
zip gives the same bytes.
"""

from __future__ import annotations

import argparse
import sys
import zipfile
from pathlib import Path

from editfollower.bundled import bundled
from editfollower.data import Criteria, extract_events
from editfollower.data.store import write_events

MAX_BYTES = 10_000_000  # the package data budget of one bundled dataset


def main(argv: list[str] | None = None) -> int:
    """Write the store and the copyright text; 0 on success, 1 when the store outgrows :data:`MAX_BYTES`."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("zip", type=Path, help="ZalaZone.zip as released")
    args = parser.parse_args(argv)
    dataset = bundled("zalazone")
    criteria = Criteria()
    result = extract_events(dataset.source, args.zip, criteria, progress=False)
    target = dataset.path / dataset.store
    metadata = {
        "source": dataset.source,
        "criteria": vars(criteria),
        "bundled": dataset.name,
        "input": args.zip.name,  # not the absolute path: the bytes must not depend on where the zip lies
        "skipped": [
            {**s.row(), "file": s.file.split(".zip/", 1)[-1], "reason": s.reason.split(": ", 1)[-1]}
            for s in result.skipped
        ],
    }
    write_events(target, result.events, metadata)
    with zipfile.ZipFile(args.zip) as zipped:
        (dataset.path / "copyright.txt").write_bytes(zipped.read("ZalaZone/copyright.txt"))
    size = target.stat().st_size
    print(f"{result.n_events} events -> {target} ({size / 1e6:.1f} MB); {result.summary()}")
    return 0 if size <= MAX_BYTES else 1


if __name__ == "__main__":
    sys.exit(main())
