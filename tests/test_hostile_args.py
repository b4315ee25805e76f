"""Hostile arguments, checkpoint settings and run directories (issue 35, items 2, 3's checkpoint cases, 6 and 7).

Each case is the call a hostile user would make: the real CLI (``editfollower.cli.main``, in this process where
it only parses and checks; in a child process under a 2 GB address-space limit where a checkpoint could ask for
memory) or the library's trainer. Each must end in one clear error: status 2 and one ``error: ...`` line naming
the flag or the file, no traceback, nothing written or overwritten, within its time limit.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from editfollower.bundled.reference import resolve
from editfollower.cli import main
from editfollower.config import MAX_SEED, ConfigError, ModelConfig, RunConfig, TrainConfig, load_run_config
from editfollower.core.errors import DataError, EditFollowerError
from editfollower.data.store import write_events
from editfollower.models.checkpoint import read_payload, save_checkpoint
from tests.helpers import make_event

SRC = Path(__file__).resolve().parents[1] / "src"
MEMORY_LIMIT = 2 << 30  # [bytes] the address space a checkpoint case runs in
CASE_SECONDS = 5.0  # [s] how long one checkpoint case may take once the package is imported
TRAIN = ["train", "bundled", "--model", "lstm", "--courtesy", "headway", "--out", "run"]
BASELINE = ["train", "bundled", "--model", "idm", "--courtesy", "none", "--out", "run"]


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` with its bytes: what a refused call must leave as it was."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run the CLI on ``argv`` in this process; assert status 2 and one clean error line; return that line."""
    try:
        code = main(argv)
    except SystemExit as exit_:  # argparse refuses a flag's value with SystemExit(2)
        code = exit_.code
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    return lines[0]


# --- item 7: every argument range-checked, before anything is read or written ----------------------------------

