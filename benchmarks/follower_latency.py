"""Control latency of ``Follower.step`` and batched simulation throughput (run by hand; prints figures).

- Latency: one vehicle (batch 1), CPU, one torch thread, safety filter on; every step timed on its own; the
  median and the 99th percentile (the 99th includes the re-begin every training horizon: about 1 step in 110),
  next to the model's own generic ``step`` and, where the model has one, its fused inference step
  (``fused_begin(...).forward``) alone: what the Follower adds is the difference (input checks, the rolling
  history, re-begins, the filter).
- Throughput: :func:`~editfollower.sim.simulate.simulate` of 1024 followers (psi factors 0.5 ... 1.5; a
  baseline: one platoon of 1024) behind a sine leader, physics and filter included, in vehicle-steps per second;
  with the re-begins ``Follower.load`` picks for the model (:func:`~editfollower.follower.default_refresh_s`:
  none for ``lstm`` and per-step ``lstm_idm``, every training horizon for the others) and, for the models that
  run on, also re-begun every horizon (see the Follower docstring for what that changes); the best of
  ``--repeats`` runs; on ``--threads`` torch threads (1 by default; the latency is always timed on one).
- ``--generic`` adds the same figures with ``Follower(fused=False)`` (the model's generic ``step``), measured in
  the same process, for a before/after on the same (possibly busy) machine.

Without ``--checkpoint`` the models are untrained, at the default sizes (hidden 64; timing does not depend on
the weights). Usage::

    .venv/bin/python benchmarks/follower_latency.py [--checkpoint model.pt ...] [--generic] [--threads N]
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np
import torch

from editfollower.checkpoint import load_checkpoint
from editfollower.follower import Follower, default_refresh_s, refresh_steps
from editfollower.models import CarFollowingModel, ModelConfig, build_model
from editfollower.sim.profiles import sine
from editfollower.sim.simulate import simulate
from editfollower.synthetic import idm_population
from editfollower.windows import HORIZON_S, Normalization, make_windows

DEFAULT_MODELS = [
    ModelConfig("lstm_idm", conditioned=True, metric="headway"),
    ModelConfig("lstm", conditioned=True, metric="headway"),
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


def scripted_state(steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps,) gap [m], ego and leader speed [m/s] of a follower tracking a gently varying leader."""
    t = np.arange(steps) * 0.1
    v_lead = 20 + 2 * np.sin(0.3 * t)
    v_ego = 20 + 2 * np.sin(0.3 * t - 0.4)
    gap = 30 + 3 * np.cos(0.3 * t)
    return gap, v_ego, v_lead


def step_latency(follower: Follower, steps: int) -> np.ndarray:
    """(steps,) seconds of each ``Follower.step`` call at batch 1 (plain floats in), after a warm-up."""
    gap, v_ego, v_lead = (x.tolist() for x in scripted_state(steps + WARMUP_STEPS))
    for k in range(WARMUP_STEPS):
        follower.step(gap[k], v_ego[k], v_lead[k])
    out = np.empty(steps)
    clock = time.perf_counter
    for k in range(steps):
        i = k + WARMUP_STEPS
        start = clock()
        follower.step(gap[i], v_ego[i], v_lead[i])
        out[k] = clock() - start
    return out


def model_step_latency(follower: Follower, steps: int, fused: bool) -> np.ndarray | None:
    """(steps,) seconds of the model's own step at batch 1 (no checks, no filter, no re-begin timed): the
    generic ``step``, or with ``fused`` the fused step's ``forward`` (None if the model has no fused path)."""
    model = follower.model
    if fused and not callable(getattr(model, "fused_begin", None)):
        return None
    history = torch.tensor([[30.0, 20.0, 20.0, 0.0]]).repeat(follower.history_steps, 1).unsqueeze(0)
    psi = torch.tensor([follower.psi_median]) if follower.conditioned else None
    observation = torch.tensor([[30.0, 20.0, 20.0, 0.0]])
    horizon = min(follower.refresh_steps, 110)

    def begin():
        return model.fused_begin(history, psi, horizon) if fused else model.begin(history, psi)

    out = np.empty(steps)
    clock = time.perf_counter
    with torch.inference_mode():
        state = begin()
        for k in range(steps):
            if k % horizon == 0:  # keep the transformer inside its position table
                state = begin()
            start = clock()
            if fused:
                state.forward(k % horizon, observation)
            else:
                _, state = model.step(state, observation)
            out[k] = clock() - start
    return out


