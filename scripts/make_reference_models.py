"""Train the shipped reference models on the bundled FHWA pairs and write them into the package.

Each model is trained with the command recorded beside it, evaluated on the test split of its split seed, and
copied with its figures into ``src/editfollower/bundled/models`` (``models.json``, read by
:mod:`editfollower.bundled.reference`). Run by hand: ``python scripts/make_reference_models.py [--work DIR]``; a model
whose run directory under ``--work`` already holds a ``model.pt`` is evaluated, not trained again.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from editfollower.bundled import bundled
from editfollower.bundled.reference import INDEX, MODELS_DIR
from editfollower.cli import main as cli
from editfollower.data import load_events
from editfollower.experiments.evaluate import evaluate_checkpoint, flatten_evaluation
from editfollower.models.checkpoint import load_checkpoint

#: name -> (what it is, the `editfollower train` arguments after the event store): the main job's settings
#: (configs/main.toml; no benchmark preset fits these per-event ACC-model runs), split seed 0
MODELS: dict[str, tuple[str, list[str]]] = {
    "edit_lstm_idm_headway": (
        "Edit_LSTM_IDM (headway, one IDM parameter set per event, the ACC model: IDM with the constant-acceleration"
        " heuristic): the ACC knob; psi is the inverse time gap, so a factor above 1 shortens the gap",
        [
            *("--model", "lstm_idm", "--courtesy", "headway", "--per-event", "--cah"),
            *("--comfort-weight", "1", "--jerk-weight", "10"),
        ],
    ),
    "lstm_idm": (
        "LSTM_IDM baseline (one IDM parameter set per event, the ACC model): drives like the driver its history"
        " shows, no knob",
        ["--model", "lstm_idm", "--courtesy", "none", "--per-event", "--cah"],
    ),
}
DEFAULT = "edit_lstm_idm_headway"
SEED = ["--seed", "0", "--split-seed", "0", "--threads", "1"]
KEPT = (
    "spacing_mse",
    "speed_mse",
    "rms_jerk",
    "collision_rate",
    "time_gap_mean_s",
    "anchor_spacing_mse",
    "anchor_rms_jerk",
    "anchor_collision_rate",
    "sweep_spearman",
    "wrong_way_fraction",
    "behaved_ratio",
    "time_gap_change_s",
    "time_gap_monotone",
    "sweep_rms_jerk_max",
    "sweep_collision_rate_max",
    "n_events",
)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", default="runs/reference", help="run directories (kept)")
    args = parser.parse_args()
    events = load_events("fhwa", bundled("fhwa").path, progress=False)  # what `train bundled` reads
    entries = {}
    for name, (title, flags) in MODELS.items():
        run_dir = Path(args.work) / name
        command = ["train", "bundled", *flags, "--out", str(run_dir), *SEED, "-q"]
        if not (run_dir / "model.pt").is_file():
            print(f"training {name}: editfollower {' '.join(command)}", flush=True)
            if cli(command) != 0:
                return 1
        checkpoint = load_checkpoint(run_dir / "model.pt")
        record = flatten_evaluation(evaluate_checkpoint(checkpoint, events, split="test"))
        figures = {k: record.get(k) for k in KEPT if record.get(k) is not None}
        shown = (f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in figures.items())
        print(f"{name}: " + ", ".join(shown))
        entries[name] = {
            "file": f"{name}.pt",
            "title": title,
            "command": "editfollower " + " ".join(c if c != str(run_dir) else f"runs/{name}" for c in command),
            "data_fingerprint": checkpoint.fingerprint,
            "package_version": checkpoint.version,
            "figures": figures,
            "figures_split": "test split of split seed 0",
        }
    MODELS_DIR.mkdir(parents=True, exist_ok=True)
    for name in entries:
        shutil.copyfile(Path(args.work) / name / "model.pt", MODELS_DIR / f"{name}.pt")
    INDEX.write_text(json.dumps({"default": DEFAULT, "models": entries}, indent=2) + "\n")
    print(f"wrote {len(entries)} models and {INDEX}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
