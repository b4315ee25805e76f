"""Training speed: windows/s for every model, with and without its fast paths, on the CPU with one thread.

One timed iteration is what the trainer does per batch: :func:`editfollower.training.train.training_loss` with
``TrainConfig``'s defaults (one batched closed-loop rollout of the 11 s horizon, 110 steps at 10 Hz), ``backward``,
gradient-norm clipping and an Adam step. ``Edit_`` models run with the trainer's default ``extra_requests`` (the
rollout batch is 1 + extra_requests times the window batch; windows/s counts windows, not rollouts) and, on a
second line, with ``extra_requests=0``; baselines with 0. Windows are cut from the bundled FHWA events with a 1 s
stride, models have the default ``ModelConfig`` sizes.

Each model runs with its fast paths on (:mod:`editfollower.core.fastpath`) and off (``fastpath.disabled()``), the
two alternating iteration by iteration so that both see the same machine load; after warm-up the best (least
disturbed) of the timed iterations is printed, and their ratio. Compare figures within one run only.

With ``--knob-branch WIDTH`` each architecture that takes one adds an ``Edit_`` row with a knob branch of that
width trained knob-only (the branch alone learns, as its recipes train it).

Run by hand: ``python benchmarks/train_speed.py [--models lstm transformer] [--batch 128] [--iters 5]
[--threads 1] [--device cuda] [--knob-branch 32] [--profile Edit_lstm]``.
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import math
import os
import pstats
import time
from collections.abc import Callable

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before torch is imported: its thread pool reads these
os.environ.setdefault("MKL_NUM_THREADS", "1")

import torch

from editfollower.bundled import bundled
from editfollower.core import fastpath
from editfollower.data import load_events
from editfollower.data.windows import Normalization, WindowBatch, make_windows
from editfollower.models import ModelConfig, build_model
from editfollower.training.train import TrainConfig, training_loss
from editfollower.training.warm_start import train_knob_only

MODELS = ("idm", "lstm", "lstm_idm", "transformer")
DEFAULTS = TrainConfig()  # the trainer's settings: loss weights, extra requests, learning rate, clipping
METRIC = "speed"  # psi metric of the Edit_ models (the cost does not depend on which)


def load_windows() -> WindowBatch:
    """Training-style windows (1 s stride) of every bundled FHWA event."""
    events = load_events("fhwa", bundled("fhwa").path, progress=False)
    return make_windows(events, stride_s=1.0)


def variants(names: list[str], sizes: dict[str, int], knob_branch: int = 0) -> list[tuple[str, ModelConfig, int]]:
    """(label, config, extra_requests) rows: the baseline, then Edit_ with the default and with 0 extra requests,
    and with ``knob_branch`` > 0 an Edit_ row with a knob branch of that width where the architecture takes one."""
    rows = []
    for name in names:
        rows.append((name, ModelConfig(name=name, **sizes), 0))
        if name != "idm":  # the IDM has no psi input
            edit = ModelConfig(name=name, conditioned=True, metric=METRIC, **sizes)
            rows.append((f"Edit_{name}", edit, DEFAULTS.extra_requests))
            rows.append((f"Edit_{name}", edit, 0))
            if knob_branch:
                branch = dataclasses.replace(edit, knob_branch=knob_branch, request="relative")
                rows.append((f"Edit_{name} branch", branch, DEFAULTS.extra_requests))
    return rows


def make_step(
    config: ModelConfig, normalization: Normalization, batch: WindowBatch, extra: int, device: str
) -> Callable[[], None]:
    """One training iteration of a fresh model on ``batch``, as the trainer runs it (its loss and defaults,
    ``extra`` extra requests); a knob-branch model knob-only."""
    torch.manual_seed(0)
    model = build_model(config, normalization).to(device)
    model.train()
    if config.knob_branch:
        train_knob_only(model)
    train = dataclasses.replace(DEFAULTS, extra_requests=extra)
    optimizer = torch.optim.Adam(model.parameter_groups(train.lr))
    generator = torch.Generator().manual_seed(0)

    def step() -> None:
        terms = training_loss(model, batch, train, generator)
        optimizer.zero_grad(set_to_none=True)
        terms.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), train.grad_clip)
        optimizer.step()
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    return step


def time_fast_and_plain(step: Callable[[], None], warmup: int, iters: int) -> tuple[float, float]:
    """Best seconds of ``iters`` calls of ``step`` with fast paths on and off, alternating, after ``warmup``
    untimed pairs: (fast, plain)."""
    best = {True: math.inf, False: math.inf}
    for i in range(warmup + iters):
        for fast in (True, False):
            with fastpath.enabled() if fast else fastpath.disabled():
                start = time.perf_counter()
                step()
                seconds = time.perf_counter() - start
            if i >= warmup:
                best[fast] = min(best[fast], seconds)
    return best[True], best[False]


def profile(step: Callable[[], None], tool: str, rows: int) -> None:
    """Print a torch.profiler (operator self time) or cProfile (Python call) summary of one iteration."""
    step()  # warm-up outside the profile
    if tool == "cprofile":
        profiler = cProfile.Profile()
        profiler.enable()
        step()
        profiler.disable()
        pstats.Stats(profiler).sort_stats("tottime").print_stats(rows)
        return
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        step()
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS))
    parser.add_argument("--batch", type=int, default=DEFAULTS.batch_size, help="windows per batch (the trainer's)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed iterations (each path)")
    parser.add_argument("--iters", type=int, default=5, help="timed iterations (each path)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--hidden", type=int, help="override ModelConfig.hidden (LSTM size / transformer width)")
    parser.add_argument("--knob-branch", type=int, default=0, metavar="WIDTH", help="add knob-branch Edit_ rows")
    parser.add_argument("--profile", metavar="MODEL", help="profile one model instead, e.g. Edit_lstm or lstm")
    parser.add_argument("--tool", choices=("torch", "cprofile"), default="torch", help="profiler for --profile")
    parser.add_argument("--rows", type=int, default=25, help="rows of the profile summary")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    sizes = {} if args.hidden is None else {"hidden": args.hidden}
    windows = load_windows()
    normalization = Normalization.fit(windows)
    index = torch.randperm(len(windows), generator=torch.Generator().manual_seed(0))[: args.batch]
    batch = windows.select(index).to(args.device)
    print(
        f"{len(windows)} windows from the bundled FHWA events; batch {len(batch)}, torch {torch.__version__}, "
        f"{args.threads} thread(s), device {args.device}, best of {args.iters} after {args.warmup} warm-up, "
        f"{', '.join(f'{k}={v}' for k, v in sizes.items()) or 'default sizes'}, "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    )

    if args.profile:
        name = args.profile.removeprefix("Edit_")
        conditioned = args.profile.startswith("Edit_")
        config = ModelConfig(name=name, conditioned=conditioned, metric=METRIC if conditioned else None, **sizes)
        extra = DEFAULTS.extra_requests if conditioned else 0
        profile(make_step(config, normalization, batch, extra, args.device), args.tool, args.rows)
        return

    print(
        f"{'model':<24} {'extra':>5} {'rollout B':>9} {'fast ms':>8} {'plain ms':>8} "
        f"{'fast w/s':>9} {'plain w/s':>9} {'ratio':>6}"
    )
    for label, config, extra in variants(args.models, sizes, args.knob_branch):
        step = make_step(config, normalization, batch, extra, args.device)
        fast, plain = time_fast_and_plain(step, args.warmup, args.iters)
        rollout_rows = len(batch) * (1 + extra)
        print(
            f"{label:<24} {extra:>5} {rollout_rows:>9} {1e3 * fast:>8.1f} {1e3 * plain:>8.1f} "
            f"{len(batch) / fast:>9.0f} {len(batch) / plain:>9.0f} {plain / fast:>6.2f}"
        )


if __name__ == "__main__":
    main()