def throughput(follower: Follower, batch: int, steps: int, repeats: int = 1) -> float:
    """Vehicle-steps per second of a batched simulation (physics and filter included, no warm-up): ``batch``
    independent followers at psi factors 0.5 ... 1.5, or for a baseline (no knob) one platoon of ``batch``
    vehicles (the same work per step). The best of ``repeats`` runs (the least disturbed on a busy machine)."""
    profile = sine(follower.dt, duration_s=steps * follower.dt)
    best = 0.0
    for _ in range(repeats):
        start = time.perf_counter()
        if follower.conditioned:
            result = simulate(follower, profile, factors=np.linspace(0.5, 1.5, batch), warmup_s=0.0)
        else:
            result = simulate(follower, profile, platoon_size=batch, warmup_s=0.0)
        best = max(best, result.n_vehicles * profile.n_steps / (time.perf_counter() - start))
    return best


def _ms(x: np.ndarray | None, q: float = 50.0) -> str:
    return "-" if x is None else f"{np.percentile(x, q) * 1e3:.3f}"


def measure(model: CarFollowingModel, args: argparse.Namespace, fused: bool) -> list[str]:
    """One table row: batch-1 latencies [ms] and batch-N throughputs [vehicle-steps/s] of one configuration."""
    follower = Follower(model, fused=fused)
    latency = step_latency(follower, args.steps)
    generic = model_step_latency(follower, args.steps, fused=False)
    fused_step = model_step_latency(follower, args.steps, fused=True) if fused else None
    torch.set_num_threads(args.threads)
    refresh_s = default_refresh_s(model.config)  # what Follower.load picks for this model
    follower = Follower(model, fused=fused, refresh_steps=refresh_steps(refresh_s))
    rate = throughput(follower, args.batch, args.sim_steps, args.repeats)
    rate_horizon = "-"
    if math.isinf(refresh_s):  # also re-begun every training horizon, as the others are
        every = Follower(model, fused=fused, refresh_steps=refresh_steps(HORIZON_S))
        rate_horizon = f"{throughput(every, args.batch, args.sim_steps, args.repeats):.3g}"
    torch.set_num_threads(1)
    name = model.config.display_name + ("" if fused else " (generic)")
    return [name, _ms(latency), _ms(latency, 99), _ms(generic), _ms(fused_step), f"{rate:.3g}", rate_horizon]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", nargs="*", default=[], help="checkpoints to time (default: untrained models)")
    parser.add_argument("--steps", type=int, default=5000, help="timed steps at batch 1 (5000)")
    parser.add_argument("--batch", type=int, default=1024, help="vehicles in the throughput run (1024)")
    parser.add_argument("--sim-steps", type=int, default=330, help="steps of the throughput run (330: 3 re-begins)")
    parser.add_argument("--repeats", type=int, default=3, help="throughput runs, the best reported (3)")
    parser.add_argument("--generic", action="store_true", help="also time Follower(fused=False)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the throughput runs (1)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    models = [load_checkpoint(path).model for path in args.checkpoint] if args.checkpoint else untrained_models()
    print(
        f"torch {torch.__version__}, CPU; latency in ms at batch 1 on 1 thread, throughput on {args.threads} "
        f"thread(s) of {os.cpu_count()} CPUs"
    )
    header = ["model", "step p50", "step p99", "model.step p50", "fused p50"]
    header += [f"batch {args.batch} [veh-steps/s]", f"batch {args.batch}, re-begun every {HORIZON_S:g} s"]
    widths = [28, 9, 9, 15, 10, 26, 22]
    print(" ".join(h.rjust(w) if i else h.ljust(w) for i, (h, w) in enumerate(zip(header, widths, strict=True))))
    for model in models:
        for fused in (True, False) if args.generic else (True,):
            row = measure(model, args, fused)
            print(" ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True))))


if __name__ == "__main__":
    main()
