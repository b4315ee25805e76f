"""The paper's benchmark: train IDM, the three baselines and the ``Edit_`` models (``Edit_IDM`` and three
architectures, x four psi metrics) for each of K grouped split seeds, evaluate each on its test split, and
write the tables.

Run directory layout (everything needed to rebuild the tables stays in it)::

    OUT/runs/seed<k>/<run>/run.json          the run's resolved configuration: its preset, the explicit settings
                                              that overrode it, its RunConfig (written before training)
                           model.pt, last.pt, log.csv, config.toml     the training run (editfollower.training.train)
                           train_result.json  written when training finished
                           evaluation.json    the evaluation (editfollower.experiments.evaluate), with timings
    OUT/results.json, results.csv             one flat record per run and seed, with the settings and the time
                                              it took (editfollower.experiments.records)
    OUT/table_accuracy.{md,csv,tex}            the paper's table (editfollower.experiments.tables.accuracy_table)
    OUT/table_safety.{md,csv,tex}              safety, leak-free and controllability
    OUT/table_equal_requests.{md,csv,tex}      every Edit_ model against Edit_IDM and IDM at the same request
    OUT/table_training.{md,csv,tex}            epochs, kept epoch, and epochs and minutes to the aims (from log.csv)
    OUT/benchmark.md                           the tables, the settings and the time it took

Choices:
- Windows: each test event's first window is scored (the paper's protocol) unless ``protocol`` (``--windows all``)
  asks for every window (:class:`~editfollower.experiments.evaluate.WindowProtocol`); a directory keeps one.
- Seeds: run k uses ``split_seed = k`` and also ``seed = k`` for the weights, shuffling and psi requests, so the
  spread over seeds covers both the split and the initialisation (docs/design.md, "Small data").
- Budget: ``budget_minutes`` is the wall time of this invocation, shared before each run over the runs still
  to do (:mod:`~editfollower.experiments.plan`, "Budget"); the run's share is its TrainConfig ``budget_minutes``.
- Resumable: a run whose ``model.pt`` and ``evaluation.json`` exist is skipped; a run with ``train_result.json``
  is only evaluated; a run killed mid-training resumes from ``last.pt`` with the configuration saved in its
  ``run.json`` (so changing settings between invocations changes only runs not yet started). A directory that
  holds results of other data is refused. A run being trained is claimed (its ``claim.json``,
  :mod:`~editfollower.experiments.claims`), so that a second invocation into the same ``out`` waits for it
  instead of training it at the same time; the claim of a process that is gone is taken over.
- Warm start (``warm_start=True``): each ``Edit_`` run starts from the kept checkpoint of its same-seed baseline
  (:func:`~editfollower.training.warm_start.warm_start`), which the plan trains first; the path goes into the run's
  configuration. Under shards, an ``Edit_`` run whose baseline another shard trains waits for it (the plan's order
  makes every wait one on an earlier run, so shards never wait on each other in a circle).
- Presets (:mod:`editfollower.presets`, ``configs/benchmark/*.toml``): each leak-free ``Edit_`` run built as its
  cell's preset was measured on trains with it (a warm start included), under the invocation's explicit
  settings, which win (``benchmark.md`` lists each run's resolved configuration and what overrode a preset);
  ``presets=False`` trains every run with the shared settings. A baseline takes no jerk term from the shared
  settings (the comfort terms are the ``Edit_`` runs').
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from editfollower import __version__
from editfollower.config import RunConfig, TrainConfig, load_run_config
from editfollower.core.discourtesy import METRICS
from editfollower.core.errors import DataError, EditFollowerError
from editfollower.core.files import remove_empty_folders
from editfollower.core.types import Event
from editfollower.experiments.claims import CLAIM_FILE, claim_run, release_run
from editfollower.experiments.evaluate import WindowProtocol, check_protocol, evaluate_checkpoint, flatten_evaluation
from editfollower.experiments.jsonfiles import read_json, write_json
from editfollower.experiments.plan import (
    BUDGET_FRACTION,
    EPOCH_SECONDS,
    MODEL_NAMES,
    RunSpec,
    budget_share,
    check_names,
    epoch_costs,
    plan_runs,
    shard_runs,
    water_level,
)
from editfollower.experiments.records import RESULTS_JSON, Results, read_results, write_results
from editfollower.models.checkpoint import dataset_fingerprint
from editfollower.presets import Resolved, Settings, baseline_settings, differences, merge, resolve
from editfollower.training.run_dir import aims_reached, read_log
from editfollower.training.train import train

#: The plan's names (:mod:`editfollower.experiments.plan`), importable from here as before.
__all__ = [
    "BUDGET_FRACTION",
    "EPOCH_SECONDS",
    "MODEL_NAMES",
    "BenchmarkResult",
    "RunSpec",
    "Setup",
    "check_names",
    "collect_records",
    "combine_shards",
    "epoch_costs",
    "plan_runs",
    "rebuild_tables",
    "resolve_spec",
    "run_benchmark",
    "shard_runs",
    "water_level",
]
#: How the line of ``benchmark.md`` on the invocation's time begins (:func:`rebuild_tables` replaces it).
INVOCATION_LINE = "This invocation:"


@dataclass(frozen=True)
class Setup:
    """What a benchmark invocation was asked to do (the lines under the title of its tables say it).

    Attributes:
        runs: runs in the plan (every shard's). seeds: K. events: events given. fingerprint: their
        :func:`~editfollower.models.checkpoint.dataset_fingerprint`. models, metrics: as asked. budget_minutes: wall
        time [min] (None: no limit). shared_config: the settings every run shares (a job's under the explicit
        ones, nested by section: model, train and windows).
        warm_start: Edit_ runs start from their same-seed baseline. configs: every run's resolved configuration,
        one line per (architecture, metric): ``"Edit_LSTM (headway): preset ..., train.lr=0.003, ..."``.
        kept_differ: some runs kept from an earlier invocation were configured otherwise (their lines say how).
    """

    runs: int
    seeds: int
    events: int
    fingerprint: str
    models: tuple[str, ...]
    metrics: tuple[str, ...]
    budget_minutes: float | None
    shared_config: dict[str, Any]
    warm_start: bool = False
    configs: tuple[str, ...] = ()
    kept_differ: bool = False


@dataclass(frozen=True)
class BenchmarkResult:
    """What a benchmark invocation did: every record, the files written, and the runs trained or skipped.

    ``seconds`` is its wall time [s]; ``setup`` what it was asked to do.
    """

    records: list[dict[str, Any]]
    files: dict[str, Path]
    trained: int
    skipped: int
    seconds: float
    evaluated: int
    setup: Setup

    def results(self) -> Results:
        """The records with the title and lines that ``benchmark.md`` and the report show above the tables."""
        s = self.setup
        train_minutes = training_minutes(self.records)
        budget = s.budget_minutes if s.budget_minutes is not None else "none"
        about = (
            f"editfollower {__version__}; data fingerprint {s.fingerprint}; models {', '.join(s.models)}; "
            f"metrics {', '.join(s.metrics)}; budget {budget} min.",
            f"{INVOCATION_LINE} {self.seconds / 60:.1f} min wall time, {self.trained} runs trained, "
            f"{self.evaluated} evaluated, {self.skipped} skipped; "
            f"training time summed over all runs: {train_minutes:.1f} min.",
            f"Shared training config: {json.dumps(s.shared_config)}",
            *(
                ["Runs kept from an earlier invocation were trained with other settings than these: see their lines"]
                if s.kept_differ
                else []
            ),
            f"Edit_ runs start from: {'their same-seed baseline (warm start)' if s.warm_start else 'a fresh init'}",
            "Each run's resolved configuration (fields that differ from the defaults; seed and split_seed are the"
            " run's split seed, budget_minutes its share):",
            *(f"- {line}" for line in s.configs),
        )
        title = f"Benchmark: {s.runs} runs, {s.seeds} grouped split seeds, {s.events} events"
        return Results(tuple(self.records), title, about)


def training_minutes(records: Sequence[dict[str, Any]]) -> float:
    """The training time [min] summed over the runs of ``records`` (a run without one counts 0)."""
    return sum(r["train_seconds"] or 0.0 for r in records) / 60


def _read_json(path: Path) -> dict[str, Any]:
    """A run's JSON file; an unusable one is refused with the way out (redo the run)."""
    try:
        return read_json(path)
    except DataError as error:
        raise EditFollowerError(f"{error}; delete it to redo this run") from None


PER_RUN_KEYS = tuple(f.name for f in dataclasses.fields(TrainConfig) if f.metadata.get("per_run"))
#: Seconds between looks for a baseline that another shard is training (``warm_start=True``), or for a run that
#: another process has claimed.
WAIT_POLL_S = 5.0


def _wait_for_claim(run_dir: Path, say: Callable[[str], None]) -> str:
    """Claim ``run_dir``, waiting while another process holds it (saying once who); the claim's token."""
    token, holder = claim_run(run_dir)
    if holder is not None:
        say(
            f"claimed by process {holder['pid']} on {holder['host']}; waiting for it (delete "
            f"{run_dir / CLAIM_FILE} if that process is gone)"
        )
    while token is None:
        time.sleep(WAIT_POLL_S)
        token, _ = claim_run(run_dir)
    return token


def _differences(saved: dict[str, Any], current: dict[str, Any], conditioned: bool) -> str:
    """``key=saved`` for the shared training settings in which a finished run differs from this invocation's
    (for a baseline, only those its training reads)."""
    ignored = PER_RUN_KEYS if conditioned else PER_RUN_KEYS + TrainConfig.EDIT_ONLY
    keys = [k for k in current if k not in ignored and k in saved and saved[k] != current[k]]
    return ", ".join(f"{k}={saved[k]}" for k in keys)


def _record(evaluation: dict[str, Any], run_id: str, log: list[dict[str, float]]) -> dict[str, Any]:
    """One run's flat record: its evaluation, its training figures, and from its per-epoch ``log`` the first
    epoch whose validation sweep met the aims and the training time through it [s] (None where none did)."""
    record = {"run_id": run_id, "seed": evaluation["split_seed"], **flatten_evaluation(evaluation)}
    training = evaluation.get("training", {})
    keys = ("epochs_run", "best_epoch", "seconds", "budget_minutes", "stop_reason")
    record.update({f"train_{k}": training.get(k) for k in keys})
    reached = aims_reached(log) if record.get("conditioned") else None
    record["train_aims_epoch"] = reached[0] if reached else None
    record["train_aims_seconds"] = reached[1] if reached else None
    record["eval_seconds"] = evaluation.get("eval_seconds")
    return record


def collect_records(out: str | Path) -> list[dict[str, Any]]:
    """The flat record of every evaluated run under ``out/runs`` (sorted by run id)."""
    runs = Path(out) / "runs"
    records = []
    for path in sorted(runs.glob("seed*/*/evaluation.json")):
        run_id = f"{path.parent.parent.name}/{path.parent.name}"
        records.append(_record(_read_json(path), run_id, read_log(path.parent / "log.csv")))
    return records


def rebuild_tables(out: str | Path) -> dict[str, Path]:
    """Rebuild every table of a benchmark directory from its runs' evaluation files.

    The title and the settings lines are kept from the directory's last ``results.json`` (the invocation's time
    line becomes one that says the tables were rebuilt); without a readable one the tables get a plain title."""
    records = collect_records(out)
    rebuilt = (
        f"Tables rebuilt from the {len(records)} evaluated runs in {out}; "
        f"training time summed over them: {training_minutes(records):.1f} min."
    )
    try:
        previous = read_results(Path(out) / RESULTS_JSON)
    except EditFollowerError:  # none yet, or unreadable: rebuilding is what replaces it
        previous = None
    if previous is None or not previous.title:
        return write_results(out, Results(tuple(records), f"Benchmark ({len(records)} runs)", (rebuilt,)))
    about = tuple(rebuilt if line.startswith(INVOCATION_LINE) else line for line in previous.about)
    return write_results(out, Results(tuple(records), previous.title, about))


def combine_shards(out: str | Path, parts: Sequence[BenchmarkResult]) -> BenchmarkResult:
    """The results of the shards of one benchmark, run side by side into ``out``, as one, with its tables.

    Each shard wrote the tables of what was done when it ended, and its header counts only its own runs; this
    writes them once more with every record and the counts summed (wall time: the longest shard). One part is
    returned as it is.
    """
    if len(parts) == 1:
        return parts[0]
    if not parts or any(p.setup != parts[0].setup for p in parts):
        raise EditFollowerError("combine_shards needs the results of the shards of one benchmark")
    records = {r["run_id"]: r for part in parts for r in part.records}
    result = BenchmarkResult(
        records=[records[k] for k in sorted(records)],
        files={},
        trained=sum(p.trained for p in parts),
        skipped=sum(p.skipped for p in parts),
        seconds=max(p.seconds for p in parts),
        evaluated=sum(p.evaluated for p in parts),
        setup=parts[0].setup,
    )
    return dataclasses.replace(result, files=write_results(out, result.results()))


def _finished(run_dir: Path) -> bool:
    """True for a run trained and evaluated before (its model and evaluation are on disk)."""
    return (run_dir / "model.pt").is_file() and (run_dir / "evaluation.json").is_file()


def _check_finished(
    run_dir: Path, spec: RunSpec, fingerprint: str, resolved: Resolved, protocol: WindowProtocol | None
) -> str:
    """The log line of a run finished before (``resolved``: what this invocation would train it with); refuses
    one evaluated on other data or on other windows than ``protocol``."""
    base_config, model = resolved.run.train, resolved.run.model
    warm_start = base_config.warm_start is not None
    evaluation = _read_json(run_dir / "evaluation.json")
    if evaluation.get("data", {}).get("events_fingerprint") != fingerprint:
        raise EditFollowerError(
            f"{run_dir}: evaluated on other data than these events; use another --out for this data"
        )
    check_protocol(evaluation, protocol, run_dir)  # one table, one protocol
    saved = evaluation.get("train_config", {})
    differs = [_differences(saved, base_config.to_dict(), spec.conditioned)]
    if spec.conditioned and (saved.get("warm_start") is not None) != warm_start:
        differs.append(f"warm_start={saved.get('warm_start') is not None}")
    try:  # the architecture it was built with, as its checkpoint loads it (older fields filled in)
        saved_model = load_run_config(evaluation).model.to_dict()
    except EditFollowerError:
        saved_model = {}
    differs += [f"{k}={saved_model[k]}" for k, v in model.to_dict().items() if saved_model.get(k, v) != v]
    text = ", ".join(filter(None, differs))
    return "done before, skipped" + (f" (trained with {text})" if text else "")


def resolve_spec(
    spec: RunSpec, out: Path, settings: Settings, shared: Settings, presets: bool, warm_start: bool
) -> Resolved:
    """The resolved configuration of ``spec``'s run (:func:`editfollower.presets.resolve`: defaults <- the job's
    ``shared`` settings <- the cell's preset <- the invocation's explicit ``settings``), its seeds its split
    seed's; with ``warm_start`` (or a warm-starting preset) an Edit_ run starts from its same-seed baseline's
    ``model.pt`` under ``out``. A baseline takes no jerk term from the shared settings."""
    if not spec.conditioned:
        settings, shared = baseline_settings(settings), baseline_settings(shared)
    baseline = str(out / "runs" / RunSpec(spec.name, None, spec.seed).run_id / "model.pt")
    resolved = resolve(spec.name, spec.metric, settings, preset=presets, shared=shared, baseline=baseline)
    train_config = dataclasses.replace(resolved.run.train, seed=spec.seed, split_seed=spec.seed)
    if warm_start and spec.conditioned and train_config.warm_start is None:
        train_config = dataclasses.replace(train_config, warm_start=baseline)
    return dataclasses.replace(resolved, run=dataclasses.replace(resolved.run, train=train_config))


def _shared_fields(run: RunConfig, conditioned: bool = True) -> list[str]:
    """The fields of ``run`` that differ from the defaults, less a run's own (its seeds and its budget share) and,
    for a baseline (not ``conditioned``), those only Edit_ training reads."""
    ignored = PER_RUN_KEYS if conditioned else PER_RUN_KEYS + TrainConfig.EDIT_ONLY
    own = ("train.seed=", "train.split_seed=", "train.budget_minutes=", *(f"train.{k}=" for k in ignored))
    return [d for d in differences(run) if not d.startswith(own)]


def _config_lines(
    runs: Sequence[RunSpec], metrics: Sequence[str], resolve_one: Callable[[RunSpec], Resolved], out: Path
) -> tuple[tuple[str, ...], bool]:
    """``"Edit_LSTM (headway): preset ...; model.request=relative, ..."`` for every (architecture, metric) of the
    plan: its preset and the fields of its resolved configuration that differ from the defaults; and whether any
    run kept from an earlier invocation (its ``run.json``) was configured otherwise, which its line then says
    (with that run's own fields), so that no line claims settings a kept run was not trained with."""
    models = [r.name for r in runs if r.seed == runs[0].seed and r.metric is None]
    lines, kept_differ = [], False
    for first in [RunSpec(name, metric, 0) for metric in (None, *metrics) for name in models]:
        resolved = resolve_one(first)
        fields = _shared_fields(resolved.run)
        line = f"{first.label}: {resolved.describe()}; {', '.join(fields) or 'defaults'}"
        kept: dict[tuple[str, ...], list[str]] = {}
        for spec in [r for r in runs if (r.name, r.metric) == (first.name, first.metric)]:
            path = out / "runs" / spec.run_id / "run.json"
            if not path.is_file():
                continue
            saved = _shared_fields(load_run_config(_read_json(path), path), first.conditioned)
            if saved != _shared_fields(resolved.run, first.conditioned):
                kept.setdefault(tuple(saved), []).append(str(spec.seed))
        for saved, seeds in kept.items():
            line += f"; kept run(s) of seed {', '.join(seeds)} trained with {', '.join(saved) or 'defaults'} instead"
        kept_differ |= bool(kept)
        lines.append(line)
    return tuple(lines), kept_differ


def _run_settings(
    spec: RunSpec, run_dir: Path, resolved: Resolved, share: Callable[[RunSpec], float | None]
) -> RunConfig:
    """The configuration of a run: the one saved in its ``run.json`` by an earlier invocation (so that it resumes
    as it started), else ``resolved``'s with the time budget ``share(spec)`` [min], saved there."""
    spec_path = run_dir / "run.json"
    if spec_path.is_file():
        return load_run_config(_read_json(spec_path), spec_path)
    run = dataclasses.replace(resolved.run, train=dataclasses.replace(resolved.run.train, budget_minutes=share(spec)))
    preset = resolved.preset.name if resolved.preset is not None else None
    write_json(spec_path, {"preset": preset, "overridden": list(resolved.overridden), "run_config": run.to_dict()})
    return run


def _training(
    run_dir: Path, run: RunConfig, events: Sequence[Event], progress: bool, say: Callable[[str], None]
) -> tuple[dict[str, Any], bool]:
    """The training figures of a run (``train_result.json``), training it first where they are not on disk;
    True when it trained now."""
    result_path = run_dir / "train_result.json"
    if result_path.is_file():
        return _read_json(result_path), False
    # resume=True, overwrite=True: a run with a last.pt resumes; one without (killed between writing model.pt
    # and last.pt in its first epoch) starts afresh over its model.pt: without train_result.json it never finished
    started = (run_dir / "last.pt").is_file()
    config = run.train
    budget = "" if config.budget_minutes is None else f", budget {config.budget_minutes:.2f} min"
    say(f"{'resuming' if started else 'training'}{budget}")
    result = train(run, events, run_dir, resume=True, overwrite=True, progress=progress)
    training = {k: getattr(result, k) for k in ("epochs_run", "best_epoch", "best_val", "seconds")}
    training.update(budget_minutes=config.budget_minutes, stop_reason=getattr(result, "stop_reason", ""))
    write_json(result_path, training)
    return training, True


def _wait_for_baseline(config: TrainConfig, say: Callable[[str], None]) -> None:
    """Return once the warm-start baseline of ``config`` finished training (its ``train_result.json`` exists),
    saying once that it waits: under shards another process may still be training it."""
    if config.warm_start is None:
        return
    done = Path(config.warm_start).parent / "train_result.json"
    if not done.is_file():
        say(f"waiting for its baseline {done.parent} (trained by another shard)")
    while not done.is_file():
        time.sleep(WAIT_POLL_S)


def _evaluate(
    run_dir: Path, events: Sequence[Event], training: dict[str, Any], protocol: WindowProtocol | None
) -> dict[str, Any]:
    """Evaluate the run's ``model.pt`` on the ``protocol`` windows of its test split and write ``evaluation.json``
    (with the training figures and the evaluation's time [s])."""
    start = time.perf_counter()
    evaluation = evaluate_checkpoint(run_dir / "model.pt", events, split="test", protocol=protocol)
    evaluation["training"] = training
    evaluation["eval_seconds"] = time.perf_counter() - start
    write_json(run_dir / "evaluation.json", evaluation)
    return evaluation


def _summary_line(training: dict[str, Any], evaluation: dict[str, Any]) -> str:
    """One line of a run's training and test figures, for the progress log."""
    figures = evaluation["recorded"]
    text = (
        f"{training['epochs_run']} epochs in {training['seconds']:.1f} s (best {training['best_epoch']});"
        f" test spacing MSE {figures['spacing_mse']:.3g}, speed MSE {figures['speed_mse']:.3g}"
    )
    if evaluation["controllability"] is not None:
        control = evaluation["controllability"]
        factor_1 = evaluation.get("psi_anchor")  # a history-anchored model's own leak-free request
        if factor_1 is not None:
            text += f", leak-free factor-1 spacing MSE {factor_1['spacing_mse']:.3g}"
        text += (
            f", median-psi spacing MSE {evaluation['psi_median']['spacing_mse']:.3g}, sweep Spearman "
            f"{control['sweep_spearman']:.2f}, wrong way {control['wrong_way_fraction']:.0%}, ratio "
            f"{control['behaved_ratio']:.2f}"
        )
    return text


def run_benchmark(
    events: Sequence[Event],
    out: str | Path,
    *,
    seeds: int = 5,
    models: Sequence[str] = MODEL_NAMES,
    metrics: Sequence[str] = METRICS,
    budget_minutes: float | None = None,
    settings: Settings | None = None,
    shared: Settings | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
    shard: tuple[int, int] | None = None,
    first_seed: int = 0,
    warm_start: bool = False,
    presets: bool = True,
    protocol: WindowProtocol | None = None,
) -> BenchmarkResult:
    """Train and evaluate every run of :func:`plan_runs` into ``out`` and write the tables.

    Args:
        events: every event (the grouped split of each seed picks train/val/test).
        out: benchmark directory (see the module docstring); an existing one is resumed.
        seeds: K; split seeds ``first_seed`` ... ``first_seed + K - 1`` (0 ... K-1 by default).
        models: architectures (``idm``, ``lstm``, ``lstm_idm``, ``transformer``); each trains as a baseline and
            as an Edit_ model for every metric (``idm`` as Edit_IDM, the reference at equal requests).
        metrics: psi metrics of the Edit_ models.
        budget_minutes: wall time of this invocation [min], shared out over the runs (None: no limit).
        settings: explicit settings of every run, nested by section (``{"train": {"epochs": 2}, "model":
            {"hidden": 8}}``; model fields go to the architectures that read them), over the presets.
        shared: a job's settings (a preset's sections), under the presets.
        progress: training progress bars.
        log: where the per-run progress lines go.
        shard: (I, N): train and evaluate only the I-th of N shares of the plan (:func:`shard_runs`, balanced by
            expected training time), so that N processes (one per core) can share one ``out``; each writes the
            tables of what is done when it ends, and :func:`combine_shards` (or ``--tables-only``) writes them
            once all have.
        first_seed: the first split seed.
        warm_start: each Edit_ run starts from its same-seed baseline (see the module docstring); a run started
            by an earlier invocation keeps the start its ``run.json`` says.
        presets: the cells' presets (``configs/benchmark``) apply; False: every run trains with the settings.
        protocol: which windows of each test event are scored (None: the first); a run scored otherwise is refused.

    Returns:
        The records of every run of the plan done so far (by any shard), the files written, and the counts.
    """
    start = time.perf_counter()
    out = Path(out)
    settings, shared = dict(settings or {}), dict(shared or {})
    runs = plan_runs(models, metrics, seeds, first_seed)
    mine = runs if shard is None else shard_runs(runs, shard[1])[shard[0]]
    fingerprint = dataset_fingerprint(events)
    resolve_one = lambda spec: resolve_spec(spec, out, settings, shared, presets, warm_start)  # noqa: E731
    epochs = resolve_one(RunSpec(runs[0].name, None, 0)).run.train.epochs
    lines, kept_differ = _config_lines(runs, metrics, resolve_one, out)
    asked = (tuple(models), tuple(metrics), budget_minutes, merge(shared, settings), warm_start, lines, kept_differ)
    setup = Setup(len(runs), seeds, len(events), fingerprint, *asked)
    trained = skipped = evaluated = 0
    pending = [spec for spec in mine if not _finished(out / "runs" / spec.run_id)]

    def share(spec: RunSpec) -> float | None:
        if budget_minutes is None:
            return None
        left = 60 * budget_minutes - (time.perf_counter() - start)  # [s]
        return budget_share(out, spec, pending, epochs, left)

    budget_text = "no time budget" if budget_minutes is None else f"budget {budget_minutes:g} min"
    log(
        f"benchmark: {len(runs)} runs ({len(pending)} to do), {len(events)} events, {seeds} seeds, {budget_text}"
        f" -> {out}"
    )
    for i, spec in [(i, spec) for i, spec in enumerate(runs, 1) if spec in mine]:
        tag = f"[{i:{len(str(len(runs)))}d}/{len(runs)}] seed {spec.seed} {spec.label}"
        done = _run_one(spec, out, events, fingerprint, resolve_one(spec), share, pending, progress, tag, log, protocol)
        trained, evaluated, skipped = trained + done[0], evaluated + done[1], skipped + done[2]
        if done[3]:
            log(f"{tag}: {done[3]} [{(time.perf_counter() - start) / 60:.1f} min]")

    return _finish(out, runs, setup, (trained, skipped, evaluated), time.perf_counter() - start, log)


def _finish(
    out: Path,
    runs: Sequence[RunSpec],
    setup: Setup,
    counts: tuple[int, int, int],
    seconds: float,
    log: Callable[[str], None],
) -> BenchmarkResult:
    """The records of the plan's runs done so far and the tables; ``counts``: (trained, skipped, evaluated),
    ``seconds``: the invocation's wall time [s]."""
    trained, skipped, evaluated = counts
    wanted = {spec.run_id for spec in runs}
    records = [r for r in collect_records(out) if r["run_id"] in wanted]
    if len(records) < len(runs):
        log(f"tables hold {len(records)} of {len(runs)} runs (the others are not done yet)")
    result = BenchmarkResult(records, {}, trained, skipped, seconds, evaluated, setup)
    result = dataclasses.replace(result, files=write_results(out, result.results()))
    log(
        f"benchmark done in {seconds / 60:.1f} min ({seconds:.0f} s): {trained} trained, {evaluated} evaluated, "
        f"{skipped} skipped"
    )
    log(f"tables: {result.files['benchmark_md']}")
    budget_minutes = setup.budget_minutes
    if budget_minutes is not None and seconds > 60 * budget_minutes * 1.05:
        log(f"note: over the {budget_minutes:g} min budget (training checks its budget after each epoch)")
    return result


def _run_one(
    spec: RunSpec,
    out: Path,
    events: Sequence[Event],
    fingerprint: str,
    resolved: Resolved,
    share: Callable[[RunSpec], float | None],
    pending: list[RunSpec],
    progress: bool,
    prefix: str,
    log: Callable[[str], None],
    protocol: WindowProtocol | None,
) -> tuple[int, int, int, str]:
    """Train (unless done) and evaluate (on the ``protocol`` windows) one run of the plan, holding its claim;
    (trained, evaluated, skipped, its summary line or "")."""
    run_dir = out / "runs" / spec.run_id
    say = lambda line: log(f"{prefix}: {line}")  # noqa: E731
    token = None if _finished(run_dir) else _wait_for_claim(run_dir, say)
    try:
        if _finished(run_dir):  # before, or by the process that held the claim
            if spec in pending:
                pending.remove(spec)
            say(_check_finished(run_dir, spec, fingerprint, resolved, protocol))
            return 0, 0, 1, ""
        if resolved.overridden and not (run_dir / "run.json").is_file():
            say(f"explicit settings over its preset {resolved.preset.name}: {', '.join(resolved.overridden)}")
        new_run = not (run_dir / "run.json").is_file()
        run = _run_settings(spec, run_dir, resolved, share)
        if spec in pending:
            pending.remove(spec)
        if not (run_dir / "train_result.json").is_file():
            _wait_for_baseline(run.train, say)
        try:
            training, fresh = _training(run_dir, run, events, progress, say)
        except EditFollowerError:
            if new_run and {p.name for p in run_dir.iterdir()} <= {"run.json", CLAIM_FILE}:
                (run_dir / "run.json").unlink()  # refused before its first epoch: no trace of a run that never was
            raise
        evaluation = _evaluate(run_dir, events, training, protocol)
    finally:
        if token is not None:
            release_run(run_dir, token)
        remove_empty_folders(run_dir, out)
    return int(fresh), 1, 0, _summary_line(training, evaluation)