ARGUMENT_CASES = [
    ([*TRAIN, "--epochs", "-1"], "epochs (--epochs) must be at least 1"),
    ([*TRAIN, "--epochs", "0"], "epochs (--epochs) must be at least 1"),
    ([*TRAIN, "--epochs", "1.5"], "cannot read '1.5'"),
    ([*TRAIN, "--batch-size", "-5"], "batch_size (--batch-size) must be at least 1"),
    ([*TRAIN, "--batch-size", "0"], "batch_size (--batch-size) must be at least 1"),
    ([*TRAIN, "--max-windows", "0"], "max_windows (--max-windows) must be at least 1"),
    ([*TRAIN, "--max-windows", "-5"], "max_windows (--max-windows) must be at least 1"),
    ([*TRAIN, "--hidden", "0"], "hidden (--hidden) must be at least 1"),
    ([*TRAIN, "--hidden", "20000"], "hidden (--hidden) must be at most 4096"),
    ([*TRAIN, "--layers", "1000"], "layers (--layers) must be at most 16"),
    ([*TRAIN, "--extra-requests", "-1"], "extra_requests (--extra-requests) must be at least 0"),
    ([*TRAIN, "--extra-requests", "100000"], "extra_requests (--extra-requests) must be at most 100"),
    ([*TRAIN, "--seed", str(2**70)], f"seed (--seed) must be at most {MAX_SEED}"),
    ([*TRAIN, "--seed", "-1"], "seed (--seed) must be at least 0"),
    ([*TRAIN, "--split-seed", str(2**32)], "split_seed (--split-seed) must be at most"),
    ([*TRAIN, "--budget-minutes", "nan"], "budget_minutes (--budget-minutes) must be a finite number"),
    ([*TRAIN, "--budget-minutes", "inf"], "budget_minutes (--budget-minutes) must be a finite number"),
    ([*TRAIN, "--budget-minutes", "0"], "budget_minutes (--budget-minutes) must be above 0"),
    ([*TRAIN, "--lr", "nan"], "lr (--lr) must be a finite number"),
    ([*TRAIN, "--grad-clip", "inf"], "grad_clip (--grad-clip) must be a finite number"),
    ([*TRAIN, "--dropout", "2"], "dropout (--dropout) must be at most 1"),
    ([*TRAIN, "--request-range", "0.5,nan"], "request_range (--request-range) must be a finite number"),
    ([*TRAIN, "--hz", "0"], "hz (--hz) must be above 0"),
    ([*TRAIN, "--hz", "1e9"], "hz (--hz) must be at most 1000"),
    ([*TRAIN, "--history-s", "1e9"], "history_s (--history-s) must be at most 60"),
    ([*TRAIN, "--horizon-s", "nan"], "horizon_s (--horizon-s) must be a finite number"),
    ([*TRAIN, "--set", "train.epochs=0"], "epochs (--epochs) must be at least 1"),
    ([*TRAIN, "--set", "windows.smooth=2"], "smooth (--smooth) must be odd"),
    ([*TRAIN, "--request-range", "2,1"], "needs 0 < LO <= HI"),
    (
        ["train", "bundled", "--model", "transformer", "--courtesy", "none", "--hidden", "30", "--out", "run"],
        "hidden (--hidden) 30 must be a multiple of heads (--heads) 4",
    ),
    ([*TRAIN, "--set", "train.batch_size=true"], "cannot read 'true'"),
    ([*TRAIN, "--threads", "0"], "argument --threads: must be at least 1"),
    (["benchmark", "bundled", "--out", "b", "--seeds", "0"], "argument --seeds: must be at least 1"),
    (["benchmark", "bundled", "--out", "b", "--budget-minutes", "-1"], "argument --budget-minutes: must be above 0"),
    (["benchmark", "bundled", "--out", "b", "--epochs", "0"], "epochs (--epochs) must be at least 1"),
    (["pipeline", "--out", "p", "--workers", "0"], "argument --workers: must be at least 1"),
    (["pipeline", "--out", "p", "--budget-minutes", "nan"], "argument --budget-minutes: must be a finite number"),
    (["info", "bundled", "--seed", "-1"], "argument --seed: must be at least 0"),
    (["sumo", "default", "--out", "s", "--penetration", "2"], "argument --penetration: must be at most 1"),
    (["sumo", "default", "--out", "s", "--vehicles", "0"], "argument --vehicles: must be at least 1"),
    (["sumo", "default", "--out", "s", "--duration", "nan"], "argument --duration: must be a finite number"),
    (["serve", "default", "--port", "70000"], "argument --port: must be at most 65535"),
    (["export", "default", "-o", "x.onnx", "--max-steps", "0"], "argument --max-steps: must be at least 1"),
    (["controllability", "default", "bundled", "--out", "c", "--factors", "1,inf"], "--factors needs at least two"),
    (["simulate", "default", "--out", "s", "--psi", "nan,1"], "--psi needs at least two positive numbers"),
    (["simulate", "default", "--out", "s", "--platoon", "0"], "platoon_size must be a whole number from 1"),
]


