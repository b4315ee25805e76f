"""Control latency of ``Follower.step`` and its batched throughput, with and without fast paths.

- Latency: one vehicle (batch 1, plain floats in), CPU, one torch thread, safety filter on; every step timed on
  its own; the median and the 99th percentile (the 99th includes the re-begins, about 1 step in 110 for the
  models that re-begin every training horizon), next to the model's own plain ``step`` and its inference fast
  path's step (:func:`editfollower.core.fastpath.inference_step`) alone: what the Follower adds is the difference
  (input checks, the rolling history, re-begins, the filter).
- Throughput: ``Follower.step`` on (N,) arrays of 1024 vehicles (an ``Edit_`` model's at psi factors 0.5 ... 1.5),
  filter included, in vehicle-steps per second from the median step, on ``--threads`` torch threads (1 by
  default; the latency is always on one).

Both use the re-begins ``Follower.load`` picks for the model (:func:`~editfollower.control.follower.default_refresh_s`).
Every figure is taken with the fast paths on and off (``fastpath.disabled()``), the two alternating step by
step so that both see the same machine load; the ratio row is plain time / fast time. Compare figures within
one run only.

Without ``--checkpoint`` the models are untrained, at the default sizes (hidden 64; timing does not depend on
the weights). Usage::

    .venv/bin/python benchmarks/follower_latency.py [--checkpoint model.pt ...] [--threads N] [--steps N]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import time
from collections.abc import Callable

import numpy as np
import torch

from editfollower.control.follower import Follower, default_refresh_s, refresh_steps
from editfollower.core import fastpath
from editfollower.data.synthetic import idm_population
from editfollower.data.windows import Normalization, make_windows
from editfollower.models import CarFollowingModel, ModelConfig, build_model
from editfollower.models.checkpoint import load_checkpoint

DEFAULT_MODELS = [
    ModelConfig("lstm_idm", conditioned=True, metric="headway"),
    ModelConfig("lstm_idm", conditioned=True, metric="headway", idm_per_step=False),
    ModelConfig("lstm", conditioned=True, metric="headway"),
    ModelConfig("lstm"),
    ModelConfig("transformer", conditioned=True, metric="headway"),
    ModelConfig("idm"),
]
WARMUP_STEPS = 200


def untrained_models() -> list[CarFollowingModel]:
    """Default-size models with standardization from synthetic drivers."""
    events, _ = idm_population(16, seed=0)
    normalization = Normalization.fit(make_windows(events))
    torch.manual_seed(0)
    return [build_model(config, normalization).eval() for config in DEFAULT_MODELS]


def switch(fast: bool) -> contextlib.AbstractContextManager[None]:
    """Fast paths on or off for a block."""
    return fastpath.enabled() if fast else fastpath.disabled()


def scripted_state(steps: int) -> tuple[list[float], list[float], list[float]]:
    """(steps,) gap [m], follower and leader speed [m/s] of a follower tracking a gently varying leader."""
    t = np.arange(steps) * 0.1
    v_leader = 20 + 2 * np.sin(0.3 * t)
    v_follower = 20 + 2 * np.sin(0.3 * t - 0.4)
    gap = 30 + 3 * np.cos(0.3 * t)
    return gap.tolist(), v_follower.tolist(), v_leader.tolist()


def alternate(calls: dict[bool, Callable[[int], object]], steps: int) -> dict[bool, np.ndarray]:
    """Seconds of ``calls[fast](k)`` for k = 0 ... steps - 1, fast on and off alternating, each under its switch
    (toggled outside the timed call); after ``WARMUP_STEPS`` untimed steps of each."""
    out = {fast: np.empty(steps) for fast in calls}
    clock = time.perf_counter
    for k in range(WARMUP_STEPS + steps):
        for fast, call in calls.items():
            with switch(fast):
                start = clock()
                call(k)
                seconds = clock() - start
            if k >= WARMUP_STEPS:
                out[fast][k - WARMUP_STEPS] = seconds
    return out


def follower_latency(model: CarFollowingModel, batch: int, steps: int) -> dict[bool, np.ndarray]:
    """(steps,) seconds of each ``Follower.step`` for ``batch`` vehicles (batch 1: plain floats in, the real-time
    call; more: (N,) arrays, an Edit_ model's vehicles at psi factors 0.5 ... 1.5), fast paths on and off, with
    the re-begins ``Follower.load`` picks for the model (:func:`~editfollower.control.follower.default_refresh_s`)."""
    gap, v_follower, v_leader = scripted_state(steps + WARMUP_STEPS)
    every = refresh_steps(default_refresh_s(model.config))
    followers = {}
    for fast in (True, False):
        with switch(fast):
            followers[fast] = Follower(model, refresh_steps=every)
            if batch > 1 and model.config.conditioned:
                followers[fast].set_discourtesy(factor=np.linspace(0.5, 1.5, batch))
    if batch == 1:
        calls = {fast: (lambda k, f=f: f.step(gap[k], v_follower[k], v_leader[k])) for fast, f in followers.items()}
        return alternate(calls, steps)
    spread = np.linspace(-1.0, 1.0, batch)  # vehicles a little apart
    states = [(gap[k] + spread, v_follower[k] + 0.1 * spread, np.full(batch, v_leader[k])) for k in range(len(gap))]
    return alternate({fast: (lambda k, f=f: f.step(*states[k])) for fast, f in followers.items()}, steps)


def model_step_latency(model: CarFollowingModel, follower: Follower, steps: int) -> dict[bool, np.ndarray | None]:
    """(steps,) seconds of the model's own step at batch 1 (no checks, no filter, no re-begin timed): the
    inference fast path's ``forward`` (None if the model has none) and the plain ``model.step``."""
    history = torch.tensor([[30.0, 20.0, 20.0, 0.0]]).repeat(follower.history_steps, 1).unsqueeze(0)
    psi = torch.tensor([follower.psi_median]) if follower.conditioned else None
    observation = torch.tensor([[30.0, 20.0, 20.0, 0.0]])
    horizon = min(follower.refresh_steps, 110)  # re-begun every horizon: the transformer's positions suffice
    with torch.inference_mode():
        fast_step = fastpath.inference_step(model, history, psi, horizon)
        state = model.begin(history, psi)

    def plain(k: int) -> None:
        nonlocal state
        if k % horizon == 0:
            state = model.begin(history, psi)
        model.step(state, observation)

    def fast(k: int) -> None:
        fast_step.forward(k % horizon, observation)

    calls: dict[bool, Callable[[int], object]] = {False: plain} if fast_step is None else {True: fast, False: plain}
    with torch.inference_mode():
        out: dict[bool, np.ndarray | None] = dict(alternate(calls, steps))
    out.setdefault(True, None)
    return out


def _ms(x: np.ndarray | None, q: float = 50.0) -> str:
    return "-" if x is None else f"{np.percentile(x, q) * 1e3:.3f}"


def _line(cells: list[str], widths: list[int]) -> str:
    """A table row: the first two cells left-aligned, the figures right-aligned."""
    return " ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths, strict=True)))


def _ratio(plain: float | None, fast: float | None) -> str:
    return "-" if plain is None or fast is None else f"{plain / fast:.2f}"


def measure(model: CarFollowingModel, args: argparse.Namespace) -> list[list[str]]:
    """Two table rows (fast paths on, off) and a ratio row (plain time / fast time) for one model."""
    latency = follower_latency(model, 1, args.steps)
    own = model_step_latency(model, Follower(model), args.steps)
    torch.set_num_threads(args.threads)
    batched = follower_latency(model, args.batch, args.batch_steps)
    torch.set_num_threads(1)
    name = model.config.display_name + ("" if model.config.idm_per_step else " per event")
    rate = {fast: args.batch / float(np.median(batched[fast])) for fast in (True, False)}
    rows = []
    for fast in (True, False):
        cells = [_ms(latency[fast]), _ms(latency[fast], 99), _ms(own[fast]), f"{rate[fast]:.3g}"]
        rows.append([name, "fast" if fast else "plain", *cells])
    p50 = {fast: None if x is None else float(np.median(x)) for fast, x in own.items()}
    step = [float(np.median(latency[fast])) for fast in (False, True)]
    rows.append([name, "ratio", _ratio(*step), "", _ratio(p50[False], p50[True]), f"{rate[True] / rate[False]:.2f}"])
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", nargs="*", default=[], help="checkpoints to time (default: untrained models)")
    parser.add_argument("--steps", type=int, default=3000, help="timed steps at batch 1, each path (3000)")
    parser.add_argument("--batch", type=int, default=1024, help="vehicles in the throughput run (1024)")
    parser.add_argument("--batch-steps", type=int, default=330, help="timed steps of the throughput run (330)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the throughput runs (1)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    models = [load_checkpoint(path).model for path in args.checkpoint] if args.checkpoint else untrained_models()
    print(
        f"torch {torch.__version__}, CPU; latency in ms at batch 1 on 1 thread, throughput on {args.threads} "
        f"thread(s) of {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; ratio = plain / fast"
    )
    header = ["model", "path", "step p50", "step p99", "model step p50", f"batch {args.batch} [veh-steps/s]"]
    widths = [22, 6, 9, 9, 15, 26]
    print(_line(header, widths))
    for model in models:
        for row in measure(model, args):
            print(_line(row, widths))


if __name__ == "__main__":
    main()
