"""A training run's directory: the files it holds, the per-epoch log, and whether a run in it can resume.

A run directory holds ``model.pt`` (the best checkpoint so far), ``last.pt`` (the state at the end of the last
finished epoch: weights, optimizer, early-stopping counters, the log and the time used) and ``log.csv`` (one row
per epoch); :mod:`editfollower.training.train` writes them, and ``config.toml``, the run's resolved configuration
(:class:`~editfollower.config.RunConfig`). A resume with another model, training or window config, or other
events, is refused; only the stopping rules (:data:`RESUMABLE_KEYS`) may change.
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from editfollower.config import RunConfig, load_run_config, toml_text
from editfollower.core.errors import EditFollowerError
from editfollower.core.files import atomic_write
from editfollower.models.checkpoint import read_payload

#: The columns of ``log.csv``, one row per finished epoch.
LOG_COLUMNS = (
    "epoch",
    "train_total",
    "train_speed",
    "train_spacing",
    "train_courtesy",
    "train_courtesy_extra",
    "train_safety",
    "train_knob",
    "val_total",
    "val_speed",
    "val_spacing",
    "val_courtesy",
    "val_courtesy_extra",
    "val_knob",
    "val_sweep_spearman",
    "val_wrong_way",
    "val_behaved_ratio",
    "val_knob_shortfall",
    "val_comfort_shortfall",
    "seconds",
    "best",
)
#: Training settings a resume may change: they decide when to stop, not the numbers of any epoch.
RESUMABLE_KEYS = frozenset({"epochs", "patience", "budget_minutes"})
RUN_FILES = ("model.pt", "last.pt", "log.csv")
#: The run's resolved configuration, beside its files.
CONFIG_FILE = "config.toml"


def write_run_config(path: Path, run: RunConfig, header: str = "") -> Path:
    """Write ``run`` as TOML (``[model]``, ``[train]``, ``[windows]``; ``--config`` reads it back) atomically."""
    note = header or "The resolved configuration of this run (editfollower train --config reads it)."
    text = toml_text(run.to_dict(), note)
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"), ".toml")


@dataclass
class TrainState:
    """What survives between epochs (and in ``last.pt``).

    Attributes:
        epoch: finished epochs. best_val, best_epoch: validation loss of the kept epoch and its (1-based) number.
        best_shortfall: the kept epoch's knob + comfort shortfall (0 for baselines and ``selection="loss"``);
        :func:`~editfollower.training.train.selection_score` of the two is what the kept epoch minimises.
        stale_epochs: finished epochs since the last improvement. log: one dict per finished epoch (LOG_COLUMNS).
        seconds: training wall time of the finished epochs [s], summed over resumes (rank 0's clock).
        world_size: processes of the last session (a resume under another world size trains on, with other
            per-rank request draws).
        comfort_reference: the warm-start baseline's pooled RMS jerk on the validation sweep windows [m/s^3],
            what the comfort part of the selection judges against; None without a warm start (rank 0's figure).
    """

    epoch: int = 0
    best_val: float = math.inf
    best_epoch: int = -1
    best_shortfall: float = 0.0
    stale_epochs: int = 0
    log: list[dict[str, float]] = field(default_factory=list)
    seconds: float = 0.0
    world_size: int = 1
    comfort_reference: float | None = None


def write_log(path: Path, log: list[dict[str, float]]) -> None:
    """log.csv from the state's rows, atomically and synced to disk."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=LOG_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in log:
        writer.writerow({k: row.get(k, "") for k in LOG_COLUMNS})

    def write(tmp: Path) -> None:
        with open(tmp, "w", encoding="utf-8", newline="") as handle:
            handle.write(buffer.getvalue())
            handle.flush()
            os.fsync(handle.fileno())

    atomic_write(path, write, ".csv")


def read_log(path: Path) -> list[dict[str, float]]:
    """The rows of a run's ``log.csv`` as numbers (NaN for an empty cell or a column the file lacks); empty where
    the file is missing or cannot be read (a run not started, or foreign files)."""
    try:
        with open(path, encoding="utf-8", newline="") as handle:
            rows = list(csv.DictReader(handle))
    except (OSError, UnicodeDecodeError, csv.Error):
        return []

    def number(text: str | None) -> float:
        try:
            return float(text) if text not in (None, "") else math.nan
        except ValueError:
            return math.nan

    return [{k: number(row.get(k)) for k in LOG_COLUMNS} for row in rows]


def aims_reached(log: list[dict[str, float]]) -> tuple[int, float] | None:
    """The first epoch whose validation sweep met the knob aims and the comfort aims (both shortfalls 0, what
    the selection counts as met) and the training time through that epoch [s]; None when no epoch did (or the
    log holds no sweep: a baseline)."""
    seconds = 0.0
    for row in log:
        seconds += row["seconds"] if math.isfinite(row["seconds"]) else 0.0
        if row["val_knob_shortfall"] == 0.0 and row["val_comfort_shortfall"] == 0.0:
            return int(row["epoch"]), seconds
    return None


def resume_problems(saved: dict[str, Any], meta: dict[str, Any]) -> list[str]:
    """What differs between the saved run's settings and this call's (empty: resumable)."""
    problems = []
    if saved.get("fingerprint") != meta["fingerprint"]:
        problems.append(
            f"other events (dataset fingerprint {str(saved.get('fingerprint'))[:12]} there, "
            f"{meta['fingerprint'][:12]} here)"
        )
    try:  # a last.pt from before the run configuration: its model and training config, read as a checkpoint's
        stored = load_run_config(saved).to_dict()
    except EditFollowerError:
        stored = {}
    for name, skip in (("model", frozenset()), ("train", RESUMABLE_KEYS), ("windows", frozenset())):
        old, new = stored.get(name) or {}, meta["run_config"][name]
        keys = sorted((set(old) | set(new)) - skip)
        show = lambda values, k: repr(values[k]) if k in values else "(unset)"  # noqa: E731
        diff = [f"{k}: {show(old, k)} there, {show(new, k)} here" for k in keys if old.get(k) != new.get(k)]
        if diff:
            problems.append(f"another {name} config ({'; '.join(diff)})")
    return problems


def open_run(out: Path, resume: bool, meta: dict[str, Any], overwrite: bool = False) -> tuple[str, Any]:
    """Rank 0's look at the run directory: ``("fresh", None)``, ``("resume", saved state)`` or ``("error", text)``.

    A directory holding a run (``model.pt``, ``last.pt`` or ``log.csv``) is never trained over unless
    ``overwrite``: without ``resume`` it is refused, and with ``resume`` but no ``last.pt`` (a finished run whose
    last.pt was removed, or one that is not ours) too, since a fresh run would replace its ``model.pt``. With
    ``overwrite`` the run starts afresh there (:func:`clear_run` removes its files), or with ``resume`` continues
    from its last.pt where there is one. Errors travel as text so that every rank raises the same one instead of
    waiting for rank 0 forever.
    """
    last_path = out / "last.pt"
    existing = [name for name in RUN_FILES if (out / name).exists()]
    if existing and not overwrite and not (resume and last_path.exists()):
        why = "it has no last.pt to resume from" if resume else "pass resume (--resume) to continue it"
        return "error", (
            f"{out} already holds a training run ({', '.join(existing)}); {why}. Pass --overwrite to train afresh "
            "over it (its model.pt is replaced), or pick another --out"
        )
    if not (resume and last_path.exists()):
        return "fresh", None  # nothing there, or overwrite asked for
    try:
        payload = read_payload(last_path)
    except EditFollowerError as error:
        return "error", f"cannot resume: {error}"
    saved = payload.get("extra", {}).get("resume")
    if not isinstance(saved, dict) or not {"meta", "optimizer", "state"} <= set(saved):
        return "error", f"{last_path}: cannot resume: the file holds no training state (not a last.pt?)"
    try:
        TrainState(**saved["state"])
    except TypeError:
        return "error", f"{last_path}: cannot resume: its training state is not one this editfollower reads"
    problems = resume_problems(saved["meta"], meta)
    if problems:
        return "error", (
            f"{last_path}: cannot resume: that run was made with {'; and '.join(problems)}. Resume with the same "
            "settings and events, or pick another --out"
        )
    return "resume", {"state_dict": payload["state_dict"], "optimizer": saved["optimizer"], "state": saved["state"]}


def clear_run(out: Path) -> None:
    """Remove a run's files (``model.pt``, ``last.pt``, ``log.csv``) before a fresh run over it (overwrite): a
    kill during its first epoch must not leave the old model beside the new configuration."""
    for name in RUN_FILES:
        (out / name).unlink(missing_ok=True)


def remove_stale_temporaries(out: Path) -> None:
    """Delete temporary files that a killed write of ours left behind (never anything else)."""
    for name in (*RUN_FILES, CONFIG_FILE):
        for tmp in out.glob(f".{name}.*.tmp*"):
            tmp.unlink(missing_ok=True)