@pytest.mark.parametrize(("argv", "message"), ARGUMENT_CASES, ids=[" ".join(a[-2:]) for a, _ in ARGUMENT_CASES])
def test_an_argument_out_of_range_is_one_error(argv, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    line = refused(argv, capsys)
    assert message in line
    assert snapshot(tmp_path) == {}  # nothing written: the check comes before any work


def test_a_config_file_is_checked_as_the_flags_are(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "c.toml").write_text("[train]\nepochs = -1\n[windows]\nhz = 0.0\n")
    assert "epochs (--epochs) must be at least 1" in refused([*TRAIN, "--config", "c.toml"], capsys)
    (tmp_path / "c.toml").write_text('[train]\nbatch_size = "many"\n')
    assert "batch_size (--batch-size) must be int" in refused([*TRAIN, "--config", "c.toml"], capsys)
    assert set(snapshot(tmp_path)) == {"c.toml"}


def test_the_flags_and_the_stored_configurations_share_one_range():
    """One definition: the limits are the fields' metadata, read by the flags and by load_run_config alike."""
    stored = {"model_config": {"name": "lstm", "hidden": 5000}, "train_config": {}}
    with pytest.raises(ConfigError, match=r"x\.pt: .*hidden \(--hidden\) must be at most 4096"):
        load_run_config(stored, "x.pt")
    with pytest.raises(ConfigError, match=r"seed \(--seed\) must be at most"):
        TrainConfig(seed=MAX_SEED + 1)
    with pytest.raises(ConfigError, match=r"epochs \(--epochs\) must be int"):
        TrainConfig(epochs=True)
    assert TrainConfig(seed=MAX_SEED).seed == MAX_SEED  # the bound itself is a valid seed


# --- training that makes no optimizer step is an error, not a model ---------------------------------------------


def test_events_too_short_for_a_window_are_an_error_not_a_model(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    # 3 s each: shorter than a 4 s history; one driver each, so the split has training and validation events
    events = [make_event(f"test/rec/{i}-0/0", n=30, follower=str(i), seed=i) for i in range(20)]
    write_events(tmp_path / "short.parquet", events)
    before = snapshot(tmp_path)
    line = refused(["train", "short.parquet", "--model", "idm", "--courtesy", "none", "--out", "run"], capsys)
    assert "training cannot start" in line and "long enough" in line
    assert snapshot(tmp_path) == before


# --- item 2: a finished run is never lost --------------------------------------------------------------------


@pytest.fixture
def finished_run(tmp_path: Path) -> Path:
    """A run directory as a finished run leaves it, with its last.pt removed: model.pt, log.csv, config.toml."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "model.pt").write_bytes(resolve("default").read_bytes())
    (run / "log.csv").write_text("epoch,val_total\n" + "".join(f"{i},{60 - i}\n" for i in range(1, 18)))
    (run / "config.toml").write_text("# a finished run\n")
    return run


def test_resume_without_last_pt_refuses_a_finished_run(finished_run, monkeypatch, capsys):
    monkeypatch.chdir(finished_run.parent)
    before = snapshot(finished_run)
    line = refused([*BASELINE, "--epochs", "1", "--resume"], capsys)
    assert "already holds a training run (model.pt, log.csv)" in line and "no last.pt" in line
    assert "--overwrite" in line
    assert snapshot(finished_run) == before


def test_a_run_directory_with_a_model_is_not_trained_over_without_overwrite(finished_run, monkeypatch, capsys):
    monkeypatch.chdir(finished_run.parent)
    before = snapshot(finished_run)
    assert "pass resume (--resume) to continue it" in refused([*BASELINE, "--epochs", "1"], capsys)
    assert snapshot(finished_run) == before


def test_a_lone_model_pt_is_not_trained_over_by_the_library(finished_run):
    from editfollower.data.synthetic import idm_population
    from editfollower.training.train import train

    (finished_run / "log.csv").unlink()
    before = snapshot(finished_run)
    run = RunConfig(ModelConfig("idm"), TrainConfig(epochs=1, max_windows=8))
    with pytest.raises(EditFollowerError, match=r"holds a training run \(model\.pt\); it has no last\.pt"):
        train(run, idm_population(20, duration_s=16.0, seed=3)[0], finished_run, resume=True, progress=False)
    assert snapshot(finished_run) == before


def test_overwrite_trains_afresh_over_a_finished_run(finished_run, monkeypatch, capsys):
    monkeypatch.chdir(finished_run.parent)
    old = (finished_run / "model.pt").read_bytes()
    argv = [*BASELINE, "--epochs", "1", "--max-windows", "16", "--batch-size", "16", "--resume", "--overwrite", "-q"]
    assert main(argv) == 0
    capsys.readouterr()
    assert (finished_run / "model.pt").read_bytes() != old and (finished_run / "last.pt").is_file()
    assert len((finished_run / "log.csv").read_text().splitlines()) == 2  # header and the new run's one epoch


# --- items 3 and 6: checkpoint settings validated on load, before any allocation --------------------------------


def _payload() -> dict:
    """The shipped default model's payload in the current form (run_config)."""
    payload = read_payload(resolve("default"))
    payload["run_config"] = load_run_config(payload).to_dict()
    payload.pop("model_config", None), payload.pop("train_config", None)
    return payload


def _set(section: str, key: str, value):
    def edit(payload: dict) -> None:
        payload["run_config"][section][key] = value

    return edit


def _no_weights(hidden: int):
    def edit(payload: dict) -> None:
        payload["run_config"]["model"]["hidden"] = hidden
        payload["state_dict"] = {}

    return edit


def _old_train_config(payload: dict) -> None:
    run = payload.pop("run_config")
    payload["model_config"], payload["train_config"] = run["model"], [1, 2]


def _wider(payload: dict) -> None:
    payload["run_config"]["model"]["hidden"] *= 2  # weights of the stored width, a configuration twice as wide


#: name -> (edit of the payload, the CLI verb's arguments after the checkpoint, what the error says)
CHECKPOINT_CASES = {
    "hz-0-simulate": (_set("windows", "hz", 0), ["simulate", "{ck}", "--out", "{tmp}/o"], "hz (--hz) must be above 0"),
    "hz-0-controllability": (
        _set("windows", "hz", 0),
        ["controllability", "{ck}", "bundled", "--out", "{tmp}/o"],
        "hz (--hz) must be above 0",
    ),
    "hz-fast-evaluate": (_set("windows", "hz", "fast"), ["evaluate", "{ck}", "bundled"], "hz (--hz) must be float"),
    "hz-1e9-simulate": (_set("windows", "hz", 1e9), ["simulate", "{ck}", "--out", "{tmp}/o"], "must be at most 1000"),
    "history-nan-simulate": (
        _set("windows", "history_s", float("nan")),
        ["simulate", "{ck}", "--out", "{tmp}/o"],
        "history_s (--history-s) must be a finite number",
    ),
    "history-1e9-simulate": (
        _set("windows", "history_s", 1e9),
        ["simulate", "{ck}", "--out", "{tmp}/o"],
        "history_s (--history-s) must be at most 60",
    ),
    "history-1e9-export": (
        _set("windows", "history_s", 1e9),
        ["export", "{ck}", "-o", "{tmp}/o/x.onnx"],
        "history_s (--history-s) must be at most 60",
    ),
    "horizon-1e6-export": (
        _set("windows", "horizon_s", 1e6),
        ["export", "{ck}", "-o", "{tmp}/o/x.onnx"],
        "horizon_s (--horizon-s) must be at most 120",
    ),
    "train-config-list-simulate": (
        _old_train_config,
        ["simulate", "{ck}", "--out", "{tmp}/o"],
        "train_config is a list, not a table",
    ),
    "hidden-20000-simulate": (_no_weights(20000), ["simulate", "{ck}", "--out", "{tmp}/o"], "must be at most 4096"),
    "hidden-4000-no-weights-export": (
        _no_weights(4000),
        ["export", "{ck}", "-o", "{tmp}/o/x.onnx"],
        "it lacks the weights",
    ),
    "hidden-doubled-evaluate": (_wider, ["evaluate", "{ck}", "bundled"], "weights do not fit its stored architecture"),
    "layers-1e6-simulate": (
        _set("model", "layers", 10**6),
        ["simulate", "{ck}", "--out", "{tmp}/o"],
        "layers (--layers) must be at most 16",
    ),
    "knob-branch-str-simulate": (
        _set("model", "knob_branch", "wide"),
        ["simulate", "{ck}", "--out", "{tmp}/o"],
        "knob_branch (--knob-branch) must be a width",
    ),
    "name-unknown-simulate": (_set("model", "name", "gpt"), ["simulate", "{ck}", "--out", "{tmp}/o"], "unknown model"),
}

#: The child: imports the package, then times each case's CLI call (stderr captured), results as JSON on stdout.
CHILD = """
import contextlib, io, json, sys, time
from editfollower.cli import main
results = {}
for name, argv in json.loads(sys.argv[1]).items():
    err = io.StringIO()
    start = time.perf_counter()
    with contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exit_:
            code = exit_.code
        except BaseException as error:  # a bug: reported, not hidden
            code, err = repr(error), io.StringIO(err.getvalue() + repr(error))
    results[name] = [code, err.getvalue(), time.perf_counter() - start]
print(json.dumps(results))
"""


def _limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


@pytest.fixture(scope="module")
def checkpoint_results(tmp_path_factory) -> tuple[dict, Path]:
    """Every checkpoint case run by the CLI in one child process under the memory limit (one torch import)."""
    tmp = tmp_path_factory.mktemp("checkpoints")
    base, cases = _payload(), {}
    for name, (edit, argv, _) in CHECKPOINT_CASES.items():
        payload = copy.deepcopy(base)
        edit(payload)
        path = save_checkpoint(tmp / f"{name}.pt", payload)
        cases[name] = [a.format(ck=path, tmp=tmp) for a in argv]
    env = {**os.environ, "PYTHONPATH": str(SRC), "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, "-c", CHILD, json.dumps(cases)],
        preexec_fn=_limit_memory,
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1]), tmp


@pytest.mark.parametrize("name", list(CHECKPOINT_CASES))
def test_a_checkpoint_with_bad_settings_is_refused_quickly_in_bounded_memory(name, checkpoint_results):
    results, tmp = checkpoint_results
    code, err, seconds = results[name]
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"error: {tmp / name}.pt: ") and CHECKPOINT_CASES[name][2] in lines[0], lines[0]
    assert seconds < CASE_SECONDS
    assert not (tmp / "o").exists()  # nothing written for a refused checkpoint


