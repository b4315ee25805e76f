"""The verbs of ``editfollower <verb>``: thin calls into the library.

Each ``cmd_<verb>(args)`` takes the namespace that :func:`editfollower.cli.build_parser` parses and returns the
exit status; :func:`editfollower.cli.main` dispatches to it and turns an
:class:`~editfollower.core.errors.EditFollowerError` into one line on stderr and status 2. The library is imported
inside each verb, so that a verb loads only what it uses.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from editfollower.core.errors import EditFollowerError
from editfollower.core.files import check_output, check_outputs_apart, output_lock

#: ``extract``'s exit status when files were skipped (0: none; 2: an error stopped it)
EXIT_SKIPPED = 3


def _criteria(args: argparse.Namespace):
    from editfollower.data import Criteria

    try:
        return Criteria(
            min_duration=args.min_duration,
            min_gap=args.min_gap,
            require_valid=not args.allow_invalid,
            same_lane=not args.ignore_lanes,
        )
    except ValueError as error:
        raise EditFollowerError(str(error)) from None


def parse_options(pairs: Sequence[str], defaults: dict[str, Any], source: str) -> dict[str, Any]:
    """``KEY=VALUE`` strings -> loader options, each value converted to the type of its default.

    Tuples are comma-separated (``classes=Car,Truck``); booleans accept true/false/1/0/yes/no.
    """
    options: dict[str, Any] = {}
    for pair in pairs:
        if "=" not in pair:
            raise EditFollowerError(f"option {pair!r} is not KEY=VALUE")
        key, value = pair.split("=", 1)
        key = key.strip().replace("-", "_")
        if key not in defaults:
            known = ", ".join(f"{k}={v!r}" for k, v in defaults.items()) or "none"
            raise EditFollowerError(f"unknown option {key!r} for source {source!r}; its options (defaults): {known}")
        default = defaults[key]
        try:
            if isinstance(default, bool):
                lowered = value.strip().lower()
                if lowered not in ("true", "false", "1", "0", "yes", "no"):
                    raise ValueError(value)
                options[key] = lowered in ("true", "1", "yes")
            elif isinstance(default, tuple | list):
                options[key] = tuple(v.strip() for v in value.split(",") if v.strip())
            elif isinstance(default, int):
                options[key] = int(value)
            elif isinstance(default, float):
                options[key] = float(value)
            elif default is None:
                options[key] = float(value) if _is_number(value) else value
            else:
                options[key] = value
        except ValueError:
            raise EditFollowerError(f"option {key}: cannot read {value!r} as {type(default).__name__}") from None
    return options


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _resolve_path(source: str, path: str) -> Path | str:
    """``bundled`` (or a bundled dataset name) -> the installed package data; else the path (a URI as it is)."""
    from editfollower.bundled import BUNDLED, bundled
    from editfollower.data import is_uri

    if is_uri(path):
        return path
    if path == "bundled":
        candidates = [d for d in BUNDLED.values() if d.source == source and not d.store]
        if not candidates:
            raise EditFollowerError(f"no bundled raw dataset for source {source!r}; bundled: {', '.join(BUNDLED)}")
        return candidates[0].path
    if path.startswith("bundled:"):
        dataset = bundled(path.split(":", 1)[1])
        if dataset.store:
            raise EditFollowerError(
                f"{path} is an event store already (extracted from the {dataset.source} files): give it where an "
                "event store is asked (train, evaluate, info, benchmark...), not to extract"
            )
        return dataset.path
    return Path(path)


def cmd_datasets(args: argparse.Namespace) -> int:
    """List the bundled datasets and the sources that can be extracted."""
    from editfollower.bundled import BUNDLED
    from editfollower.data import SOURCES

    print("Bundled datasets (use PATH 'bundled' with `editfollower extract SOURCE bundled`):")
    for d in BUNDLED.values():
        files = [p for p in d.path.rglob("*.csv") if p.name != "index.csv"]
        size = sum(p.stat().st_size for p in d.path.rglob("*") if p.is_file()) / 1e6
        what = f"an event store (bundled:{d.name} where a store is asked)" if d.store else f"{len(files)} files"
        print(f"  {d.name:8s} source={d.source:8s} {what}, {size:.1f} MB, {d.license}")
        print(f"           {d.description}")
        print(f"           {d.path}")
    print("Sources with loaders: " + ", ".join(SOURCES))
    return 0


def cmd_extract(args: argparse.Namespace) -> int:
    """Extract car-following events from raw files into an event store (one file, or a parts directory)."""
    from editfollower.data import loader_options, store

    criteria = _criteria(args)
    options = parse_options(args.option, loader_options(args.source), args.source)
    if args.workers is not None and args.workers < 1:
        raise EditFollowerError(f"--workers must be at least 1, got {args.workers}")
    path = _resolve_path(args.source, args.path)
    output = Path(args.output)
    table = store.skipped_table_path(output, parts=args.parts)
    # an output inside a local input folder would be read as input by the next run: refused
    check_outputs_apart([output, table], [] if isinstance(path, str) else [path])
    store.check_output(output, parts=args.parts)  # before reading any input: fail in a second
    lock = output_lock(output) if args.parts else output_lock(output.parent, name=f".{output.name}.lock")
    with lock:
        return _extract(args, path, output, table, criteria, options)


def _extract(
    args: argparse.Namespace, path: Path | str, output: Path, table: Path, criteria: Any, options: dict[str, Any]
) -> int:
    """``extract`` once its output is checked and locked."""
    from editfollower.data import extract_events, extract_parts, store

    run = dict(workers=args.workers, engine=args.engine, progress=not args.quiet, strict=args.strict)
    start = time.perf_counter()
    if args.parts:
        command = {"command": " ".join(sys.argv)}
        result = extract_parts(args.source, path, output, criteria, metadata=command, **run, **options)
    else:
        store.remove_stale_temporaries(output.parent, [output.name, table.name])
        result = extract_events(args.source, path, criteria, **run, **options)
        metadata = {
            **store.extraction_metadata(args.source, path, criteria, options),
            "command": " ".join(sys.argv),
            "skipped": [s.row() for s in result.skipped],
        }
        store.write_events(output, result.events, metadata)
        store.write_skipped_table(table, [s.row() for s in result.skipped])
    seconds = time.perf_counter() - start
    resumed = f", {result.resumed} of {result.units} parts kept from an earlier run" if result.resumed else ""
    print(f"{result.n_events} events from {path} -> {output} ({seconds:.1f} s{resumed})")
    if result.skipped:
        print(f"{result.summary()}: listed in {table}")
    return EXIT_SKIPPED if result.problems else 0


def cmd_info(args: argparse.Namespace) -> int:
    """Print and plot a summary of an event store."""
    from editfollower.data.summary import format_summary, plot_summary, summarize

    store = Path(args.events.replace(":", "_"))  # bundled:NAME -> bundled_NAME_summary.png
    png = Path(args.png) if args.png else store.with_name(store.stem + "_summary.png")
    for output in [png, *([args.json] if args.json else [])]:
        check_output(output)
    check_outputs_apart([png, *([args.json] if args.json else [])], [store])
    events = _read_store(args.events)
    summary = summarize(events, seed=args.seed)
    print(format_summary(summary, title=f"{args.events}: {len(events)} events"))
    plot_summary(summary, png, title=f"{store.name}: {len(events)} car-following events")
    if args.json:
        tables = {
            "by_source": summary.by_source.reset_index().to_dict(orient="records"),
            "splits": summary.splits.reset_index().to_dict(orient="records"),
            "psi": summary.psi.reset_index().to_dict(orient="records"),
        }
        from editfollower.core.files import atomic_write

        atomic_write(args.json, lambda tmp: tmp.write_text(json.dumps(tables, indent=2, default=float)))
    print(f"\nfigure: {png}")
    return 0


def cmd_pipeline(args: argparse.Namespace) -> int:
    """The main job on the bundled real data: extract, label, summarize, train, evaluate, controllability, report."""
    from editfollower.pipeline import run_pipeline

    if args.budget_minutes is not None and args.budget_minutes <= 0:
        raise EditFollowerError(f"--budget-minutes must be positive, got {args.budget_minutes:g}")
    out = check_output(args.out, "dir")
    with output_lock(out):
        run_pipeline(
            out,
            seed=args.seed,
            seeds=args.seeds,
            progress=not args.quiet,
            budget_minutes=args.budget_minutes,
            workers=args.workers,
            train=not args.data_only,
        )
    return 0


def _factors(text: str, flag: str = "--factors") -> tuple[float, ...]:
    """``"0.5,1,1.5"`` -> (0.5, 1.0, 1.5): positive psi multipliers, given as ``flag`` (named in the error)."""
    try:
        factors = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise EditFollowerError(f"{flag} must be numbers separated by commas, got {text!r}") from None
    if len(factors) < 2 or any(not (f > 0 and math.isfinite(f)) for f in factors):
        raise EditFollowerError(f"{flag} needs at least two positive numbers (finite), got {text!r}")
    return factors


def cmd_controllability(args: argparse.Namespace) -> int:
    """Scale every test event's psi by each factor, generate, measure; numbers and figures into --out."""
    from editfollower.bundled.reference import resolve
    from editfollower.experiments.controllability import format_summary, run_controllability
    from editfollower.models.checkpoint import load_checkpoint

    factors = _factors(args.factors)
    checkpoints = [resolve(c) for c in args.checkpoint]  # a shipped model's name ("default") is its file
    for given, checkpoint in zip(args.checkpoint, checkpoints, strict=True):
        if not checkpoint.exists():
            raise EditFollowerError(f"{given}: no such checkpoint file or directory")
        if checkpoint.is_file():
            load_checkpoint(checkpoint)  # a bad checkpoint is refused before the events are read
    out = check_output(args.out, "dir")
    check_outputs_apart([out], [args.events])
    with output_lock(out):
        events = _read_store(args.events)
        result = run_controllability(checkpoints, events, out, factors=factors, split=args.split)
    print(format_summary(result))
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    """A checkpoint as the ACC behind a lead profile, at several psi; trajectories and plots into --out."""
    from editfollower.control.sim.simulate import check_fleet
    from editfollower.control.sim.simulate_output import format_summary, simulate_command
    from editfollower.models.checkpoint import load_checkpoint

    _set_threads(args.threads)
    check_fleet(len(_factors(args.psi, "--psi")) if args.psi else 3, args.platoon)  # before any work
    out = check_output(args.out, "dir")
    with output_lock(out):
        conditioned = load_checkpoint(args.checkpoint).config.conditioned  # a bad checkpoint fails here, clearly
        factors = _factors(args.psi, "--psi") if args.psi else ((0.5, 1.0, 1.5) if conditioned else None)
        paths = simulate_command(
            args.checkpoint,
            args.lead,
            factors,
            out,
            platoon=args.platoon,
            safety=not args.no_safety,
            read_events=_read_store,
            progress=not args.quiet,
        )
    print(format_summary(json.loads(Path(paths["summary"]).read_text())))
    print(f"\ntrajectories: {paths['trajectories']}")
    return 0


