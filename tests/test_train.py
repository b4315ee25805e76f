"""The trainer's guarantees: same seed same numbers, resume after SIGKILL, refusals, budget, torchrun with DDP,
and the wiring of every model (overfitting a handful of windows, IDM parameter recovery, shapes and masks)."""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import torch.distributed as dist

from editfollower.config import load_run_config
from editfollower.core.errors import EditFollowerError
from editfollower.core.physics import IDMParams, Rollout, idm_acceleration, mean_square_jerk, rollout
from editfollower.data.windows import Normalization, WindowBatch, make_windows
from editfollower.evaluation.knob import comfort_gap, knob_shortfall
from editfollower.models import MODELS, ModelConfig, build_model
from editfollower.models.checkpoint import dataset_fingerprint, load_checkpoint, read_payload
from editfollower.presets import read_toml
from editfollower.training.distributed import shard
from editfollower.training.losses import (
    LossTerms,
    batch_loss,
    direction_hinge,
    jerk_excess,
    knob_safety,
    late_braking,
    masked_mse,
    psi_requests,
    request_anchor,
)
from editfollower.training.run_dir import CONFIG_FILE, RUN_FILES
from editfollower.training.train import SHORTFALL_WEIGHT, TrainConfig, resolve_device, train
from tests.ddp_worker import tiny_config, tiny_events, tiny_model, tiny_run
from tests.helpers import make_event

REPO = Path(__file__).resolve().parents[1]
WORKER = REPO / "tests" / "ddp_worker.py"
DROPOUT = 0.2  # the resume and determinism runs use dropout, so torch's global RNG must be restored too


def read_log(path: Path) -> list[dict[str, str]]:
    """log.csv rows without the wall-time column (the one column that is not reproducible)."""
    with open(path, newline="") as handle:
        return [{k: v for k, v in row.items() if k != "seconds"} for row in csv.DictReader(handle)]


def weights(path: Path) -> dict[str, torch.Tensor]:
    return read_payload(path)["state_dict"]


