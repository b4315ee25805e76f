"""``editfollower <verb>``: the argument parser and :func:`main`; the verbs are in :mod:`editfollower.cli_commands`.

Errors the package raises on purpose (bad input, unknown names) print as one line, ``error: <file>: <problem>``,
and exit with status 2; anything else is a bug and keeps its traceback. ``extract`` exits with status 3 when it
skipped files that could not be used (they are listed in the skipped-file table), 0 when none was.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any, NoReturn

from editfollower import __version__
from editfollower.cli_commands import (
    EXIT_SKIPPED,
    cmd_benchmark,
    cmd_controllability,
    cmd_datasets,
    cmd_evaluate,
    cmd_export,
    cmd_extract,
    cmd_info,
    cmd_pipeline,
    cmd_report,
    cmd_serve,
    cmd_simulate,
    cmd_sumo,
    cmd_train,
)
from editfollower.cli_config import add_config_flags, number
from editfollower.config import MAX_BUDGET_MINUTES, MAX_HORIZON_S, MAX_HZ, MAX_SEED
from editfollower.core.errors import EditFollowerError
from editfollower.presets import load_preset

#: The readers of the flags outside the run configuration (seeds share the run configuration's range).
SEED = number(int, 0, MAX_SEED)
COUNT = number(int, 1)  # vehicles, platoon sizes: at least one
SEEDS = number(int, 1, 1000)  # split seeds trained
WORKERS = number(int, 1, 1024)
MINUTES = number(float, above=0.0, high=MAX_BUDGET_MINUTES)
STRIDE = number(float, above=0.0)  # [s] between two evaluation windows

CHECKPOINT_HELP = "a trained checkpoint (model.pt), or a shipped model's name: default (the headway ACC knob)"


def _add_criteria(parser: argparse.ArgumentParser) -> None:
    """``extract``'s event criteria (:class:`~editfollower.data.Criteria`) as flags."""
    group = parser.add_argument_group("extraction criteria (docs/design.md defaults)")
    group.add_argument("--min-duration", type=float, default=15.0, metavar="S", help="shortest event [s] (15)")
    group.add_argument("--min-gap", type=float, default=0.0, metavar="M", help="gap must stay above this [m] (0)")
    group.add_argument("--allow-invalid", action="store_true", help="do not break events at invalid samples")
    group.add_argument("--ignore-lanes", action="store_true", help="keep events in which the follower changes lane")


def _add_run_flags(p: argparse.ArgumentParser, single: bool) -> None:
    """The run configuration's flags (generated from its fields; ``single``: ``train``'s, with seeds, budget,
    warm start and resume), and the process flags."""
    add_config_flags(p, per_run=single)
    if single:
        p.add_argument("--resume", action="store_true", help="continue the run in --out from its last.pt")
        p.add_argument(
            "--overwrite",
            action="store_true",
            help="train afresh over the run in --out (its model.pt, last.pt and log.csv are removed first); with"
            " --resume only where it has no last.pt",
        )
    p.add_argument("--threads", type=WORKERS, help="torch CPU threads [torch's default]")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")


def _add_closed_loop_threads(p: argparse.ArgumentParser) -> None:
    """``--threads`` of the verbs that drive the controller step by step (simulate, sumo, serve): one by default,
    since a step's tensors are small and torch's threads then only contend with the machine's other work."""
    p.add_argument("--threads", type=WORKERS, default=1, help="torch CPU threads [1]")


def _add_window_flags(p: argparse.ArgumentParser) -> None:
    """Which windows of each test event are scored (read by :class:`~editfollower.experiments.evaluate.WindowProtocol`,
    which refuses a bad value; no torch here)."""
    p.add_argument(
        "--windows",
        default="first",
        metavar="first|all",
        help="score each event's first window (first: the paper's protocol, the default) or every window that fits",
    )
    p.add_argument(
        "--window-stride-s",
        type=STRIDE,
        metavar="S",
        help="with --windows all: seconds between two window starts (default: one window length, no overlap)",
    )


