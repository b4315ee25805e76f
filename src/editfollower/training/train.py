"""Training: Adam, gradient clipping, early stopping on validation, best checkpoint kept, resumable, distributed.

A run directory holds ``model.pt`` (the best checkpoint so far, see "Selection"), ``last.pt`` (the state at
the end of the last finished epoch: weights, optimizer, early-stopping counters, the log and the time used) and
``log.csv`` (one row per epoch). Every file is written atomically and synced to disk, in the order model.pt,
last.pt, log.csv, so a run killed at any moment, even by SIGKILL, loses at most the epoch in progress, and
``resume=True`` continues from ``last.pt`` (rewriting a log.csv that lagged behind it).

Reproducibility: each epoch's shuffling, dropout and psi requests come from generators seeded by (seed, epoch,
batch, rank), never from state that lives only in memory, and Adam's moments travel in ``last.pt``, so a resumed
run ends with exactly the weights, log and best checkpoint of one that was never interrupted (same seed, data,
CPU and thread count). Only the ``seconds`` column, a wall time, differs. A resume with another model or
training config, or other events, is refused; only the stopping rules (``epochs``, ``patience``,
``budget_minutes``) may change, for example to extend a finished run.

Anchor (``anchor="history"``, the default): an ``Edit_`` model's requests are factors of the calibrated psi of
each window's own history, so no training input comes from the horizon it is scored on; ``anchor="recorded"`` is
the paper's recipe, factors of the recorded horizon's psi (:mod:`editfollower.training.losses`). The calibration
(:class:`~editfollower.data.windows.PsiCalibration`) is fitted on the training windows with the other statistics.

Selection (``selection="knob"``, the default): an ``Edit_`` model keeps the epoch with the lowest validation loss
times ``1 + SHORTFALL_WEIGHT * shortfall``, where the shortfall (:func:`~editfollower.evaluation.knob.knob_shortfall`)
says how
far a controllability sweep of the validation windows around the config's anchor (every 1 s stride, not only each
event's first window: a 9-event sweep flips with one event) misses the knob aims, plus how far its jerkiest
factor exceeds the comfort aims (:func:`~editfollower.evaluation.knob.comfort_gap`: at most 2.5 m/s^3, and at most 1.5
times
the warm-start baseline's pooled RMS jerk on the same windows, or without a warm start the model's own at factor
1, which stands in for it). The validation loss alone
(``selection="loss"``, and always for baselines) is dominated by spacing and keeps early, half-controllable
epochs; the shortfall inflates the loss rather than ranking first, so that a lucky early epoch that meets the
aims on few windows does not win over better-trained ones. Early stopping counts epochs without improvement of
the same score.

The budget counts the wall time of finished epochs, summed over resumes, and is checked before each epoch starts
(an epoch in progress always finishes, and the first always runs); like any time limit it makes the number of
epochs machine-dependent.

Under ``torchrun`` the same entry point trains with DistributedDataParallel (gloo on CPU, nccl on CUDA): every
rank sees the same shuffled order and takes an equal share of every global batch (the last ``< world`` windows
of a batch are dropped so that shares stay equal and the averaged gradient is the batch mean), gradients are
averaged, validation is sharded and summed, and every number a decision rests on (validation loss, epoch time)
is then broadcast from rank 0, so early stopping and the budget stop every rank at the same epoch. Rank 0 alone
reads and writes the run directory; what it read on resume is broadcast, so the directory need not be shared.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from tqdm.auto import tqdm

from editfollower.config import RunConfig, TrainConfig, WindowConfig
from editfollower.core.errors import DataError, EditFollowerError
from editfollower.core.types import Event
from editfollower.data.split import split_events
from editfollower.data.windows import Normalization, WindowBatch, make_windows
from editfollower.evaluation.knob import comfort_gap, knob_shortfall
from editfollower.evaluation.metrics import baseline_rms_jerk, sweep
from editfollower.models import CarFollowingModel, build_model
from editfollower.models.checkpoint import checkpoint_payload, dataset_fingerprint, save_checkpoint
from editfollower.training.distributed import agree, broadcast_object, init_distributed, shard
from editfollower.training.losses import LossTerms, batch_loss, request_anchor
from editfollower.training.run_dir import (
    CONFIG_FILE,
    TrainState,
    clear_run,
    open_run,
    remove_stale_temporaries,
    write_log,
    write_run_config,
)
from editfollower.training.warm_start import load_baseline, train_knob_only, warm_start

__all__ = ["TrainConfig", "TrainResult", "prepare_windows", "train", "training_loss", "validation_knob"]

#: The loss terms of :class:`~editfollower.training.losses.LossTerms`, in a fixed order for reductions across ranks.
TERMS = ("total", "speed", "spacing", "courtesy", "courtesy_extra", "safety", "knob")
#: The validation sweep's figures in the per-epoch log (NaN where no sweep runs).
VALIDATION_KNOB_FIGURES = ("sweep_spearman", "wrong_way", "behaved_ratio", "knob_shortfall", "comfort_shortfall")


@dataclass(frozen=True)
class TrainResult:
    """Where a finished run put its files, and its best validation figures.

    Attributes:
        out: run directory. checkpoint: ``out/model.pt``, the kept epoch's checkpoint. best_epoch, best_val: its
        1-based epoch and validation loss. best_shortfall: its knob + comfort shortfall on the validation sweep
        (0: aims met; 0 for baselines and ``selection="loss"``). epochs_run: finished epochs (over all resumes).
        seconds: training wall time of those epochs [s], summed over resumes. stop_reason: ``epochs``,
        ``patience`` or ``budget``.
        model: the model in memory after the last epoch (not the best one: load ``checkpoint`` for that).
    """

    out: Path
    checkpoint: Path
    best_epoch: int
    best_val: float
    epochs_run: int
    seconds: float
    stop_reason: str = ""
    best_shortfall: float = 0.0
    model: CarFollowingModel | None = field(default=None, repr=False, compare=False)


def resolve_device(name: str) -> torch.device:
    """The torch device for ``--device`` (``cpu``, ``cuda`` or ``cuda:N``); refused clearly where it is missing."""
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise EditFollowerError(f"unknown device {name!r}; use cpu or cuda") from None
    if device.type not in ("cpu", "cuda"):
        raise EditFollowerError(f"device {name!r} is not supported; use cpu or cuda")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise EditFollowerError(
                f"--device {name} asked for, but torch {torch.__version__} sees no CUDA device "
                f"(built with CUDA {torch.version.cuda or 'none'}); use --device cpu"
            )
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise EditFollowerError(f"--device {name}: torch sees only {torch.cuda.device_count()} CUDA device(s)")
    return device


def prepare_windows(
    events: Sequence[Event], config: TrainConfig, windows: WindowConfig | None = None, processes: int = 1
) -> tuple[WindowBatch, WindowBatch, WindowBatch]:
    """(training windows with the stride, validation windows: each event's first window, validation windows with
    the stride: what the knob sweep of :func:`validation_knob` runs on); ``windows`` None: the defaults.

    Raises:
        DataError: a split without training or validation events, or fewer training windows than ``processes``
        (training ranks): no event long enough, so no optimizer step could be made.
    """
    windows = windows or WindowConfig()
    parts = split_events(events, config.split_seed)
    if not parts["train"] or not parts["val"]:
        raise DataError(
            f"the split (seed {config.split_seed}) leaves {len(parts['train'])} training and {len(parts['val'])} "
            "validation events; training needs both (more events, or another --split-seed)"
        )
    options = dict(
        hz=windows.hz,
        history_s=windows.history_s,
        horizon_s=windows.horizon_s,
        mode=windows.courtesy_mode,
        smooth=windows.smooth,
    )
    try:  # events too short for one window: no optimizer step could be made, which is an error, not a model
        train = make_windows(parts["train"], stride_s=windows.stride_s, **options)
        val = make_windows(parts["val"], stride_s=None, **options)
        val_strided = make_windows(parts["val"], stride_s=windows.stride_s, **options)
    except ValueError as error:
        raise DataError(f"training cannot start: {error} (training and validation events need one each)") from None
    if config.max_windows is not None and len(train) > config.max_windows:
        keep = torch.randperm(len(train), generator=torch.Generator().manual_seed(config.seed))[: config.max_windows]
        train = train.select(keep.sort().values)
    if len(train) < processes:  # a process without a window would make no optimizer step
        raise DataError(f"{len(train)} training windows for {processes} processes: each needs one at least")
    return train, val, val_strided


def _generator(*seeds: int) -> torch.Generator:
    """A CPU generator seeded by a fixed mix of ``seeds`` (same on every machine and run)."""
    value = 0
    for s in seeds:
        value = (value * 1_000_003 + int(s)) % (2**63 - 1)
    return torch.Generator().manual_seed(value)


def training_loss(
    model: torch.nn.Module,
    batch: WindowBatch,
    config: TrainConfig,
    generator: torch.Generator | None,
    windows: WindowConfig | None = None,
) -> LossTerms:
    """The loss the trainer optimises on one batch of B windows: :func:`~editfollower.training.losses.batch_loss` with
    every setting taken from ``config`` and the psi options from ``windows`` (None: the defaults); the one place
    that maps the one onto the other."""
    windows = windows or WindowConfig()
    return batch_loss(
        model,
        batch,
        alpha=config.alpha,
        request_range=config.request_range,
        extra_requests=config.extra_requests,
        generator=generator,
        mode=windows.courtesy_mode,
        smooth=windows.smooth,
        knob_weight=config.knob_weight,
        rank_weight=config.rank_weight,
        anchor=config.anchor,
        comfort_weight=config.comfort_weight,
        jerk_weight=config.jerk_weight,
        knob_safety_weight=config.knob_safety_weight,
    )


def _loss_sums(
    model: CarFollowingModel, windows: WindowBatch, run: RunConfig, batch_size: int = 1024
) -> tuple[dict[str, float], int]:
    """(sum over windows of each loss term, number of windows), without gradients.

    Validation asks for the same extra requests as training, drawn from a fixed seed, so the kept checkpoint is
    the best at following the knob as well as the recording (the same windows and requests every epoch).
    """
    model.eval()
    sums = dict.fromkeys(TERMS, 0.0)
    with torch.no_grad():
        for start in range(0, len(windows), batch_size):
            part = windows.select(slice(start, start + batch_size))
            generator = _generator(run.train.seed, -1, start)
            terms = training_loss(model, part, run.train, generator, run.windows).detached()
            for k in TERMS:
                sums[k] += terms[k] * len(part)
    return sums, len(windows)


def _read_baseline(config: TrainConfig, fingerprint: str) -> tuple[str, Any]:
    """Rank 0's read of the warm-start baseline: ``("ok", model)`` or ``("error", text)`` (as
    :func:`~editfollower.training.run_dir.open_run` answers)."""
    try:
        return "ok", load_baseline(str(config.warm_start), fingerprint)
    except EditFollowerError as error:
        return "error", str(error)


def validation_knob(
    model: CarFollowingModel,
    windows: WindowBatch,
    config: TrainConfig,
    comfort_reference: float | None = None,
    options: WindowConfig | None = None,
) -> dict[str, float]:
    """The controllability sweep of a conditioned model on ``windows`` (psi = each window's anchor request, the one
    ``config.anchor`` trains with, times each factor): its Spearman, wrong-way fraction, behaved ratio and knob
    shortfall, and its comfort shortfall (:func:`~editfollower.evaluation.knob.comfort_gap`, against
    ``comfort_reference``,
    a baseline's pooled RMS jerk on ``windows`` [m/s^3], where given); ``options``: the psi options (None: the
    defaults)."""
    metric = model.config.metric
    options = options or WindowConfig()
    mode, smooth = options.courtesy_mode, options.smooth
    base = request_anchor(model, windows, config.anchor, mode, smooth)
    summary = sweep(model, windows, base, metric, mode=mode, smooth=smooth)
    figures = summary.summary()
    return {
        "sweep_spearman": figures["sweep_spearman"],
        "wrong_way": figures["wrong_way_fraction"],
        "behaved_ratio": figures["behaved_ratio"],
        "knob_shortfall": knob_shortfall(figures, metric),
        "comfort_shortfall": comfort_gap(summary.factors, summary.rms_jerk_per_factor(), comfort_reference),
    }


#: How much a knob shortfall weighs against the validation loss in :func:`selection_score`.
SHORTFALL_WEIGHT = 10.0


def selection_score(val_loss: float, shortfall: float) -> float:
    """What the kept epoch minimises: the validation loss times ``1 + SHORTFALL_WEIGHT * shortfall`` (a knob
    missing its aims by 0.03 costs as much as 30 % more loss; the shortfall is 0 for baselines and
    ``selection="loss"``, which leaves the loss alone)."""
    return val_loss * (1.0 + SHORTFALL_WEIGHT * shortfall)


def _stop_reason(state: TrainState, config: TrainConfig) -> str | None:
    """Why no further epoch starts, or None; a function of state and config only, so equal on every rank."""
    if state.epoch >= config.epochs:
        return "epochs"
    if state.stale_epochs >= config.patience:
        return "patience"
    if config.budget_minutes is not None and state.epoch >= 1 and state.seconds >= 60.0 * config.budget_minutes:
        return "budget"  # after at least one epoch, so that a run always leaves a model
    return None


def _run_batches(
    model: torch.nn.Module,
    windows: WindowBatch,
    optimizer: torch.optim.Optimizer,
    run: RunConfig,
    epoch: int,
    where: tuple[int, int, torch.device],
    title: str,
    progress: bool,
    on_step: Callable[[int, int], None] | None,
) -> tuple[dict[str, float], int]:
    """One epoch's optimizer steps over this rank's share of ``windows``, in the epoch's shuffled order.

    ``where`` is (rank, world size, device). Returns the sum of each loss term over the steps, and the steps.
    """
    rank, world, device = where
    config = run.train
    order = torch.randperm(len(windows), generator=_generator(config.seed, epoch)).to(device)
    model.train()
    sums = dict.fromkeys(TERMS, 0.0)
    steps = 0
    bar = tqdm(
        range(math.ceil(len(windows) / config.batch_size)),
        desc=title,
        disable=not progress or rank != 0,
        leave=False,
        unit="batch",
    )
    for i in bar:
        index = shard(order[i * config.batch_size : (i + 1) * config.batch_size], rank, world)
        if len(index) == 0:  # fewer windows left than ranks: every rank skips it alike
            continue
        generator = _generator(config.seed, epoch, i, rank)
        terms = training_loss(model, windows.select(index), config, generator, run.windows)
        optimizer.zero_grad(set_to_none=True)
        terms.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        optimizer.step()
        for k, v in terms.detached().items():
            sums[k] += v
        steps += 1
        bar.set_postfix(
            loss=f"{sums['total'] / steps:.3g}",
            speed=f"{sums['speed'] / steps:.3g}",
            spacing=f"{sums['spacing'] / steps:.3g}",
            courtesy=f"{sums['courtesy'] / steps:.3g}",
        )
        if on_step is not None:
            on_step(epoch, i)
    bar.close()
    return sums, steps


def _epoch_means(
    sums: dict[str, float],
    steps: int,
    val_sums: dict[str, float],
    val_count: int,
    knob: dict[str, float],
    seconds: float,
    where: tuple[int, int, torch.device],
) -> tuple[dict[str, float], dict[str, float], dict[str, float], float]:
    """(training loss means, validation loss means, knob figures, epoch seconds [s]) of one epoch, agreed over
    ranks: the sums over every rank, rank 0's knob figures and clock; ``where`` is (rank, world size, device)."""
    rank, world, device = where
    # one reduction: training and validation sums over ranks, rank 0's clock; then rank 0's numbers everywhere
    agreed = agree(
        [sums[k] for k in TERMS]
        + [steps]
        + [val_sums[k] for k in TERMS]
        + [val_count]
        + [knob[k] if rank == 0 else 0.0 for k in VALIDATION_KNOB_FIGURES]
        + [seconds if rank == 0 else 0.0],
        world,
        device,
    )
    n = len(TERMS)
    train_mean = {k: agreed[j] / max(agreed[n], 1.0) for j, k in enumerate(TERMS)}
    val = {k: agreed[n + 1 + j] / max(agreed[2 * n + 1], 1.0) for j, k in enumerate(TERMS)}
    knob = dict(zip(VALIDATION_KNOB_FIGURES, agreed[2 * n + 2 : 2 * n + 2 + len(VALIDATION_KNOB_FIGURES)], strict=True))
    return train_mean, val, knob, agreed[-1]


