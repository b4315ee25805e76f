"""A tiny training run for the tests that need their own processes: under ``torchrun`` (2 ranks, gloo on CPU) and
as a child that the SIGKILL test kills mid-epoch.

Usage: ``python tests/ddp_worker.py OUT [--model lstm] [--edit] [--dropout P] [--ranks DIR] [--hang-at EPOCH]``.
``--ranks DIR`` makes every rank write ``DIR/rank{r}.pt`` (its final weights and result); ``--hang-at E`` makes
the run write ``OUT.hanging`` after the second optimizer step of 0-based epoch E and then sleep until killed.
The test module imports :func:`tiny_events`, :func:`tiny_model` and :func:`tiny_config` from here, so the
children and the test train the very same run.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # `tests.helpers` when run as a script

import torch

from editfollower.config import RunConfig, WindowConfig
from editfollower.models import ModelConfig
from editfollower.training.train import TrainConfig, train
from tests.helpers import make_event


def tiny_events(n_events: int = 24, n_samples: int = 80) -> list:
    """``n_events`` synthetic 8 s events at 10 Hz, each its own recording and follower (so the split has them all)."""
    return [
        make_event(f"test/rec{i}/{i}-x/0", n=n_samples, recording=f"rec{i}", follower=str(i), seed=i)
        for i in range(n_events)
    ]


def tiny_model(name: str = "lstm", edit: bool = True, dropout: float = 0.0) -> ModelConfig:
    """A model small enough to train in a second; two layers, so that dropout (torch's RNG) can be in play."""
    metric = "speed" if edit else None
    return ModelConfig(name, conditioned=edit, metric=metric, hidden=8, layers=2, heads=2, dropout=dropout)


#: 1 s history, 2 s horizon, a window every second.
TINY_WINDOWS = WindowConfig(history_s=1.0, horizon_s=2.0, stride_s=1.0)


def tiny_config(**changes: object) -> TrainConfig:
    """32 training windows (of :data:`TINY_WINDOWS`) in 4 batches of 8 per epoch, 4 epochs."""
    options: dict = dict(epochs=4, batch_size=8, lr=1e-2, patience=10, seed=3, max_windows=32)
    options.update(changes)
    return TrainConfig(**options)


def tiny_run(model: ModelConfig, config: TrainConfig | None = None) -> RunConfig:
    """``model`` trained with ``config`` (default :func:`tiny_config`) on :data:`TINY_WINDOWS`."""
    return RunConfig(model, config or tiny_config(), TINY_WINDOWS)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("out", type=Path)
    parser.add_argument("--model", default="lstm")
    parser.add_argument("--edit", action="store_true")
    parser.add_argument("--dropout", type=float, default=0.0)
    parser.add_argument("--ranks", type=Path, default=None)
    parser.add_argument("--hang-at", type=int, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)

    def on_step(epoch: int, batch: int) -> None:
        if args.hang_at is not None and epoch == args.hang_at and batch == 1:
            Path(f"{args.out}.hanging").write_text(f"{epoch} {batch}\n")
            time.sleep(600)  # the test kills us here, mid-epoch

    result = train(
        tiny_run(tiny_model(args.model, args.edit, args.dropout)),
        tiny_events(),
        args.out,
        progress=False,
        on_step=on_step,
    )
    rank = torch.distributed.get_rank() if torch.distributed.is_initialized() else 0
    if args.ranks is not None:
        args.ranks.mkdir(parents=True, exist_ok=True)
        summary = {
            "state_dict": result.model.state_dict(),
            "best_epoch": result.best_epoch,
            "best_val": result.best_val,
            "epochs_run": result.epochs_run,
            "stop_reason": result.stop_reason,
        }
        torch.save(summary, args.ranks / f"rank{rank}.pt")
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main()
