"""Extraction at scale: events per second of the process pool (1 and 2 workers) and of Ray on the same CPUs.

Writes a few hundred synthetic highD recordings (``extract_highd.write_recording``: the full highD layout, three
CSV files per recording, Newell traffic that gives many >= 15 s events), extracts them with every engine, checks
that every engine gives the same events (printed: ``identical events: yes``) and prints, per engine, the wall
time and events/s. Ray is timed twice: ``ray (cold)`` includes starting a local Ray (``ray.init``) inside the
extraction, ``ray (warm)`` runs on a Ray started beforehand, as on a cluster that is already up; the aim is Ray
(warm) at 0.8x the pool's events/s or better with the same number of CPUs.

Run by hand, from the repository root: ``OMP_NUM_THREADS=1 python benchmarks/extract_scale.py [--recordings 300]
[--rows 60000] [--cpus 2] [--out DIR] [--reuse] [--clean]`` (OMP_NUM_THREADS=1 keeps each worker's pyarrow CSV
reader on one thread, so the engines share the CPUs alike). Ray needs the ``[dist]`` extra; without it only the
pool is timed.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import pyarrow as pa
from extract_highd import write_recording  # the script's folder is on sys.path when it is run as a script

from editfollower.core.types import event_key
from editfollower.data import extract_events


def write_recordings(folder: Path, count: int, rows: int, reuse: bool) -> list[Path]:
    """``count`` recordings of about ``rows`` tracks rows each (seeds 1..count) under ``folder``."""
    paths = []
    for i in range(1, count + 1):
        tracks = folder / f"{i:03d}_tracks.csv"
        if not (reuse and tracks.exists()):
            write_recording(folder, rows, seed=i, prefix=f"{i:03d}")
        paths.append(tracks)
    return paths


def timed(run: Callable[[], list]) -> tuple[float, list]:
    """Wall time [s] of one call, and its result."""
    start = time.perf_counter()
    result = run()
    return time.perf_counter() - start, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--recordings", type=int, default=300, help="highD recordings to write (300)")
    parser.add_argument("--rows", type=int, default=60_000, help="tracks rows per recording (60000: about 74 events)")
    parser.add_argument("--cpus", type=int, default=2, help="workers of the largest pool and CPUs of Ray (2)")
    parser.add_argument("--out", type=Path, default=Path("/tmp/editfollower-bench-scale"), help="data folder")
    parser.add_argument("--reuse", action="store_true", help="keep recordings already written under --out")
    parser.add_argument("--clean", action="store_true", help="delete the recordings afterwards")
    args = parser.parse_args()

    folder = args.out / f"highd-{args.recordings}x{args.rows}"  # every file in it is extracted
    start = time.perf_counter()
    paths = write_recordings(folder, args.recordings, args.rows, args.reuse)
    size = sum(p.stat().st_size for p in folder.iterdir()) / 1e6
    written = time.perf_counter() - start
    print(f"{len(paths)} highD recordings of {args.rows} rows, {size:.0f} MB, written in {written:.0f} s")
    print(f"pyarrow {pa.__version__}, {pa.cpu_count()} CPU thread(s) per process")

    runs: dict[str, tuple[float, list]] = {}
    for workers in sorted({1, args.cpus}):
        runs[f"pool, {workers} worker(s)"] = timed(
            lambda w=workers: extract_events("highd", folder, workers=w, progress=False).events
        )
    try:
        import ray
    except ImportError:
        print("ray is not installed (pip install 'editfollower[dist]'): only the pool is timed")
    else:
        runs[f"ray (cold), {args.cpus} CPUs"] = timed(
            lambda: extract_events("highd", folder, engine="ray", workers=args.cpus, progress=False).events
        )
        started, _ = timed(
            lambda: ray.init(
                num_cpus=args.cpus, include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR
            )
        )
        runs[f"ray (warm), {args.cpus} CPUs"] = timed(
            lambda: extract_events("highd", folder, engine="ray", progress=False).events
        )
        ray.shutdown()
        print(f"ray.init of a local Ray: {started:.1f} s")

    reference = [event_key(e) for e in next(iter(runs.values()))[1]]
    identical = all([event_key(e) for e in events] == reference for _, events in runs.values())
    print(f"{'engine':<24} {'events':>7} {'wall [s]':>9} {'events/s':>9} {'x pool':>7}")
    pool = next((len(ev) / s for name, (s, ev) in runs.items() if name.startswith(f"pool, {args.cpus} ")), None)
    for name, (seconds, events) in runs.items():
        rate = len(events) / seconds
        print(f"{name:<24} {len(events):>7} {seconds:>9.2f} {rate:>9.0f} {rate / pool:>7.2f}")
    print(f"identical events: {'yes' if identical else 'NO'}")
    if args.clean:
        shutil.rmtree(args.out, ignore_errors=True)


if __name__ == "__main__":
    main()