def _save_epoch(
    out: Path,
    core: CarFollowingModel,
    optimizer: torch.optim.Optimizer,
    state: TrainState,
    run: RunConfig,
    meta: dict[str, Any],
    extra: dict[str, Any],
    improved: bool,
) -> None:
    """Rank 0's files after an epoch: ``model.pt`` when it improved, then ``last.pt``, then ``log.csv``.

    The order matters: model.pt before last.pt, so a last.pt never points at a best epoch model.pt lacks.
    """
    if improved:
        save_checkpoint(out / "model.pt", checkpoint_payload(core, run, meta["fingerprint"], extra))
    resume_state = {"meta": meta, "optimizer": optimizer.state_dict(), "state": dataclasses.asdict(state)}
    save_checkpoint(
        out / "last.pt",
        checkpoint_payload(core, run, meta["fingerprint"], {**extra, "resume": resume_state}),
    )
    write_log(out / "log.csv", state.log)


def _epoch_line(name: str, row: dict[str, float], val: dict[str, float], knob: dict[str, float] | None) -> str:
    """The progress line of a finished epoch (``*``: the kept one so far); ``knob`` None where no sweep ran."""
    text = (
        f"{name} epoch {row['epoch']}: train {row['train_total']:.4g} "
        f"val {val['total']:.4g} (speed {val['speed']:.3g}, spacing {val['spacing']:.3g}, "
        f"courtesy {val['courtesy']:.3g})"
    )
    if knob is not None:
        text += (
            f" knob: Spearman {knob['sweep_spearman']:.2f}, wrong {knob['wrong_way']:.0%}, "
            f"ratio {knob['behaved_ratio']:.2f}"
        )
    return text + (" *" if row["best"] else "")