def test_the_shape_check_builds_nothing_and_draws_nothing(tmp_path):
    """The weights are checked against the architecture on the meta device: no allocation, torch's RNG as it was
    (the loader runs inside seeded training: a warm start)."""
    payload = _payload()
    _no_weights(4000)(payload)
    path = save_checkpoint(tmp_path / "wide.pt", payload)
    from editfollower.models.checkpoint import load_checkpoint

    torch.manual_seed(5)
    expected = torch.rand(4)
    torch.manual_seed(5)
    with pytest.raises(DataError, match="lacks the weights"):
        load_checkpoint(path)
    assert torch.equal(torch.rand(4), expected)


def test_the_benchmark_still_retrains_a_run_killed_in_its_first_epoch(tmp_path):
    """The benchmark keeps its resume behaviour: a run without train_result.json never finished, so one killed
    between writing model.pt and last.pt in its first epoch trains afresh (and a finished one is reused)."""
    from editfollower.data.synthetic import idm_population
    from editfollower.experiments.benchmark import _training

    run_dir = tmp_path / "idm"
    run_dir.mkdir()
    (run_dir / "model.pt").write_bytes(b"a model.pt from a killed first epoch")
    run = RunConfig(ModelConfig("idm"), TrainConfig(epochs=1, max_windows=8, batch_size=8))
    events = idm_population(20, duration_s=16.0, seed=3)[0]
    figures, trained = _training(run_dir, run, events, False, lambda text: None)
    assert trained and figures["epochs_run"] == 1 and (run_dir / "last.pt").is_file()
    assert read_payload(run_dir / "model.pt")["format"] == "editfollower.checkpoint"
    assert _training(run_dir, run, events, False, lambda text: None) == (figures, False)  # finished: reused


def test_overwrite_without_resume_starts_afresh_over_a_run_with_last_pt(tmp_path):
    from editfollower.data.synthetic import idm_population
    from editfollower.training.train import train

    events = idm_population(20, duration_s=16.0, seed=3)[0]
    out = tmp_path / "run"
    run = RunConfig(ModelConfig("idm"), TrainConfig(epochs=2, max_windows=8, batch_size=8))
    train(run, events, out, progress=False)
    with pytest.raises(EditFollowerError, match="pass resume"):
        train(run, events, out, progress=False)
    again = train(dataclasses.replace(run, train=TrainConfig(epochs=1, max_windows=8, batch_size=8)), events, out,
                  overwrite=True, progress=False)  # fmt: skip
    assert again.epochs_run == 1 and len((out / "log.csv").read_text().splitlines()) == 2