def cmd_sumo(args: argparse.Namespace) -> int:
    """The checkpoint's Follower drives vehicles in SUMO; compared with SUMO's IDM and ACC on the same scenario."""
    from editfollower.control.sim.sumo import format_summary, run_sumo

    _set_threads(args.threads)
    factors = _factors(args.psi) if args.psi else None
    out = check_output(args.out, "dir")
    with output_lock(out):
        result = run_sumo(
            args.checkpoint,
            args.scenario,
            psi_factors=factors,
            out=out,
            duration_s=args.duration,
            n_vehicles=args.vehicles,
            penetration=args.penetration,
            seed=args.seed,
            safety=not args.no_safety,
        )
    print(format_summary(result.summary))
    print(f"\nfloating-car data and summary: {args.out}")
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    """The interactive ACC tuning page on this machine ([web] extra)."""
    from editfollower.control.web import serve

    _set_threads(args.threads)
    if not _is_loopback(args.host):
        warning = f"--host {args.host} is not a loopback address: anyone who can reach this machine on port"
        print(f"warning: {warning} {args.port} can use the page, which has no authentication", file=sys.stderr)
    serve(args.checkpoint, port=args.port, host=args.host, events_store=args.events, read_events=_read_store)
    return 0


def _is_loopback(host: str) -> bool:
    """Whether ``host`` binds this machine only (``localhost``, 127.0.0.0/8, ``::1``)."""
    import ipaddress

    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to any interface