def _start_run(
    out: Path,
    resume: tuple[bool, bool],
    meta: dict[str, Any],
    model: CarFollowingModel,
    optimizer: torch.optim.Optimizer,
    config: TrainConfig,
    where: tuple[int, int, torch.device],
    sweep_windows: WindowBatch,
) -> TrainState:
    """Open the run directory (rank 0 decides, every rank follows): a fresh run (warm-started from the baseline
    if ``config.warm_start``, whose RMS jerk on ``sweep_windows`` becomes the state's comfort reference) or the
    state of ``last.pt`` loaded into ``model`` and ``optimizer``."""
    rank, world, device = where
    status, saved = open_run(out, resume[0], meta, overwrite=resume[1]) if rank == 0 else (None, None)
    status, saved = broadcast_object((status, saved), world)
    if status == "error":
        raise EditFollowerError(saved)
    state = TrainState()
    if status == "resume":
        model.load_state_dict(saved["state_dict"])
        optimizer.load_state_dict(saved["optimizer"])  # moves Adam's moments to the parameters' device
        state = TrainState(**saved["state"])
    del saved
    if config.warm_start is not None and status == "fresh":
        read, baseline = _read_baseline(config, meta["fingerprint"]) if rank == 0 else (None, None)
        read, baseline = broadcast_object((read, baseline), world)
        if read == "error":
            raise EditFollowerError(baseline)
        if rank == 0:
            state.comfort_reference = baseline_rms_jerk(baseline, sweep_windows)
        warm_start(model, baseline.to(device))
        del baseline
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(out)
        if status == "fresh":
            clear_run(out)  # overwrite: the old run's files go before the new run writes any
        if status == "resume":
            write_log(out / "log.csv", state.log)  # a kill between last.pt and log.csv left the log behind
    state.world_size = world
    return state