class _Parser(argparse.ArgumentParser):
    """argparse's parser with its errors in the package's form: one line, ``error: <verb>: <problem>``, status 2
    (argparse prints its usage first; the verb's ``--help`` has it)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"error: {self.prog}: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The ``editfollower`` argument parser."""
    parser = _Parser(
        prog="editfollower",
        description="Tunable car-following models with a discourtesy knob (EditFollower).",
    )
    parser.add_argument("--version", action="version", version=f"editfollower {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    _add_data_verbs(sub)
    _add_closed_loop_verbs(sub)
    _add_model_verbs(sub)
    return parser


def _add_data_verbs(sub: Any) -> None:
    """datasets, extract, info, pipeline."""
    p = sub.add_parser("datasets", help="list the bundled datasets and the known sources")
    p.set_defaults(func=cmd_datasets)

    p = sub.add_parser(
        "extract",
        help="raw dataset files -> event store (Parquet)",
        epilog="A file that cannot be used is skipped and listed with its reason in <store>.skipped.csv (in "
        "_skipped.csv with --parts); README, licence and specification files are set aside with a note. Exit "
        f"status: 0 every file used, {EXIT_SKIPPED} files skipped, 2 an error stopped it (with --parts a rerun "
        "resumes), 130 interrupted.",
    )
    p.add_argument("source", help="fhwa, highd, waymo, waymo-motion, ngsim, openacc or follownet")
    p.add_argument("path", help="a file or directory of the source's files, a URI (file://, s3://, gs://) or 'bundled'")
    p.add_argument("-o", "--output", required=True, help="event store to write (.parquet), or a directory (--parts)")
    p.add_argument(
        "--parts",
        action="store_true",
        help="write a directory of Parquet parts, one per file/recording as it is done; a rerun extracts only the "
        "missing parts (pyarrow.dataset and every editfollower command read it)",
    )
    p.add_argument("--strict", action="store_true", help="stop at the first file that cannot be used (exit 2)")
    p.add_argument(
        "--engine",
        choices=("pool", "ray"),
        default="pool",
        help="pool: local processes; ray: Ray tasks, local or on the cluster of RAY_ADDRESS ([dist] extra) (pool)",
    )
    p.add_argument(  # its range is extract's check (one clear error there)
        "--workers", type=int, help="pool: processes, one file/recording each (1); ray: local CPUs (all)"
    )
    p.add_argument(
        "--option", action="append", default=[], metavar="KEY=VALUE", help="source-specific option (repeatable)"
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    _add_criteria(p)
    p.set_defaults(func=cmd_extract)

    p = sub.add_parser("info", help="summary tables and figure of an event store")
    p.add_argument("events", help="event store (.parquet)")
    p.add_argument("--png", help="figure path (default: <store>_summary.png beside the store)")
    p.add_argument("--json", help="also write the tables as JSON here")
    p.add_argument("--seed", type=SEED, default=0, help="split seed (0)")
    p.set_defaults(func=cmd_info)

    job = load_preset("main").job  # the main job's seeds and budget: configs/main.toml
    p = sub.add_parser("pipeline", help="the main job on the bundled FHWA data (the main preset)")
    p.add_argument("--out", default="runs/fhwa", help="output directory (runs/fhwa)")
    p.add_argument("--seed", type=SEED, default=0, help="first split seed (0)")
    p.add_argument(
        "--seeds",
        type=SEEDS,
        default=job["seeds"],
        help=f"split seeds trained, from --seed on ({job['seeds']})",
    )
    p.add_argument(
        "--budget-minutes",
        type=MINUTES,
        default=job["budget_minutes"],
        help=f"training wall time for all the models together [{job['budget_minutes']:g}]",
    )
    p.add_argument("--workers", type=WORKERS, help="training processes (one per core, at most 2)")
    p.add_argument("--data-only", action="store_true", help="stop after extract, label and summary")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_pipeline)


def _add_closed_loop_verbs(sub: Any) -> None:
    """controllability, simulate, sumo, serve, export, report."""
    p = sub.add_parser("controllability", help="psi sweep of Edit_ checkpoints: numbers and figures")
    p.add_argument(
        "checkpoint",
        nargs="+",
        help="Edit_ checkpoint(s) (.pt), or a directory: every Edit_ model.pt under it (e.g. a benchmark's runs/seed0)",
    )
    p.add_argument("events", help="event store (.parquet) or 'bundled' (FHWA)")
    p.add_argument("--out", required=True, help="output directory for the JSON/CSV and the figures")
    p.add_argument("--factors", default="0.5,0.75,1,1.25,1.5", help="psi multipliers (0.5,0.75,1,1.25,1.5)")
    p.add_argument("--split", default="test", help="events of this split of each checkpoint's split seed (test)")
    p.set_defaults(func=cmd_controllability)

    p = sub.add_parser("simulate", help="a checkpoint as the ACC behind a lead profile, at several psi")
    p.add_argument("checkpoint", help=CHECKPOINT_HELP)
    p.add_argument(
        "--lead",
        default="sine",
        help="constant, sine, stop-and-go, brake, cut-in (options as sine:mean=20,amplitude=5), "
        "or event:STORE#EVENT_ID for a recorded leader (sine)",
    )
    p.add_argument("--psi", help="psi factors of the training median, e.g. 0.5,1,1.5 (Edit_ models; default 0.5,1,1.5)")
    p.add_argument(
        "--platoon",
        type=int,  # its range is check_fleet's (one clear error there)
        default=1,
        help="followers per psi, in a line (1; at most sim.simulate.MAX_PLATOON per psi and MAX_VEHICLES in all)",
    )
    p.add_argument("--no-safety", action="store_true", help="switch the safety filter off (for studies only)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    _add_closed_loop_threads(p)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("sumo", help="SUMO in the loop: Follower-driven vehicles vs SUMO's IDM and ACC ([sumo] extra)")
    p.add_argument("checkpoint", help=CHECKPOINT_HELP)
    p.add_argument("--scenario", default="highway", help="highway (platoon behind a braking leader) or ring (highway)")
    p.add_argument("--psi", help="psi factors of the training median (Edit_ models; default 0.5,1,1.5)")
    p.add_argument(
        "--duration", type=number(float, above=0.0, high=86400.0), help="simulated time [s] (scenario default)"
    )
    p.add_argument("--vehicles", type=COUNT, help="vehicles (scenario default)")
    p.add_argument("--penetration", type=number(float, 0.0, 1.0), help="share of Follower-driven vehicles, 0-1 (1)")
    p.add_argument("--seed", type=SEED, default=0, help="SUMO seed (0)")
    p.add_argument("--no-safety", action="store_true", help="switch the Follower's safety filter off")
    p.add_argument("--out", required=True, help="output directory")
    _add_closed_loop_threads(p)
    p.set_defaults(func=cmd_sumo)

    p = sub.add_parser("serve", help="the interactive ACC tuning page, local only ([web] extra)")
    p.add_argument(
        "checkpoint",
        nargs="?",
        help="a checkpoint, a shipped model's name or a directory of checkpoints (default: the main command's"
        " runs/fhwa, else the shipped models)",
    )
    p.add_argument("--port", type=number(int, 1, 65535), default=8050, help="port (8050)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (127.0.0.1: this machine only)")
    p.add_argument("--events", help="an event store (.parquet) or 'bundled': its events become scenarios")
    _add_closed_loop_threads(p)
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("export", help="the one-step policy as ONNX, state in and out ([export] extra)")
    p.add_argument("checkpoint", help=CHECKPOINT_HELP)
    p.add_argument("-o", "--output", required=True, help="step graph file (.onnx); the begin graph goes beside it")
    p.add_argument(
        "--max-steps",
        type=number(int, 1, int(MAX_HORIZON_S * MAX_HZ)),
        help="transformer only: KV-cache length in steps (the horizon)",
    )
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("report", help="one self-contained HTML report (and Markdown) of a run directory")
    p.add_argument("run_dir", help="a pipeline run directory (e.g. runs/fhwa)")
    p.add_argument("-o", "--output", help="HTML file (RUN_DIR/report.html)")
    p.add_argument("--markdown", help="Markdown file (the HTML's name with .md)")
    p.set_defaults(func=cmd_report)


def _add_model_verbs(sub: Any) -> None:
    """train, evaluate, benchmark."""
    p = sub.add_parser("train", help="train one model on an event store")
    p.add_argument("events", help="event store (.parquet, from `editfollower extract`) or 'bundled' (FHWA)")
    p.add_argument("--model", required=True, help="idm, lstm, lstm_idm or transformer")
    p.add_argument(
        "--courtesy",
        required=True,
        help="Edit_ model's psi metric: speed, acceleration, jerk, headway; none = baseline",
    )
    p.add_argument("--out", required=True, help="run directory (model.pt, last.pt, log.csv, config.toml)")
    _add_run_flags(p, single=True)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="evaluate a checkpoint: accuracy, safety, leak-free row, controllability")
    p.add_argument("checkpoint", help=CHECKPOINT_HELP)
    p.add_argument("events", help="event store (.parquet) or 'bundled' (FHWA)")
    p.add_argument("--split", default="test", help="test, val, train or all (test); the checkpoint's split seed")
    p.add_argument("--json", help="also write every figure as JSON here")
    _add_window_flags(p)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("benchmark", help="the paper's tables: every model over K split seeds")
    p.add_argument("events", help="event store (.parquet) or 'bundled' (FHWA)")
    p.add_argument("--out", required=True, help="benchmark directory (resumed if it exists)")
    p.add_argument("--budget-minutes", type=MINUTES, help="wall time for the whole benchmark, shared over the runs")
    p.add_argument("--seeds", type=SEEDS, default=5, help="grouped split seeds 0..K-1 (5)")
    p.add_argument("--models", nargs="+", help="architectures (idm lstm lstm_idm transformer)")
    p.add_argument("--metrics", nargs="+", help="Edit_ models' psi metrics (speed acceleration jerk headway), or none")
    p.add_argument("--tables-only", action="store_true", help="only rebuild the tables from the runs in --out")
    p.set_defaults(no_preset=False)
    p.add_argument(
        "--warm-start",
        dest="warm_start_runs",
        action="store_true",
        help="each Edit_ run starts from its same-seed baseline (off)",
    )
    p.add_argument(
        "--no-presets",
        "--no-preset",
        "--no-recipes",
        dest="presets",
        action="store_false",
        help="train every Edit_ run with the shared settings; by default each leak-free Edit_ run built as its"
        " preset was measured on trains with it (configs/benchmark/*.toml; explicit flags win; benchmark.md lists"
        " each run's resolved configuration)",
    )
    p.add_argument(
        "--shard",
        metavar="I/N",
        help="train only share I (0-based) of N shares of the runs, balanced by expected training time, so N"
        " processes can share --out",
    )
    _add_window_flags(p)
    _add_run_flags(p, single=False)
    p.set_defaults(func=cmd_benchmark)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``editfollower`` console script."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except EditFollowerError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
