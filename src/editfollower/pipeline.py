"""The main job: the whole pipeline on the bundled real data (FHWA pairs), one command.

Stages, each writing into one run directory:

1. extract the car-following events (``events.parquet``);
2. label them with every discourtesy metric (``labels.csv``);
3. summarise the data set (``summary.txt``, ``summary.png``);
4. train and evaluate what the ``main`` preset (``configs/main.toml``) names: IDM and LSTM_IDM, as baselines and
   as ``Edit_`` models of the headway knob, on its split seeds, with its time budget shared out by the benchmark
   (``benchmark/``: checkpoints, evaluations, the paper's tables); the runs go to one worker process per core;
5. controllability of every ``Edit_`` model: the psi sweep, its numbers and figures (``controllability/``);
6. the report: one self-contained HTML file and its Markdown twin (``report.html``, ``report.md``).

``manifest.json`` records the command, versions, settings and the time of every stage. A second invocation
with the same ``--out`` reuses the finished training runs (the benchmark resumes) and redoes the rest.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from editfollower import __version__
from editfollower.bundled import bundled
from editfollower.core.errors import EditFollowerError
from editfollower.core.files import atomic_write, check_output
from editfollower.data import Criteria, load_events
from editfollower.data.split import assign_splits
from editfollower.data.store import read_events, write_events
from editfollower.data.summary import format_summary, plot_summary, summarize
from editfollower.experiments.benchmark import BenchmarkResult, combine_shards, plan_runs, run_benchmark
from editfollower.presets import Preset, Settings, load_preset

STAGES = 6
#: The preset that says what the main job trains (models, metrics, seeds, budget and the shared settings).
MAIN_PRESET = "main"


def main_job() -> Preset:
    """The main job's preset (``configs/main.toml``)."""
    return load_preset(MAIN_PRESET)


def default_workers() -> int:
    """Training processes: one per core, at most two (the benchmark of one seed has little more to share)."""
    return max(1, min(2, os.cpu_count() or 1))


def _train_shard(
    events_path: str,
    out: str,
    budget_minutes: float,
    seed: int,
    seeds: int,
    shard: tuple[int, int],
    settings: Settings | None = None,
) -> BenchmarkResult:
    """One worker process: its share of the benchmark runs, with one torch thread; ``settings`` over the main
    job's."""
    import torch

    torch.set_num_threads(1)
    events = read_events(events_path)
    tag = f"[worker {shard[0] + 1}/{shard[1]}]"
    job = main_job()
    return run_benchmark(
        events,
        out,
        seeds=seeds,
        models=list(job.job["models"]),
        metrics=list(job.job["metrics"]),
        budget_minutes=budget_minutes,
        progress=False,
        log=lambda line: print(f"      {tag} {line}", flush=True),
        shard=shard,
        first_seed=seed,
        settings=settings,
        shared=job.settings,  # no benchmark preset fits its architectures (per-event, ACC model)
    )


def _progress_until_done(jobs: list, runs_dir: Path, total: int, poll_s: float = 2.0) -> None:
    """A bar over the evaluated runs (their ``evaluation.json``) while worker processes train; re-raises the
    first worker error."""
    from concurrent.futures import wait

    from tqdm.auto import tqdm

    with tqdm(total=total, desc="benchmark runs", unit="run", leave=False) as bar:
        pending = set(jobs)
        while pending:
            _, pending = wait(pending, timeout=poll_s)
            bar.update(len(list(runs_dir.glob("seed*/*/evaluation.json"))) - bar.n)
    for job in jobs:
        job.result()


class _Manifest:
    """``manifest.json``: the command, versions, settings and stage times, rewritten after every stage."""

    def __init__(self, out: Path, settings: dict[str, Any]) -> None:
        import numpy
        import torch

        self.path = out / "manifest.json"
        self.data: dict[str, Any] = {
            "commands": [" ".join(["editfollower", *sys.argv[1:]]) if _called_from_cli() else "run_pipeline()"],
            "versions": {
                "editfollower": __version__,
                "torch": torch.__version__,
                "numpy": numpy.__version__,
                "python": platform.python_version(),
                "platform": platform.platform(),
            },
            "settings": settings,
            "started": _now(),
            "steps": [],
        }

    def step(self, name: str, seconds: float) -> None:
        self.data["steps"].append({"name": name, "seconds": round(seconds, 2)})
        self.data["finished"] = _now()
        text = json.dumps(self.data, indent=2)
        atomic_write(self.path, lambda tmp: tmp.write_text(text + "\n"), ".json")


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


def _called_from_cli() -> bool:
    return Path(sys.argv[0]).name == "editfollower" or (len(sys.argv) > 1 and sys.argv[1] == "pipeline")