def _record_epoch(
    state: TrainState,
    train_mean: dict[str, float],
    val: dict[str, float],
    knob: dict[str, float],
    shortfall: float,
    seconds: float,
) -> tuple[dict[str, Any], bool]:
    """Log the finished epoch in ``state`` and move the kept epoch if this one scores better: the lowest
    validation loss, inflated by the knob's shortfall from its aims. Returns (log row, improved)."""
    epoch = state.epoch
    improved = selection_score(val["total"], shortfall) < selection_score(state.best_val, state.best_shortfall)
    row = {
        "epoch": epoch + 1,
        **{f"train_{k}": train_mean[k] for k in TERMS},
        **{f"val_{k}": val[k] for k in ("total", "speed", "spacing", "courtesy", "courtesy_extra", "knob")},
        **{f"val_{k}": knob[k] for k in VALIDATION_KNOB_FIGURES},
        "seconds": seconds,
        "best": int(improved),
    }
    state.log.append(row)
    state.epoch = epoch + 1
    state.seconds += seconds
    if improved:
        state.best_val, state.best_epoch, state.stale_epochs = val["total"], epoch + 1, 0
        state.best_shortfall = shortfall
    else:
        state.stale_epochs += 1
    return row, improved


def _finish_epoch(
    out: Path,
    core: CarFollowingModel,
    optimizer: torch.optim.Optimizer,
    state: TrainState,
    run: RunConfig,
    meta: dict[str, Any],
    means: tuple[dict[str, float], dict[str, float], dict[str, float], float],
    how: tuple[int, bool, bool],
) -> None:
    """Refuse a diverged epoch, record it in ``state`` and (rank 0) write its files and progress line; ``means``:
    :func:`_epoch_means`' answer, ``how``: (rank, whether the knob was checked, progress)."""
    train_mean, val, knob, seconds = means
    rank, check_knob, progress = how
    epoch = state.epoch
    shortfall = knob["knob_shortfall"] + knob["comfort_shortfall"] if check_knob else 0.0
    if not (math.isfinite(train_mean["total"]) and math.isfinite(val["total"])):
        raise EditFollowerError(
            f"training diverged in epoch {epoch + 1} (training loss {train_mean['total']}, validation loss "
            f"{val['total']}); {out / 'last.pt'} still holds epoch {state.epoch}. Lower --lr or the gradient clip"
        )
    row, improved = _record_epoch(state, train_mean, val, knob, shortfall, seconds)
    if rank == 0:
        extra = {"best_epoch": state.best_epoch, "val": val}
        _save_epoch(out, core, optimizer, state, run, meta, extra, improved)
        if progress:
            tqdm.write(_epoch_line(run.model.display_name, row, val, knob if check_knob else None))


