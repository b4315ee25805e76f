"""Control latency of ``Follower.step`` and batched simulation throughput (run by hand; prints figures).

- Latency: one vehicle (batch 1), CPU, one torch thread, safety filter on; every step timed on its own; the
  median and the 99th percentile, next to the model's own ``step`` alone (what the Follower adds is the
  difference: input checks, the rolling history, re-begins every training horizon, the filter).
- Throughput: :func:`~editfollower.sim.simulate.simulate` of 1024 followers (psi factors 0.5 ... 1.5; a
  baseline: one platoon of 1024) behind a sine leader, physics and filter included, in vehicle-steps per second.

Without ``--checkpoint`` the models are untrained, at the default sizes (hidden 64; timing does not depend on
the weights). Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/follower_latency.py [--checkpoint model.pt ...]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from editfollower.checkpoint import load_checkpoint
from editfollower.follower import Follower
from editfollower.models import ModelConfig, build_model
from editfollower.sim.profiles import sine
from editfollower.sim.simulate import simulate
from editfollower.synthetic import idm_population
from editfollower.windows import Normalization, make_windows

DEFAULT_MODELS = [
    ModelConfig("lstm_idm", conditioned=True, metric="headway"),
    ModelConfig("lstm", conditioned=True, metric="headway"),
    ModelConfig("transformer", conditioned=True, metric="headway"),
    ModelConfig("idm"),
]


def untrained_models() -> list:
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
    """(steps,) seconds of each ``Follower.step`` call at batch 1, after a warm-up."""
    gap, v_ego, v_lead = (x.tolist() for x in scripted_state(steps + 200))
    for k in range(200):
        follower.step(gap[k], v_ego[k], v_lead[k])
    out = np.empty(steps)
    clock = time.perf_counter
    for k in range(steps):
        i = k + 200
        start = clock()
        follower.step(gap[i], v_ego[i], v_lead[i])
        out[k] = clock() - start
    return out


def model_step_latency(follower: Follower, steps: int) -> np.ndarray:
    """(steps,) seconds of the model's own ``step`` at batch 1 (no checks, no filter, no re-begin)."""
    model = follower.model
    history = torch.tensor([[30.0, 20.0, 20.0, 0.0]]).repeat(1, follower.history_steps, 1).unsqueeze(0)[0]
    psi = torch.tensor([follower.psi_median]) if follower.conditioned else None
    observation = torch.tensor([[30.0, 20.0, 20.0, 0.0]])
    out = np.empty(steps)
    with torch.inference_mode():
        state = model.begin(history, psi)
        for k in range(steps):
            if k % follower.refresh_steps == 0:  # keep the transformer inside its position table
                state = model.begin(history, psi)
            start = time.perf_counter()
            _, state = model.step(state, observation)
            out[k] = time.perf_counter() - start
    return out


def throughput(follower: Follower, batch: int, steps: int) -> float:
    """Vehicle-steps per second of a batched simulation (physics and filter included, no warm-up): ``batch``
    independent followers at psi factors 0.5 ... 1.5, or for a baseline (no knob) one platoon of ``batch``
    vehicles (the same work per step)."""
    profile = sine(follower.dt, duration_s=steps * follower.dt)
    start = time.perf_counter()
    if follower.conditioned:
        result = simulate(follower, profile, factors=np.linspace(0.5, 1.5, batch), warmup_s=0.0)
    else:
        result = simulate(follower, profile, platoon_size=batch, warmup_s=0.0)
    elapsed = time.perf_counter() - start
    return result.n_vehicles * profile.n_steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", nargs="*", default=[], help="checkpoints to time (default: untrained models)")
    parser.add_argument("--steps", type=int, default=5000, help="timed steps at batch 1 (5000)")
    parser.add_argument("--batch", type=int, default=1024, help="vehicles in the throughput run (1024)")
    parser.add_argument("--sim-steps", type=int, default=300, help="steps of the throughput run (300)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    models = [load_checkpoint(path).model for path in args.checkpoint] if args.checkpoint else untrained_models()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread, CPU")
    print(
        f"{'model':<18} {'step p50 [ms]':>14} {'step p99 [ms]':>14} {'model.step p50':>15} "
        f"{'batch ' + str(args.batch) + ' [veh-steps/s]':>26}"
    )
    for model in models:
        follower = Follower(model)
        latency = step_latency(follower, args.steps)
        bare = model_step_latency(follower, args.steps)
        rate = throughput(Follower(model), args.batch, args.sim_steps)
        print(
            f"{model.config.display_name:<18} {np.median(latency) * 1e3:>14.3f} "
            f"{np.percentile(latency, 99) * 1e3:>14.3f} {np.median(bare) * 1e3:>15.3f} {rate:>26.3g}"
        )


if __name__ == "__main__":
    main()