def cmd_export(args: argparse.Namespace) -> int:
    """The one-step policy of a checkpoint, with its state as inputs and outputs, as ONNX ([export] extra)."""
    from editfollower.control.export import check_export_outputs, export_checkpoint
    from editfollower.models.checkpoint import load_checkpoint

    check_export_outputs(args.output, [args.checkpoint])  # before loading or tracing: nothing stray on a refusal
    checkpoint = load_checkpoint(args.checkpoint)  # its settings checked before onnx loads (hundreds of MB)
    result = export_checkpoint(checkpoint, args.output, max_steps=args.max_steps)
    print(f"step graph:  {result.step_path}\nbegin graph: {result.begin_path}")
    print(f"state: {', '.join(result.state)}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """One self-contained HTML report (and Markdown) of a run directory."""
    from editfollower.experiments.report import build_report

    html = Path(args.output) if args.output else Path(args.run_dir) / "report.html"
    markdown = Path(args.markdown) if args.markdown else html.with_suffix(".md")
    for output in (html, markdown):
        check_output(output)
    check_outputs_apart([html, markdown])
    build_report(Path(args.run_dir), html, markdown)
    print(f"report: {html}\nmarkdown: {markdown}")
    return 0


def _read_store(path: str) -> list:
    """Events of an event store; ``bundled`` reads the bundled FHWA events (as ``extract fhwa bundled`` would),
    ``bundled:NAME`` a bundled dataset (its shipped store, or its raw files extracted)."""
    from editfollower.data.store import read_events

    if path == "bundled" or path.startswith("bundled:"):
        from editfollower.bundled import bundled
        from editfollower.data import load_events

        dataset = bundled("fhwa" if path == "bundled" else path.split(":", 1)[1])
        if dataset.store:
            return read_events(dataset.path / dataset.store)
        return load_events(dataset.source, dataset.path, progress=False)
    return read_events(path)


def _set_threads(threads: int | None) -> None:
    if threads is not None:
        import torch

        torch.set_num_threads(max(1, threads))


def _model_names(models: Sequence[str], metrics: Sequence[str]) -> None:
    from editfollower.experiments.benchmark import check_names

    check_names(models, metrics)


def _check_architecture(model: str, settings: dict[str, dict[str, Any]]) -> None:
    """Refuse a model setting that architecture ``model`` does not read, naming its flag."""
    from editfollower.config import ARCHITECTURE_OPTIONS, ModelConfig, flag_name

    for name, value in settings.get("model", {}).items():
        default = ModelConfig.__dataclass_fields__[name].default
        if value != default and model not in ARCHITECTURE_OPTIONS.get(name, (model,)):
            *rest, last = ARCHITECTURE_OPTIONS[name]
            names = f"{', '.join(rest)} and {last}" if rest else last
            raise EditFollowerError(f"{flag_name(name)} applies to --model {names} only")


def _chosen_preset(args: argparse.Namespace):
    """``--preset NAME``'s preset, False for ``--no-preset``, True (the cell's) otherwise."""
    from editfollower.presets import load_preset

    if args.no_preset:
        return False
    return load_preset(args.preset) if args.preset else True


def cmd_train(args: argparse.Namespace) -> int:
    """Train one model (a baseline with ``--courtesy none``, else an Edit_ model of that psi metric); a preset
    that warm-starts trains (or reuses) its baseline in ``OUT/baseline`` first."""
    from editfollower.cli_config import settings_from_args
    from editfollower.presets import baseline_settings, resolve

    courtesy = args.courtesy.lower()
    metric = None if courtesy == "none" else courtesy
    _model_names([args.model], [metric] if metric else [])
    settings = settings_from_args(args)
    _check_architecture(args.model, settings)
    if metric is None and settings.get("model", {}).get("knob_branch"):
        raise EditFollowerError("--knob-branch is the knob of an Edit_ model: give --courtesy a psi metric")
    out = _checked_run_dir(args.out, args.events)
    resolved = resolve(
        args.model, metric, settings, preset=_chosen_preset(args), baseline=str(out / "baseline" / "model.pt")
    )
    print(f"{resolved.run.model.display_name}: {resolved.describe()}")
    _set_threads(args.threads)
    with output_lock(out):
        events = _read_store(args.events)
        if resolved.warm_start and "warm_start" not in settings.get("train", {}):
            baseline = resolve(args.model, None, baseline_settings(settings), preset=False)
            name = baseline.run.model.display_name
            print(f"training its baseline {name} first (reused if done) -> {out / 'baseline'}")
            _train_and_say(baseline.run, events, out / "baseline", (True, args.overwrite), args.quiet)
        _train_and_say(resolved.run, events, out, (args.resume, args.overwrite), args.quiet)
    return 0


def _checked_run_dir(out: str, events: str) -> Path:
    """``train --out``: a folder whose run files (and its baseline's) can be written, outside the ``events``
    store, checked before any work."""
    from editfollower.training.run_dir import CONFIG_FILE, RUN_FILES

    names = (*RUN_FILES, CONFIG_FILE)
    checked = check_output(out, "dir", files=names)
    check_outputs_apart([checked], [events])
    check_output(checked / "baseline", "dir", files=names)  # a preset's warm start trains its baseline there
    return checked


def _train_and_say(run: Any, events: list, out: Path, resume: tuple[bool, bool], quiet: bool) -> None:
    """Train ``run`` into ``out`` (``resume``: resume, overwrite, as :func:`~editfollower.training.train.train`
    takes them) and print what was kept."""
    from editfollower.training.train import train

    result = train(run, events, out, resume=resume[0], overwrite=resume[1], progress=not quiet)
    knob = ""
    if run.model.conditioned and run.train.selection == "knob":
        knob = (
            "knob and comfort aims met on validation, "
            if result.best_shortfall == 0
            else f"knob or comfort aims missed on validation (shortfall {result.best_shortfall:.2f}), "
        )
    print(
        f"{run.model.display_name}: kept epoch {result.best_epoch} of {result.epochs_run}, {knob}validation loss "
        f"{result.best_val:.4g}, {result.seconds:.1f} s -> {result.checkpoint}"
    )


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Evaluate a checkpoint on a split of an event store; print the report, optionally write JSON."""
    from editfollower.experiments.evaluate import EVAL_SPLITS, evaluate_checkpoint, format_evaluation
    from editfollower.experiments.jsonfiles import write_json
    from editfollower.models.checkpoint import load_checkpoint

    if args.split not in EVAL_SPLITS:
        raise EditFollowerError(f"unknown split {args.split!r}; splits: {', '.join(EVAL_SPLITS)}")
    protocol = _window_protocol(args)
    if args.json:
        check_output(args.json)
        check_outputs_apart([args.json], [args.checkpoint, args.events])
    checkpoint = load_checkpoint(args.checkpoint)  # before reading the events: a bad checkpoint fails fast
    events = _read_store(args.events)
    result = evaluate_checkpoint(checkpoint, events, split=args.split, protocol=protocol)
    print(format_evaluation(result))
    if args.json:
        write_json(args.json, result)
        print(f"\njson: {args.json}")
    return 0


def _window_protocol(args: argparse.Namespace) -> Any:
    """The :class:`~editfollower.experiments.evaluate.WindowProtocol` of ``--windows`` and ``--window-stride-s``
    (one EditFollowerError naming the flag for a bad value)."""
    from editfollower.experiments.evaluate import WindowProtocol

    return WindowProtocol(args.windows, args.window_stride_s)


def cmd_benchmark(args: argparse.Namespace) -> int:
    """The paper's benchmark: train and evaluate every model over K split seeds, write the tables."""
    from editfollower.cli_config import settings_from_args
    from editfollower.config import METRICS, ModelConfig
    from editfollower.experiments.benchmark import MODEL_NAMES, rebuild_tables
    from editfollower.presets import load_preset, own_options

    out = check_output(args.out, "dir")
    if args.tables_only:
        with output_lock(out):
            files = rebuild_tables(out)
        print(f"tables rebuilt: {files['benchmark_md']}")
        return 0
    split = lambda values: [x for v in values for x in v.split(",") if x]  # noqa: E731
    models = split(args.models) if args.models else list(MODEL_NAMES)
    metrics = split(args.metrics) if args.metrics else list(METRICS)
    metrics = [] if metrics == ["none"] else metrics
    _model_names(models, metrics)
    if args.budget_minutes is not None and args.budget_minutes <= 0:
        raise EditFollowerError(f"--budget-minutes must be positive, got {args.budget_minutes:g}")
    settings = settings_from_args(args)
    shared = load_preset(args.preset).settings if args.preset else {}
    if settings.get("model", {}).get("knob_branch"):
        try:  # the options an Edit_LSTM_IDM run would take, checked before any run starts
            ModelConfig("lstm_idm", conditioned=True, metric="headway", **own_options("lstm_idm", settings["model"]))
        except ValueError as error:
            raise EditFollowerError(f"--knob-branch: {error}") from None
    if settings.get("train", {}).get("knob_only") and not args.warm_start_runs:
        raise EditFollowerError("--knob-only trains the psi weights of a warm start: give --warm-start too")
    _set_threads(args.threads)
    args.protocol = _window_protocol(args)
    shard = _shard(args.shard) if args.shard else None
    check_outputs_apart([out], [args.events])
    with _benchmark_lock(out, shard):
        _benchmark(args, out, models, metrics, settings, shared, shard)
    return 0


def _benchmark_lock(out: Path, shard: tuple[int, int] | None) -> contextlib.ExitStack:
    """An unsharded benchmark holds ``out`` alone; the shards of one share it (their runs' claims keep them
    apart), each shard once: a shared lock on ``out`` and its own shard's lock."""
    stack = contextlib.ExitStack()
    with stack:
        stack.enter_context(output_lock(out, shared=shard is not None))
        if shard is not None:
            stack.enter_context(output_lock(out, name=f".editfollower-shard-{shard[0]}-of-{shard[1]}.lock"))
        return stack.pop_all()


def _benchmark(
    args: argparse.Namespace,
    out: Path,
    models: list[str],
    metrics: list[str],
    settings: dict[str, Any],
    shared: dict[str, Any],
    shard: tuple[int, int] | None,
) -> None:
    """``benchmark`` once its output is checked and locked."""
    from editfollower.experiments.benchmark import run_benchmark

    events = _read_store(args.events)
    run_benchmark(
        events,
        out,
        seeds=args.seeds,
        models=models,
        metrics=metrics,
        budget_minutes=args.budget_minutes,
        settings=settings,
        shared=shared,
        progress=not args.quiet,
        shard=shard,
        warm_start=args.warm_start_runs,
        presets=args.presets,
        protocol=args.protocol,
    )


def _shard(text: str) -> tuple[int, int]:
    """``"I/N"`` -> (I, N) with 0 <= I < N."""
    try:
        index, count = (int(x) for x in text.split("/"))
    except ValueError:
        raise EditFollowerError(f"--shard must look like I/N (for example 0/2), got {text!r}") from None
    if not 0 <= index < count:
        raise EditFollowerError(f"--shard {text}: need 0 <= I < N")
    return index, count