def _data_stages(
    out: Path, seed: int, progress: bool, stages: int, stage_done: Callable[[str], None]
) -> tuple[list, dict[str, Path]]:
    """Stages 1-3: extract the bundled events, label them, summarise them (split seed ``seed``); the events and
    the files written."""
    dataset = bundled("fhwa")
    criteria = Criteria()
    print(f"[1/{stages}] extract {dataset.name}: {dataset.description}")
    events = load_events(dataset.source, dataset.path, criteria, progress=progress)
    files = {"events": out / "events.parquet"}
    write_events(
        files["events"],
        events,
        {
            "source": dataset.source,
            "criteria": vars(criteria),
            "editfollower_version": __version__,
            "bundled": dataset.name,
        },
    )
    print(f"      {len(events)} events -> {files['events']}")
    stage_done("extract")

    print(f"[2/{stages}] label: discourtesy psi per event and metric")
    summary = summarize(events, seed=seed)
    labels = summary.labels.copy()
    labels.insert(1, "split", assign_splits(events, seed))
    labels.insert(2, "leader_type", [e.leader_type for e in events])
    files["labels"] = out / "labels.csv"
    atomic_write(files["labels"], lambda tmp: labels.to_csv(tmp, index=False), ".csv")
    print(f"      -> {files['labels']}")
    stage_done("label")

    print(f"[3/{stages}] summary")
    text = format_summary(summary, title=f"Bundled {dataset.name} data: {len(events)} events (split seed {seed})")
    print(text)
    files["summary"] = out / "summary.txt"
    atomic_write(files["summary"], lambda tmp: tmp.write_text(text + "\n"), ".txt")
    files["figure"] = plot_summary(summary, out / "summary.png", title=f"Bundled {dataset.name} car-following events")
    stage_done("summary")
    return events, files


def run_pipeline(
    out: Path,
    seed: int = 0,
    seeds: int | None = None,
    progress: bool = True,
    budget_minutes: float | None = None,
    workers: int | None = None,
    train: bool = True,
    settings: Settings | None = None,
) -> dict[str, Path]:
    """Run every stage on the bundled FHWA data into ``out``; returns the files written by name.

    Args:
        out: run directory (created; an existing one is resumed: finished training runs are kept).
        seed: the first grouped split seed (also the weights' seed); the label and summary stages use it.
        seeds: split seeds ``seed`` ... ``seed + seeds - 1`` trained and evaluated (None: the main preset's).
        progress: progress bars.
        budget_minutes: training wall time [min] for all the runs together (None: the main preset's).
        workers: training processes (default: one per core, at most two).
        train: False stops after the summary (stages 1-3).
        settings: explicit settings of every run over the main preset's, nested by section (e.g.
            ``{"model": {"hidden": 8}}`` for a quick check).
    """
    start = time.perf_counter()
    job = main_job().job
    seeds = job["seeds"] if seeds is None else seeds
    budget_minutes = job["budget_minutes"] if budget_minutes is None else budget_minutes
    out = check_output(out, "dir", create=True)
    workers = workers or default_workers()
    if seeds < 1:
        raise EditFollowerError(f"--seeds must be at least 1, got {seeds}")
    manifest = _Manifest(out, {"seed": seed, "seeds": seeds, "budget_minutes": budget_minutes, "workers": workers})
    stages = STAGES if train else 3
    clock = time.perf_counter()

    def stage_done(name: str) -> None:
        nonlocal clock
        manifest.step(name, time.perf_counter() - clock)
        clock = time.perf_counter()

    events, files = _data_stages(out, seed, progress, stages, stage_done)
    if not train:
        print(f"\ndone in {time.perf_counter() - start:.1f} s; summary: {files['summary']}, figure: {files['figure']}")
        return files

    files.update(
        _train_and_evaluate(
            out,
            files["events"],
            (seed, seeds),
            budget_minutes,
            workers,
            stages,
            settings,
        )
    )
    stage_done("train and evaluate")

    from editfollower.experiments.controllability import format_summary as format_control
    from editfollower.experiments.controllability import run_controllability

    print(f"[5/{stages}] controllability: every Edit_ model, psi x 0.5 ... 1.5 on the test events")
    seed_dirs = [out / "benchmark" / "runs" / f"seed{s}" for s in range(seed, seed + seeds)]
    control = run_controllability(seed_dirs, events, out / "controllability")
    print(format_control(control))
    files["controllability"] = out / "controllability"
    stage_done("controllability")

    from editfollower.experiments.report import build_report

    print(f"[6/{stages}] report")
    stage_done("report")  # the report shows the stage times, so this one is recorded before it is built
    report = build_report(out, out / "report.html", out / "report.md")
    files["report"] = report.html_path
    print(f"\ndone in {(time.perf_counter() - start) / 60:.1f} min. Report: {files['report']}")
    return files


def _train_and_evaluate(
    out: Path,
    events_path: Path,
    seeds: tuple[int, int],
    budget_minutes: float,
    workers: int,
    stages: int,
    settings: Settings | None = None,
) -> dict[str, Path]:
    """Stage 4: the benchmark of split seeds ``seeds`` (first, count), its runs split over ``workers``
    processes, then its tables."""
    bench = out / "benchmark"
    job = main_job().job
    n_runs = len(plan_runs(job["models"], job["metrics"], seeds=seeds[1]))
    print(
        f"[4/{stages}] train and evaluate IDM, LSTM_IDM and their Edit_ models of the headway knob on {seeds[1]} split"
        f" seed{'s' if seeds[1] > 1 else ''} ({n_runs} runs), {budget_minutes:g} min budget, {workers} worker"
        f" process{'es' if workers > 1 else ''}"
    )
    extra = (settings,)
    if workers == 1:
        parts = [_train_shard(str(events_path), str(bench), budget_minutes, *seeds, (0, 1), *extra)]
    else:
        # spawn, not fork: torch's thread pools do not survive a fork
        with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
            jobs = [
                pool.submit(_train_shard, str(events_path), str(bench), budget_minutes, *seeds, (i, workers), *extra)
                for i in range(workers)
            ]
            _progress_until_done(jobs, bench / "runs", total=n_runs)
        parts = [job.result() for job in jobs]
    # each worker wrote the tables of what was done when it ended; these hold every run and all workers' counts
    result = combine_shards(bench, parts)
    print(f"      tables: {result.files['benchmark_md']}")
    return {"benchmark": bench}