def train(
    run: RunConfig,
    events: Sequence[Event],
    out: str | Path,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    on_step: Callable[[int, int], None] | None = None,
) -> TrainResult:
    """Train the model of ``run`` on the training split of ``events``; files go to ``out``.

    Args:
        run: the architecture (``Edit_`` models need ``conditioned=True`` and a metric), the training settings
            and the windows.
        events: every event; the grouped split (``run.train.split_seed``) picks training and validation ones.
        out: run directory (its ``config.toml`` records ``run``); a run there is refused unless resumed or overwritten.
        resume, overwrite: continue from ``out/last.pt`` (refused if made with another config or other data);
            train afresh over a run in ``out`` (its files removed first; with ``resume``: one without last.pt).
        progress: show a progress bar with the running losses (rank 0 only).
        on_step: called as ``on_step(epoch, batch)`` (0-based) after every optimizer step; for tests and
            monitoring, it must not touch torch's random state.

    Raises:
        EditFollowerError: a missing CUDA device, a run directory in use, a resume that does not match, a NaN loss.
    """
    model_config, config = run.model, run.train
    out = Path(out)
    rank, world, device = init_distributed(resolve_device(config.device))
    torch.manual_seed(config.seed)
    train_windows, val_windows, sweep_windows = prepare_windows(events, config, run.windows, world)
    fingerprint = dataset_fingerprint(events)
    normalization = Normalization.fit(train_windows, run.windows.courtesy_mode, run.windows.smooth)
    model = build_model(model_config, normalization).to(device)
    optimizer = torch.optim.Adam(model.parameter_groups(config.lr))
    meta = {"run_config": run.to_dict(), "fingerprint": fingerprint}

    state = _start_run(out, (resume, overwrite), meta, model, optimizer, config, (rank, world, device), sweep_windows)
    if rank == 0:
        write_run_config(out / CONFIG_FILE, run)
    if config.knob_only and model_config.conditioned:
        train_knob_only(model)

    core = model
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )
    train_windows, val_windows, sweep_windows = (w.to(device) for w in (train_windows, val_windows, sweep_windows))
    val_share = val_windows.select(torch.arange(rank, len(val_windows), world, device=device))
    check_knob = config.selection == "knob" and model_config.conditioned
    while (stop := _stop_reason(state, config)) is None:
        epoch = state.epoch
        epoch_start = time.perf_counter()
        torch.manual_seed(config.seed * 100_003 + epoch)  # dropout and anything else drawing from torch's RNG
        title = f"{model_config.display_name} epoch {epoch + 1}/{config.epochs}"
        sums, steps = _run_batches(
            model, train_windows, optimizer, run, epoch, (rank, world, device), title, progress, on_step
        )
        val_sums, val_count = _loss_sums(core, val_share, run)
        knob = dict.fromkeys(VALIDATION_KNOB_FIGURES, math.nan)
        if check_knob and rank == 0:  # every strided validation window at once; rank 0's figures decide for all
            knob = validation_knob(core, sweep_windows, config, state.comfort_reference, run.windows)
        means = _epoch_means(
            sums, steps, val_sums, val_count, knob, time.perf_counter() - epoch_start, (rank, world, device)
        )
        _finish_epoch(out, core, optimizer, state, run, meta, means, (rank, check_knob, progress))
    if world > 1:
        dist.barrier()  # when train() returns on any rank, rank 0's files are complete
    return TrainResult(
        out=out,
        checkpoint=out / "model.pt",
        best_epoch=state.best_epoch,
        best_val=state.best_val,
        epochs_run=state.epoch,
        best_shortfall=state.best_shortfall if check_knob else 0.0,
        seconds=state.seconds,
        stop_reason=stop,
        model=core,
    )