def assert_same_weights(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def assert_same_run(a: Path, b: Path) -> None:
    """Two run directories hold the same log, final weights and best checkpoint, bit for bit."""
    assert read_log(a / "log.csv") == read_log(b / "log.csv")
    assert_same_weights(weights(a / "last.pt"), weights(b / "last.pt"))
    assert_same_weights(weights(a / "model.pt"), weights(b / "model.pt"))
    assert read_payload(a / "model.pt")["extra"]["best_epoch"] == read_payload(b / "model.pt")["extra"]["best_epoch"]


@pytest.fixture(scope="module")
def events():
    return tiny_events()


@pytest.fixture(scope="module")
def reference(tmp_path_factory, events):
    """An uninterrupted tiny Edit_LSTM run (the one the worker script trains)."""
    out = tmp_path_factory.mktemp("reference") / "run"
    result = train(tiny_run(tiny_model(edit=True, dropout=DROPOUT), tiny_config()), events, out, progress=False)
    return out, result


def test_comfort_gap_is_the_jerkiest_factors_excess_over_one_and_a_half_times_factor_one():
    factors = (0.5, 1.0, 1.5)
    assert comfort_gap(factors, (0.3, 0.2, 0.3)) == 0.0  # exactly 1.5x
    assert comfort_gap(factors, (0.6, 0.2, 0.45)) == pytest.approx(0.6 / 0.3 - 1.0)
    assert comfort_gap(factors, (float("nan"), 0.2, 0.36)) == pytest.approx(0.2)  # NaN factors left out
    assert comfort_gap(factors, (0.6, float("nan"), 0.45)) == 0.0  # nothing to judge against
    assert comfort_gap((0.5, 1.5), (0.6, 0.45)) == 0.0  # no factor 1 in the sweep


def test_comfort_gap_judges_against_the_baseline_where_given_and_always_against_the_absolute_bound():
    factors = (0.5, 1.0, 1.5)
    jerky = (3.0, 2.4, 2.0)  # within 1.5x its own factor 1, but twice a 1.0 m/s^3 baseline and over 2.5 m/s^3
    assert comfort_gap(factors, jerky, reference=1.0) == pytest.approx(3.0 / 1.5 - 1.0)
    assert comfort_gap(factors, jerky) == pytest.approx(3.0 / 2.5 - 1.0)  # the ISO 15622 bound alone
    assert comfort_gap(factors, (0.6, 0.2, 0.45), reference=0.5) == 0.0  # the baseline's allowance, not factor 1's
    assert comfort_gap(factors, (3.0, float("nan"), 2.0)) == pytest.approx(0.2)  # the bound needs no factor 1


def test_knob_shortfall_known_numbers():
    aims_met = {"sweep_spearman": 0.95, "wrong_way_fraction": 0.0, "behaved_ratio": 2.0}
    assert knob_shortfall(aims_met) == 0.0
    missed = {"sweep_spearman": 0.7, "wrong_way_fraction": 0.25, "behaved_ratio": 1.2}
    assert knob_shortfall(missed) == pytest.approx(0.2 + 0.2 + 0.2)
    flat = {"sweep_spearman": math.nan, "wrong_way_fraction": math.nan, "behaved_ratio": 1.0}
    assert knob_shortfall(flat) == pytest.approx(1.0 + 1.0 + 1.0 / 3.0)


def test_loss_selection_keeps_the_lowest_validation_loss_and_baselines_never_sweep(events, tmp_path):
    config = dataclasses.replace(tiny_config(), selection="loss")
    result = train(tiny_run(tiny_model(edit=True, dropout=DROPOUT), config), events, tmp_path / "edit", progress=False)
    rows = read_log(tmp_path / "edit" / "log.csv")
    assert int(min(rows, key=lambda r: float(r["val_total"]))["epoch"]) == result.best_epoch
    assert all(math.isnan(float(r["val_knob_shortfall"])) for r in rows)
    baseline = train(
        tiny_run(tiny_model(edit=False, dropout=DROPOUT), tiny_config()), events, tmp_path / "base", progress=False
    )
    rows = read_log(tmp_path / "base" / "log.csv")
    assert int(min(rows, key=lambda r: float(r["val_total"]))["epoch"]) == baseline.best_epoch
    assert all(math.isnan(float(r["val_sweep_spearman"])) for r in rows)


def test_unknown_selection_is_refused(events, tmp_path):
    with pytest.raises(EditFollowerError, match=r"selection \(--selection\): unknown selection 'newest'"):
        config = dataclasses.replace(tiny_config(), selection="newest")  # refused as the config is built
        train(tiny_run(tiny_model(edit=True), config), events, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


def test_reference_run_writes_its_files(reference, events):
    out, result = reference
    assert result.epochs_run == 4 and result.stop_reason == "epochs"
    rows = read_log(out / "log.csv")
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3, 4]
    # the kept epoch has the lowest validation loss times (1 + 10 x the knob's and the comfort's shortfalls on the
    # validation sweep), and model.pt holds it
    shortfall = lambda r: float(r["val_knob_shortfall"]) + float(r["val_comfort_shortfall"])  # noqa: E731
    assert all(math.isfinite(shortfall(r)) for r in rows)
    best = min(rows, key=lambda r: float(r["val_total"]) * (1 + SHORTFALL_WEIGHT * shortfall(r)))
    assert int(best["epoch"]) == result.best_epoch
    assert float(best["val_total"]) == pytest.approx(result.best_val, rel=1e-12)
    assert result.best_shortfall == pytest.approx(shortfall(best), rel=1e-12)
    assert sum(int(r["best"]) for r in rows) >= 1
    checkpoint = load_checkpoint(result.checkpoint)
    assert checkpoint.config == tiny_model(edit=True, dropout=DROPOUT)
    assert checkpoint.run_config.train == tiny_config()
    assert checkpoint.fingerprint == dataset_fingerprint(events)
    assert checkpoint.extra["best_epoch"] == result.best_epoch
    assert sorted(p.name for p in out.iterdir()) == sorted((*RUN_FILES, CONFIG_FILE))  # no temporary file left
    # config.toml is the resolved configuration, and reads back to it exactly
    assert load_run_config({"run_config": read_toml(out / CONFIG_FILE)}) == checkpoint.run_config


def test_same_seed_same_numbers(reference, events, tmp_path):
    out, _ = reference
    again = train(
        tiny_run(tiny_model(edit=True, dropout=DROPOUT), tiny_config()), events, tmp_path / "again", progress=False
    )
    assert again.best_val == reference[1].best_val
    assert_same_run(out, tmp_path / "again")
    train(
        tiny_run(tiny_model(edit=True, dropout=DROPOUT), tiny_config(seed=4)),
        events,
        tmp_path / "other",
        progress=False,
    )
    assert read_log(tmp_path / "other" / "log.csv") != read_log(out / "log.csv")


def test_resume_after_sigkill_mid_epoch_matches_uninterrupted_run(reference, events, tmp_path):
    out = tmp_path / "run"
    marker = Path(f"{out}.hanging")
    stderr = tmp_path / "stderr.txt"
    command = [sys.executable, str(WORKER), str(out), "--edit", "--dropout", str(DROPOUT), "--hang-at", "2"]
    with open(stderr, "w") as err:
        child = subprocess.Popen(command, cwd=REPO, stdout=subprocess.DEVNULL, stderr=err)
        try:
            deadline = time.monotonic() + 120
            while not marker.exists():  # the child writes it in epoch 3, after two of its four steps
                if child.poll() is not None:
                    pytest.fail(
                        f"the child run ended ({child.returncode}) before epoch 3: {stderr.read_text()[-2000:]}"
                    )
                if time.monotonic() > deadline:
                    pytest.fail("the child run did not reach epoch 3 within 120 s")
                time.sleep(0.02)
            os.kill(child.pid, signal.SIGKILL)
            assert child.wait(timeout=30) == -signal.SIGKILL
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
    # killed mid-epoch 3: last.pt and the log hold two finished epochs
    assert read_payload(out / "last.pt")["extra"]["resume"]["state"]["epoch"] == 2
    assert len(read_log(out / "log.csv")) == 2
    result = train(
        tiny_run(tiny_model(edit=True, dropout=DROPOUT), tiny_config()), events, out, resume=True, progress=False
    )
    expected = reference[1]
    assert (result.best_epoch, result.best_val, result.epochs_run) == (
        expected.best_epoch,
        expected.best_val,
        expected.epochs_run,
    )
    assert_same_run(reference[0], out)


def _snapshot(out: Path) -> dict[str, bytes]:
    return {name: (out / name).read_bytes() for name in RUN_FILES}


def test_resume_refuses_another_config_or_other_data(reference, events, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(reference[0], out)
    before = _snapshot(out)
    model, config = tiny_model(edit=True, dropout=DROPOUT), tiny_config()
    with pytest.raises(EditFollowerError, match="already holds a training run"):
        train(tiny_run(model, config), events, out, progress=False)
    with pytest.raises(EditFollowerError, match=r"last\.pt: cannot resume.*lr: 0\.01 there, 0\.005 here"):
        train(tiny_run(model, tiny_config(lr=5e-3)), events, out, resume=True, progress=False)
    with pytest.raises(EditFollowerError, match=r"another model config \(hidden: 8 there, 16 here\)"):
        train(tiny_run(dataclasses.replace(model, hidden=16), config), events, out, resume=True, progress=False)
    changed = [*events[:-1], make_event(events[-1].event_id, n=80, recording="rec23", follower="23", seed=99)]
    with pytest.raises(EditFollowerError, match="other events"):
        train(tiny_run(model, config), changed, out, resume=True, progress=False)
    assert _snapshot(out) == before  # a refusal touches nothing
    (out / "last.pt").write_bytes(b"\0" * 100)
    with pytest.raises(EditFollowerError, match=r"last\.pt.*not a torch zip archive"):
        train(tiny_run(model, config), events, out, resume=True, progress=False)


def test_resume_of_a_finished_run_changes_nothing_and_can_extend_it(reference, events, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(reference[0], out)
    (out / ".last.pt.abc123.tmp.pt").write_bytes(b"half a checkpoint from a killed write")
    before = _snapshot(out)
    model = tiny_model(edit=True, dropout=DROPOUT)
    result = train(tiny_run(model, tiny_config()), events, out, resume=True, progress=False)
    assert (result.epochs_run, result.best_val, result.stop_reason) == (4, reference[1].best_val, "epochs")
    assert _snapshot(out) == before
    assert not (out / ".last.pt.abc123.tmp.pt").exists()
    # the stopping rules may change on resume: two more epochs continue the same run
    longer = train(tiny_run(model, tiny_config(epochs=6)), events, out, resume=True, progress=False)
    rows = read_log(out / "log.csv")
    assert longer.epochs_run == 6 and len(rows) == 6
    assert rows[:4] == read_log(reference[0] / "log.csv")


def test_budget_is_kept_across_resumes(events, tmp_path):
    model, out = tiny_model(edit=False), tmp_path / "run"
    first = train(tiny_run(model, tiny_config(budget_minutes=1e-9)), events, out, progress=False)
    assert (first.epochs_run, first.stop_reason) == (1, "budget")
    # the time already spent is in last.pt: a resume under the same budget starts no epoch
    again = train(tiny_run(model, tiny_config(budget_minutes=1e-9)), events, out, resume=True, progress=False)
    assert (again.epochs_run, again.stop_reason) == (1, "budget")
    assert again.seconds == first.seconds > 0
    rest = train(tiny_run(model, tiny_config()), events, out, resume=True, progress=False)
    assert (rest.epochs_run, rest.stop_reason) == (4, "epochs")
    assert len(read_log(out / "log.csv")) == 4


def test_early_stopping_after_patience(events, tmp_path, monkeypatch):
    # a validation loss that never improves after epoch 1 stops the run after `patience` more epochs
    import editfollower.training.train as train_module

    real = train_module._loss_sums
    calls = []

    def worse_each_epoch(*args, **kwargs):
        sums, n = real(*args, **kwargs)
        calls.append(1)
        return {k: v + len(calls) * n for k, v in sums.items()}, n

    monkeypatch.setattr(train_module, "_loss_sums", worse_each_epoch)
    result = train(
        tiny_run(tiny_model(edit=False), tiny_config(epochs=10, patience=2)), events, tmp_path / "run", progress=False
    )
    assert (result.epochs_run, result.best_epoch, result.stop_reason) == (3, 1, "patience")
    assert [r["best"] for r in read_log(tmp_path / "run" / "log.csv")] == ["1", "0", "0"]


def test_a_nan_loss_stops_with_a_clear_error_and_writes_nothing(events, tmp_path, monkeypatch):
    import editfollower.training.train as train_module

    def nan_loss(*args, **kwargs) -> LossTerms:
        terms = batch_loss(*args, **kwargs)
        return dataclasses.replace(terms, total=terms.total * float("nan"))

    monkeypatch.setattr(train_module, "batch_loss", nan_loss)
    with pytest.raises(EditFollowerError, match="diverged in epoch 1"):
        train(tiny_run(tiny_model(edit=False), tiny_config()), events, tmp_path / "run", progress=False)
    assert not any((tmp_path / "run" / name).exists() for name in RUN_FILES)


def test_cuda_is_refused_clearly_without_a_gpu(events, tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(EditFollowerError, match="--device cuda asked for, but torch .* sees no CUDA device"):
        train(tiny_run(tiny_model(edit=False), tiny_config(device="cuda")), events, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()
    with pytest.raises(EditFollowerError, match="not supported"):
        resolve_device("meta")
    with pytest.raises(EditFollowerError, match="unknown device 'banana'"):
        resolve_device("banana")
    assert resolve_device("cpu") == torch.device("cpu")


def test_shard_gives_every_rank_an_equal_disjoint_share():
    index = torch.arange(10, 17)  # 7 windows, 2 ranks: the 7th is dropped so both take 3
    shares = [shard(index, rank, 2) for rank in range(2)]
    assert [s.tolist() for s in shares] == [[10, 12, 14], [11, 13, 15]]
    assert shard(index, 0, 1).tolist() == index.tolist()
    assert [len(shard(index[:1], r, 2)) for r in range(2)] == [0, 0]  # fewer windows than ranks: all skip


@pytest.mark.skipif(
    not (dist.is_available() and dist.is_gloo_available()), reason="this torch build has no torch.distributed gloo"
)
def test_torchrun_two_cpu_ranks_end_with_identical_weights(events, tmp_path):
    out, ranks = tmp_path / "run", tmp_path / "ranks"
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    command += [str(WORKER), str(out), "--model", "lstm", "--ranks", str(ranks)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(name, None)
    try:
        done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=180)
    except subprocess.TimeoutExpired:
        pytest.fail("torchrun with 2 CPU ranks did not finish within 180 s")
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    rank0, rank1 = (torch.load(ranks / f"rank{r}.pt", weights_only=True) for r in range(2))
    assert_same_weights(rank0["state_dict"], rank1["state_dict"])
    for key in ("best_epoch", "best_val", "epochs_run", "stop_reason"):  # the same decisions on both ranks
        assert rank0[key] == rank1[key], key
    # rank 0 wrote the run directory, with the final weights in last.pt
    assert_same_weights(weights(out / "last.pt"), rank0["state_dict"])
    assert load_checkpoint(out / "model.pt").extra["best_epoch"] == rank0["best_epoch"]
    assert len(read_log(out / "log.csv")) == 4
    # equal shares and averaged gradients: the same training as one process on the whole batch, up to rounding
    single = train(tiny_run(tiny_model("lstm", edit=False), tiny_config()), events, tmp_path / "single", progress=False)
    for key, value in single.model.state_dict().items():
        torch.testing.assert_close(rank0["state_dict"][key], value, atol=1e-5, rtol=1e-4)
    assert single.best_epoch == rank0["best_epoch"]


# ---- wiring of every model -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fhwa_windows():
    """Eight real FHWA windows: 1 s history, 3 s horizon."""
    from editfollower.bundled import bundled
    from editfollower.data import load_events

    events = load_events("fhwa", bundled("fhwa").path, progress=False)
    return make_windows(events[:8], history_s=1.0, horizon_s=3.0, stride_s=None)


class ConstantSpeed:
    """The trivial policy (zero acceleration): the yardstick an overfitted model must beat by far."""

    def begin(self, history, psi):
        return None

    def step(self, state, observation):
        return torch.zeros(observation.shape[0]), state


def overfit(
    model: torch.nn.Module, windows: WindowBatch, steps: int, alpha: float, extra: int, anchor: str = "recorded"
) -> list[dict]:
    """Adam (lr 1e-2, IDM heads 1e-1) on the same windows ``steps`` times; the loss terms before each step and
    after the last. ``anchor="recorded"`` by default: the bounds below were set on the paper's recipe."""
    optimizer = torch.optim.Adam(model.parameter_groups(1e-2))
    generator = torch.Generator().manual_seed(0)
    history = []
    loss = lambda: batch_loss(  # noqa: E731
        model, windows, alpha=alpha, extra_requests=extra, generator=generator, anchor=anchor
    )
    for _ in range(steps):
        terms = loss()
        history.append(terms.detached())
        optimizer.zero_grad()
        terms.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
    with torch.no_grad():
        history.append(loss().detached())
    return history


# (model, Edit_, steps, bound on the final speed + spacing loss as a fraction of constant speed's). Measured on
# this machine: lstm 0.006, transformer 0.013, lstm_idm 0.05, Edit_lstm_idm 0.016; a global IDM fitted to the
# same windows reaches 0.77 and constant speed 1 (1.38 m^2 + (m/s)^2), so a model that ignores its history or
# whose gradients do not reach a part fails.
OVERFIT = [("lstm", False, 60, 0.05), ("transformer", False, 60, 0.05), ("lstm_idm", False, 120, 0.2)]
OVERFIT += [("lstm_idm", True, 60, 0.1)]


@pytest.mark.parametrize(("name", "edit", "steps", "bound"), OVERFIT)
def test_overfitting_a_handful_of_windows_drives_the_loss_near_zero(fhwa_windows, name, edit, steps, bound):
    torch.manual_seed(0)
    windows = fhwa_windows
    trivial = rollout(ConstantSpeed(), windows.history, windows.leader_speed, windows.dt)
    speed, gap, mask = windows.speed, windows.gap, windows.mask
    reference = float(masked_mse(trivial.speed, speed, mask) + masked_mse(trivial.gap, gap, mask))
    hidden = 8 if name == "transformer" else 16
    config = ModelConfig(name, conditioned=edit, metric="speed" if edit else None, hidden=hidden, heads=2)
    history = overfit(build_model(config, Normalization.fit(windows)), windows, steps, alpha=0.0, extra=0)
    first, final = (h["speed"] + h["spacing"] for h in (history[0], history[-1]))
    assert final < bound * reference, (final, reference)
    assert final < 0.05 * first, (final, first)


def test_training_at_various_psi_fits_the_courtesy_terms_too(fhwa_windows):
    # Edit_lstm with the full loss, recorded and extra requests (measured: total 4.8 -> 0.29, extra-request
    # courtesy 0.82 -> 0.07): the gradient reaches the policy through the behaved psi of the rollout
    torch.manual_seed(0)
    config = ModelConfig("lstm", conditioned=True, metric="speed", hidden=16)
    model = build_model(config, Normalization.fit(fhwa_windows))
    history = overfit(model, fhwa_windows, 60, alpha=1.0, extra=1)
    assert history[-1]["total"] < 0.2 * history[0]["total"]
    assert history[-1]["courtesy"] < 0.2 * history[0]["courtesy"]
    assert history[-1]["courtesy_extra"] < 0.3 * history[0]["courtesy_extra"]


@pytest.mark.parametrize("init_seed", [0, 1])
def test_leak_free_training_fits_the_recording_at_factor_one_and_the_knob_around_it(fhwa_windows, init_seed):
    """Edit_lstm with anchor="history", 60 Adam steps on fixed requests (four per window). The factor-1 trajectory
    loss alone fits the recording (measured over four initialisations: 0.9-3.3 -> 0.01); with the knob term and
    the hinge (no courtesy MSE in the total) the knob term falls too (0.11-0.26 -> 0.02-0.03). Fixed requests:
    on random ones the knob term jumps by 2-5x from step to step, and where a run stands at a given step then
    depends on the CPU's float rounding."""

    def fit(knob_weight: float) -> tuple[dict, dict]:
        torch.manual_seed(init_seed)
        config = ModelConfig("lstm", conditioned=True, metric="speed", hidden=16)
        model = build_model(config, Normalization.fit(fhwa_windows))
        optimizer = torch.optim.Adam(model.parameter_groups(1e-2))
        options = dict(alpha=1.0, knob_weight=knob_weight, rank_weight=knob_weight, anchor="history")
        loss = lambda: batch_loss(  # noqa: E731
            model, fhwa_windows, extra_requests=4, generator=torch.Generator().manual_seed(123), **options
        )
        first = loss().detached()
        for _ in range(60):
            terms = loss()
            optimizer.zero_grad()
            terms.total.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optimizer.step()
        return first, loss().detached()

    first, last = fit(knob_weight=0.0)
    assert last["speed"] + last["spacing"] < 0.1 * (first["speed"] + first["spacing"])
    first, last = fit(knob_weight=10.0)
    assert last["knob"] < 0.4 * first["knob"]


TRUE_IDM = {"v0": 25.0, "T": 1.2, "a": 1.6, "b": 2.2, "delta": 4.0, "s0": 3.0}


class KnownIDM:
    """An IDM driver with fixed parameters (the data generator of the IDM test)."""

    def __init__(self, params: IDMParams) -> None:
        self.params = params

    def begin(self, history, psi):
        return None

    def step(self, state, observation):
        gap, v_leader, v = observation[:, 0], observation[:, 1], observation[:, 2]
        return idm_acceleration(gap, v, v_leader, self.params), state


def idm_windows(b: int = 32, history: int = 10, horizon: int = 40, dt: float = 0.1) -> WindowBatch:
    """Windows driven by :data:`TRUE_IDM` behind sine-wave leaders, from off-equilibrium starts."""
    g = torch.Generator().manual_seed(0)
    n = history + horizon
    t = torch.arange(n + 1) * dt
    rand = lambda *shape: torch.rand(*shape, generator=g)  # noqa: E731
    amplitude, frequency = 2 + 4 * rand(b, 1), 0.3 + 0.5 * rand(b, 1)  # [m/s], [rad/s]
    phase, mean = 6.28 * rand(b, 1), 3 + 19 * rand(b, 1)  # [rad], [m/s]; slow leaders show s0, fast ones v0
    amplitude = torch.minimum(amplitude, 0.8 * mean)
    v_leader = mean + amplitude * torch.sin(frequency * t + phase)  # (b, n + 1) [m/s]
    v = v_leader[:, 0] + 3 * (2 * rand(b) - 1)
    start = torch.stack([10 + 30 * rand(b), v_leader[:, 0], v, v_leader[:, 0] - v], -1)[:, None]  # (b, 1, 4)
    params = IDMParams(**{k: torch.tensor(x) for k, x in TRUE_IDM.items()})
    with torch.no_grad():
        sim = rollout(KnownIDM(params), start, v_leader[:, 1:], dt)
    state = torch.stack([sim.gap, v_leader[:, 1:], sim.speed, v_leader[:, 1:] - sim.speed], -1)  # (b, n, 4)
    return WindowBatch(
        history=state[:, :history],
        leader_speed=v_leader[:, 1 + history :],
        speed=sim.speed[:, history:],
        gap=sim.gap[:, history:],
        mask=torch.ones(b, horizon, dtype=torch.bool),
        psi={},
        event_index=torch.arange(b),
        start=torch.zeros(b, dtype=torch.long),
        dt=dt,
    )


def test_idm_fit_recovers_the_parameters_that_made_the_data():
    windows = idm_windows()
    model = build_model(ModelConfig("idm"), Normalization.fit(windows))
    history = overfit(model, windows, 160, alpha=0.0, extra=0)
    # measured: loss 1.09 -> 1e-6, every parameter within 0.7 % (from 10-40 % off); within 2 % for data seeds 0-4
    assert history[-1]["total"] < 1e-3 * history[0]["total"]
    fitted = model.describe()
    for name, value in TRUE_IDM.items():
        assert fitted[name] == pytest.approx(value, rel=0.03), name


ALL_MODELS = [(name, False) for name in MODELS] + [(name, True) for name in MODELS if name != "idm"]


@pytest.mark.parametrize(("name", "edit"), ALL_MODELS)
def test_shapes_and_every_parameter_gets_a_gradient(fhwa_windows, name, edit):
    windows = fhwa_windows.select(slice(0, 3))
    config = ModelConfig(name, conditioned=edit, metric="jerk" if edit else None, hidden=8, heads=2)
    model = build_model(config, Normalization.fit(fhwa_windows))
    torch.manual_seed(0)
    with torch.no_grad():  # lstm_idm's per-step corrections start at 0, and pass the cell no gradient until they move
        for p in model.parameters():
            if not p.any():
                p.add_(0.01 * torch.randn_like(p))
    out = model(windows.history, windows.leader_speed, windows.dt, windows.psi["jerk"] if edit else None)
    for tensor in (out.speed, out.gap, out.acceleration, out.command):
        assert tensor.shape == windows.speed.shape == (3, 30)
    terms = batch_loss(model, windows, alpha=1.0, extra_requests=2, generator=torch.Generator().manual_seed(0))
    assert all(getattr(terms, k).shape == () for k in ("total", "speed", "spacing", "courtesy", "safety"))
    terms.total.backward()
    # DistributedDataParallel refuses a parameter that takes no part in the loss: none may be left out
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing, missing


def test_a_masked_horizon_does_not_change_the_loss_of_its_valid_part():
    # events 3 s long: 1 s history, a 2 s horizon that is padded and masked up to 4 s
    events = [make_event(f"test/r{i}/{i}-x/0", n=30, recording=f"r{i}", follower=str(i), seed=i) for i in range(4)]
    padded = make_windows(events, history_s=1.0, horizon_s=4.0)
    short = make_windows(events, history_s=1.0, horizon_s=2.0)
    assert padded.mask.shape == (4, 40) and padded.mask[:, :20].all() and not padded.mask[:, 20:].any()
    for metric in padded.psi:
        torch.testing.assert_close(padded.psi[metric], short.psi[metric])
    garbage = dataclasses.replace(
        padded,
        leader_speed=torch.cat([padded.leader_speed[:, :20], torch.full((4, 20), 55.0)], 1),
        speed=torch.cat([padded.speed[:, :20], torch.full((4, 20), -9.0)], 1),
        gap=torch.cat([padded.gap[:, :20], torch.full((4, 20), 1e3)], 1),
    )
    model = build_model(
        ModelConfig("lstm", conditioned=True, metric="acceleration", hidden=8), Normalization.fit(short)
    )
    loss = lambda batch: batch_loss(  # noqa: E731
        model, batch, alpha=1.0, extra_requests=1, generator=torch.Generator().manual_seed(1)
    ).detached()
    reference = loss(short)
    for batch in (padded, garbage):
        result = loss(batch)
        for key, value in reference.items():
            assert result[key] == pytest.approx(value, rel=1e-5, abs=1e-7), key
    # the same garbage unmasked does change it: the mask, not luck, keeps it out
    unmasked = dataclasses.replace(garbage, mask=torch.ones_like(garbage.mask))
    assert loss(unmasked)["spacing"] > 100 * reference["spacing"]


def test_train_config_round_trips_through_its_dict():
    config = TrainConfig(request_range=(0.25, 2.0), budget_minutes=3.0, max_windows=10)
    assert TrainConfig.from_dict(config.to_dict()) == config
    with pytest.raises(TypeError):
        TrainConfig.from_dict({**config.to_dict(), "learning_rate": 1.0})


@pytest.mark.parametrize("name", TrainConfig.LOSS_WEIGHTS)
@pytest.mark.parametrize("value", [-1.0, float("nan"), float("inf")])
def test_a_loss_weight_must_be_finite_and_not_negative(name, value):
    with pytest.raises(EditFollowerError, match=f"{name} .* must be a finite number >= 0"):
        TrainConfig(**{name: value})
    assert getattr(TrainConfig(**{name: 0.0}), name) == 0.0


def test_direction_hinge_is_zero_once_behaviour_moves_the_asked_way_far_enough():
    turned = torch.tensor([1.0, 1.0, 1.0, -2.0, -2.0, 0.0])
    moved = torch.tensor([0.5, 2.0, -1.0, -1.0, 0.5, 0.3])
    # margin 0.5: needs +0.5 for +1 (met exactly, exceeded), -1 for -2 (met); wrong way: (0.5 + 1)^2, (1 + 0.5)^2
    expected = torch.tensor([0.0, 0.0, 2.25, 0.0, 2.25, 0.0])
    assert torch.allclose(direction_hinge(moved, turned, 0.5), expected)


def test_jerk_excess_is_the_extra_requests_jerk_beyond_the_allowed_ratio_of_their_own_factor_one():
    """dt 0.1 s; factor-1 rows: a smooth one (jerk 0) and one with mean squared jerk 4; each extra one jerk of
    10 m/s^3 in three samples: mean square 100/3. Allowed: 1.5^2 x 0 and 1.5^2 x 4 = 9 [m^2/s^6]."""
    acceleration = torch.tensor(
        [
            [0.0, 0.0, 0.0, 0.0],  # factor 1, window 0
            [0.0, 0.2, 0.0, 0.2],  # factor 1, window 1: jerk +-2 -> 4
            [0.0, 1.0, 1.0, 1.0],  # extra, window 0: jerk 10, 0, 0 -> 100/3
            [0.0, 1.0, 1.0, 1.0],  # extra, window 1
        ]
    )
    out = Rollout(speed=acceleration, gap=acceleration, acceleration=acceleration, command=acceleration)
    mask = torch.ones(4, 4, dtype=torch.bool)
    assert float(jerk_excess(out, mask, 2, 1, 0.1)) == pytest.approx((100 / 3 + 100 / 3 - 9) / 2, rel=1e-5)
    calm = Rollout(*(acceleration[[0, 1, 0, 1]] for _ in range(4)))  # extras exactly as jerky as factor 1
    assert float(jerk_excess(calm, mask, 2, 1, 0.1)) == 0.0
    masked = mask.clone()
    masked[2:, 2:] = False  # only the extras' first jerk sample counts: 100 each
    assert float(jerk_excess(out, masked, 2, 1, 0.1)) == pytest.approx((100 + 91) / 2, rel=1e-5)


def test_knob_safety_known_numbers():
    """Per sample: (2 m - gap)^2 below 2 m, (|a| - 4 m/s^2)^2 above 4 and (DRAC - 2 m/s^2)^2 above 2, where
    DRAC = closing^2 / (2 max(gap, 2 m)); summed over a rollout's valid samples, averaged over rollouts."""
    speed = torch.tensor([[20.0, 20.0, 20.0, 20.0]])
    leader = torch.tensor([[20.0, 10.0, 12.0, 30.0]])  # closing 0, 10, 8, -10 m/s
    gap = torch.tensor([[1.0, 20.0, 8.0, 50.0]])  # DRAC 0, 2.5, 4, 0
    acceleration = torch.tensor([[0.0, -5.0, 0.0, 0.0]])
    out = Rollout(speed=speed, gap=gap, acceleration=acceleration, command=acceleration)
    assert torch.allclose(late_braking(out, leader), torch.tensor([[0.0, 0.25, 4.0, 0.0]]))
    mask = torch.ones(1, 4, dtype=torch.bool)
    # gap 1 m: 1; a = -5: 1; DRAC 2.5: 0.25; DRAC 4: 4; an opening gap: nothing
    assert float(knob_safety(out, leader, mask)) == pytest.approx(1 + 1 + 0.25 + 4)
    mask[0, 2] = False
    assert float(knob_safety(out, leader, mask)) == pytest.approx(1 + 1 + 0.25)
    # a second, safe rollout halves the mean; a rollout without a valid sample does not count
    still = torch.zeros_like(acceleration)
    two = Rollout(torch.cat([speed, speed]), torch.cat([gap, gap + 100]), torch.cat([acceleration, still]), still)
    both = torch.cat([mask, torch.ones_like(mask)])
    assert float(knob_safety(two, torch.cat([leader, leader]), both)) == pytest.approx((1 + 1 + 0.25) / 2)
    both[1] = False
    assert float(knob_safety(two, torch.cat([leader, leader]), both)) == pytest.approx(1 + 1 + 0.25)
    calm = Rollout(speed=speed, gap=gap + 100, acceleration=still, command=still)
    assert float(knob_safety(calm, leader, mask)) == 0.0  # a long gap leaves time to brake gently


def test_a_baselines_jerk_term_adds_its_weight_times_the_mean_square_jerk_of_its_one_rollout(fhwa_windows):
    torch.manual_seed(1)
    model = build_model(ModelConfig("lstm_idm", hidden=8), Normalization.fit(fhwa_windows))
    plain, smoothed = (batch_loss(model, fhwa_windows, alpha=1.0, jerk_weight=w) for w in (0.0, 4.0))
    with torch.no_grad():
        out = model(fhwa_windows.history, fhwa_windows.leader_speed, fhwa_windows.dt)
    figure = float(mean_square_jerk(out.acceleration, fhwa_windows.mask, fhwa_windows.dt).mean())
    assert figure > 0
    rounding = 4 * torch.finfo(torch.float32).eps * float(smoothed.total.detach().abs())
    difference = float((smoothed.total - plain.total).detach())
    assert difference == pytest.approx(4.0 * figure, rel=1e-4, abs=rounding)
    assert smoothed.spacing == plain.spacing and smoothed.safety == plain.safety


@pytest.mark.parametrize("term", ["comfort_weight", "jerk_weight", "knob_safety_weight"])
def test_the_comfort_and_knob_safety_terms_add_their_weight_times_their_figure_to_the_total(fhwa_windows, term):
    """comfort_weight: E x the extras' jerk excess over their factor-1 rollout; jerk_weight: the mean square jerk
    of every rollout, factor 1 and extras alike; knob_safety_weight: E x the extras' safety per window. None
    changes the rollouts or the other terms."""
    if term == "knob_safety_weight":  # a leader that slows to half its speed: the extras run up to it
        fhwa_windows = dataclasses.replace(fhwa_windows, leader_speed=fhwa_windows.leader_speed * 0.5)
    config = ModelConfig("lstm_idm", conditioned=True, metric="headway", hidden=8)
    torch.manual_seed(1)  # an initialisation whose extras are jerkier than 1.5x factor 1, whatever ran before
    model = build_model(config, Normalization.fit(fhwa_windows))
    extra = 2
    losses = [
        batch_loss(
            model,
            fhwa_windows,
            alpha=1.0,
            extra_requests=extra,
            generator=torch.Generator().manual_seed(0),
            **{term: w},
        )
        for w in (0.0, 4.0)
    ]
    requests = psi_requests(
        request_anchor(model, fhwa_windows, "history"), extra, (0.5, 1.5), torch.Generator().manual_seed(0)
    )
    mask = fhwa_windows.mask.repeat(1 + extra, 1)
    with torch.no_grad():
        history, leader = fhwa_windows.history.repeat(1 + extra, 1, 1), fhwa_windows.leader_speed.repeat(1 + extra, 1)
        out = model(history, leader, fhwa_windows.dt, requests)
    b = len(fhwa_windows)
    if term == "comfort_weight":
        figure = extra * jerk_excess(out, mask, b, extra, fhwa_windows.dt)
    elif term == "knob_safety_weight":
        figure = extra * knob_safety(out.rows(slice(b, None)), leader[b:], mask[b:])
    else:
        figure = mean_square_jerk(out.acceleration, mask, fhwa_windows.dt).mean()
    assert float(figure) > 0
    # the totals are float32 sums: their difference carries rounding of the order of eps x total
    rounding = 4 * torch.finfo(torch.float32).eps * float(losses[1].total.detach().abs())
    difference = float((losses[1].total - losses[0].total).detach())
    assert difference == pytest.approx(4.0 * float(figure), rel=1e-4, abs=rounding)
    assert losses[1].spacing == losses[0].spacing and losses[1].knob == losses[0].knob
