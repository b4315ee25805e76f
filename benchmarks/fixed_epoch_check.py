"""The fixed-epoch check: train every (architecture, psi metric) for a fixed number of epochs on the bundled
data and compare every run's per-epoch log and evaluation figures with a reference benchmark directory made the
same way by another commit.

    python benchmarks/fixed_epoch_check.py --reference REF_DIR --out NEW_DIR

runs ``editfollower benchmark bundled --out NEW_DIR --seeds 1 --epochs 2 --max-windows 512 --threads 1 -q``
(unless NEW_DIR already holds it), then prints, per run, the largest absolute difference of the log's numbers
(all but wall times) and of the evaluation's numbers, and exits 1 if any differs.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
from pathlib import Path

COMMAND = ["benchmark", "bundled", "--seeds", "1", "--epochs", "2", "--max-windows", "512", "--threads", "1", "-q"]
#: Wall times and provenance: expected to differ between two runs of the same numbers.
IGNORED = {
    "seconds",
    "eval_seconds",
    "checkpoint",
    "package_version",
    "train_config",
    "model_config",
    "config",
    "run_config",
    "training",
}


def numbers(value: object, prefix: str = "") -> dict[str, float]:
    """Every numeric leaf of a JSON value, keyed by its path."""
    out: dict[str, float] = {}
    if isinstance(value, dict):
        for key, item in value.items():
            if key not in IGNORED:
                out.update(numbers(item, f"{prefix}.{key}" if prefix else str(key)))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            out.update(numbers(item, f"{prefix}[{i}]"))
    elif isinstance(value, int | float):  # booleans too
        out[prefix] = float(value)
    return out


def log_numbers(path: Path) -> dict[str, float]:
    """The per-epoch log's numbers but its wall times, keyed by ``epoch:column``."""
    with path.open() as f:
        rows = list(csv.DictReader(f))
    return {f"{r['epoch']}:{k}": float(v) for r in rows for k, v in r.items() if k not in IGNORED and v != ""}


def largest_difference(a: dict[str, float], b: dict[str, float]) -> tuple[float, str]:
    """The largest absolute difference over the keys of either (a key missing from one: inf) and where."""
    worst, where = 0.0, ""
    for key in sorted(set(a) | set(b)):
        x, y = a.get(key), b.get(key)
        if x is None or y is None:
            d = math.inf
        elif math.isnan(x) and math.isnan(y):
            d = 0.0
        else:
            d = abs(x - y) if not (math.isnan(x) or math.isnan(y)) else math.inf
        if d > worst:
            worst, where = d, key
    return worst, where


def main() -> int:
    """Run (or reuse) the new benchmark and compare it with the reference, run by run."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reference", required=True, type=Path)
    parser.add_argument("--out", required=True, type=Path)
    args = parser.parse_args()
    if not list(args.out.glob("runs/seed0/*/evaluation.json")):
        subprocess.run(
            [sys.executable, "-m", "editfollower.cli", *COMMAND[:2], "--out", str(args.out), *COMMAND[2:]], check=True
        )
    differing = 0
    print(f"{'run':32s} {'log':>10s} {'evaluation':>10s}  where")
    for ref in sorted(args.reference.glob("runs/seed*/*/")):
        new = args.out / ref.relative_to(args.reference)
        if not (new / "log.csv").exists():
            print(f"{ref.name:32s} missing in {args.out}")
            differing += 1
            continue
        log_d, log_at = largest_difference(log_numbers(ref / "log.csv"), log_numbers(new / "log.csv"))
        ev_d, ev_at = largest_difference(
            numbers(json.loads((ref / "evaluation.json").read_text())),
            numbers(json.loads((new / "evaluation.json").read_text())),
        )
        differing += (log_d > 0) + (ev_d > 0)
        where = ", ".join(w for w in (log_at, ev_at) if w)
        print(f"{ref.name:32s} {log_d:10.3g} {ev_d:10.3g}  {where}")
    print("identical" if not differing else f"{differing} differences")
    return 1 if differing else 0


if __name__ == "__main__":
    sys.exit(main())
