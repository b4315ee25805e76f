"""Which windows an evaluation scores (issue 34 item 6): the first (the paper's protocol, the default, unchanged)
or every window of each event; the protocol named in the result, the report, the records and the tables."""

import json

import numpy as np
import pytest

from editfollower.cli import main
from editfollower.config import RunConfig
from editfollower.core.errors import EditFollowerError
from editfollower.core.types import Event
from editfollower.data.store import write_events
from editfollower.experiments.benchmark import run_benchmark
from editfollower.experiments.evaluate import (
    FIRST_WINDOW,
    WindowProtocol,
    evaluate_checkpoint,
    flatten_evaluation,
    format_evaluation,
)
from editfollower.experiments.tables import LEGACY_PROTOCOL, benchmark_tables, protocol_caption
from editfollower.models import ModelConfig
from editfollower.training.train import TrainConfig, train
from tests.helpers import make_event

TINY = {"train": {"epochs": 1, "batch_size": 16, "max_windows": 32, "patience": 1}}
WINDOW = 150  # samples of one 4 s + 11 s window at 10 Hz


def joined(event_id: str, parts: list[Event]) -> Event:
    """One event made of ``parts`` end to end (each a 15 s window), so that its k-th window is ``parts[k]``."""
    cat = lambda name: np.concatenate([getattr(p, name) for p in parts])  # noqa: E731
    first = parts[0]
    return Event(
        event_id=event_id,
        source=first.source,
        recording=event_id,
        follower_id=event_id,
        leader_id="2",
        dt=first.dt,
        t0=0.0,
        gap=cat("gap"),
        v_follower=cat("v_follower"),
        v_leader=cat("v_leader"),
        a_follower=cat("a_follower"),
    )


@pytest.fixture(scope="module")
def pieces():
    """Six 15 s windows, each a plausible event of its own."""
    return [make_event(f"test/piece/{i}-x/0", follower=str(i), seed=100 + i, n=WINDOW) for i in range(6)]


@pytest.fixture(scope="module")
def idm(tmp_path_factory):
    events = [make_event(f"test/rec/{i}-x/0", follower=str(i), seed=i, n=170) for i in range(30)]
    run = RunConfig(ModelConfig("idm"), TrainConfig(**TINY["train"]))
    return train(run, events, tmp_path_factory.mktemp("idm"), progress=False).checkpoint


def test_the_protocol_refuses_bad_values_naming_the_flag():
    assert FIRST_WINDOW.stride(15.0) is None and WindowProtocol("all").stride(15.0) == 15.0
    assert WindowProtocol("all", 5.0).stride(15.0) == 5.0
    for bad, flag in [
        (("some",), "--windows"),
        (("first", 5.0), "--window-stride-s"),
        (("all", 0.0), "--window-stride-s"),
        (("all", float("nan")), "--window-stride-s"),
    ]:
        with pytest.raises(EditFollowerError, match=flag):
            WindowProtocol(*bad)


def test_every_window_scores_each_part_and_the_first_only_the_first(idm, pieces):
    """An event made of windows A then B: its first-window score is A's, its all-window score the mean of A's and
    B's (both full windows of the same length), each computed alone as the first window of a one-part event."""
    alone = [evaluate_checkpoint(idm, [p], split="all")["recorded"]["spacing_mse"] for p in pieces[:4]]
    events = [joined("test/ab/0-x/0", pieces[0:2]), joined("test/ab/1-x/0", pieces[2:4])]
    first = evaluate_checkpoint(idm, events, split="all")
    every = evaluate_checkpoint(idm, events, split="all", protocol=WindowProtocol("all"))
    assert (first["n_windows"], every["n_windows"]) == (2, 4)
    assert first["recorded"]["spacing_mse"] == pytest.approx((alone[0] + alone[2]) / 2, rel=1e-5)
    assert every["recorded"]["spacing_mse"] == pytest.approx(sum(alone) / 4, rel=1e-5)
    assert every["recorded"]["spacing_mse"] != pytest.approx(first["recorded"]["spacing_mse"], rel=1e-3)
    # the same window twice scores as the window once
    twice = evaluate_checkpoint(
        idm, [joined("test/aa/0-x/0", [pieces[0], pieces[0]])], split="all", protocol=WindowProtocol("all")
    )
    assert twice["n_windows"] == 2 and twice["recorded"]["spacing_mse"] == pytest.approx(alone[0], rel=1e-5)


def test_the_stride_sets_how_many_windows_an_event_gives(idm, pieces):
    event = joined("test/abc/0-x/0", pieces[:3])  # 45 s: starts 0, 5, ... 30 s with a 5 s stride
    for protocol, count in [(FIRST_WINDOW, 1), (WindowProtocol("all"), 3), (WindowProtocol("all", 5.0), 7)]:
        result = evaluate_checkpoint(idm, [event], split="all", protocol=protocol)
        assert result["n_windows"] == count
        assert result["protocol"]["windows"] == protocol.windows
    assert result["protocol"] == {
        "windows": "all",
        "stride_s": 5.0,
        "text": "every 15 s window of each event, one every 5 s",
    }


def test_the_default_is_the_first_window_named_everywhere(idm, pieces):
    events = [joined("test/ab/0-x/0", pieces[0:2])]
    default = evaluate_checkpoint(idm, events, split="all")
    explicit = evaluate_checkpoint(idm, events, split="all", protocol=FIRST_WINDOW)
    drop = lambda r: {k: v for k, v in r.items() if k not in ("checkpoint",)}  # noqa: E731
    assert json.dumps(drop(default), default=str) == json.dumps(drop(explicit), default=str)
    text = "each event's first 15 s window (the paper's protocol)"
    assert default["protocol"] == {"windows": "first", "stride_s": None, "text": text}
    assert f"windows scored: {text}" in format_evaluation(default)
    assert flatten_evaluation(default)["protocol"] == text
    older = {k: v for k, v in default.items() if k != "protocol"}  # an evaluation from before the option
    assert flatten_evaluation(older)["protocol"] == text


def test_the_tables_name_the_protocol():
    assert protocol_caption([]) == f"Windows scored: {LEGACY_PROTOCOL}."
    records = [{"model": "IDM", "name": "idm", "conditioned": False, "metric": None, "seed": 0, "protocol": "P"}]
    assert protocol_caption(records) == "Windows scored: P."
    for table in benchmark_tables(records).values():
        assert table.caption.endswith(". Windows scored: P.") and ".. Windows" not in table.caption


def test_the_benchmark_scores_the_asked_windows_and_refuses_to_mix(tmp_path):
    events = [make_event(f"test/rec/{i}-x/0", follower=str(i), seed=i, n=400) for i in range(20)]
    out, lines = tmp_path / "bench", []
    options = {"seeds": 1, "models": ["idm"], "metrics": [], "settings": TINY, "progress": False}
    every = WindowProtocol("all", 5.0)
    result = run_benchmark(events, out, log=lines.append, protocol=every, **options)
    evaluation = json.loads((out / "runs/seed0/idm/evaluation.json").read_text())
    assert evaluation["protocol"]["stride_s"] == 5.0 and evaluation["n_windows"] == 6 * evaluation["n_events"]
    caption = "Windows scored: every 15 s window of each event, one every 5 s."
    assert caption in (out / "benchmark.md").read_text()
    assert result.records[0]["protocol"] == every.describe(15.0)
    with pytest.raises(EditFollowerError, match="evaluated on every 15 s window .* not each event's first"):
        run_benchmark(events, out, log=lines.append, **options)


def test_the_cli_flags(idm, pieces, tmp_path, capsys):
    store = tmp_path / "e.parquet"
    write_events(store, [joined("test/abc/0-x/0", pieces[:3])])
    argv = ["evaluate", str(idm), str(store), "--split", "all", "--windows", "all", "--window-stride-s", "5"]
    assert main([*argv, "--json", str(tmp_path / "e.json")]) == 0
    assert "7 windows" in capsys.readouterr().out
    assert json.loads((tmp_path / "e.json").read_text())["protocol"]["stride_s"] == 5.0
    for bad, message in [
        (["--windows", "some"], "--windows must be one of first, all"),
        (["--window-stride-s", "5"], "--window-stride-s applies to --windows all only"),
    ]:
        assert main(["evaluate", str(idm), str(store), *bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1 and message in err
    with pytest.raises(SystemExit, match="2"):  # argparse's reader of the number
        main(["evaluate", str(idm), str(store), "--windows", "all", "--window-stride-s", "-1"])
    assert "--window-stride-s: must be above 0" in capsys.readouterr().err
    assert main(["benchmark", str(store), "--out", str(tmp_path / "b"), "--windows", "every"]) == 2
    assert "--windows must be one of" in capsys.readouterr().err


def test_the_default_benchmark_figure_is_the_one_before_the_option(tmp_path):
    """The tiny benchmark's IDM spacing MSE, as main (before the option) computed it on this CPU run."""
    events = [make_event(f"test/rec/{i}-x/0", follower=str(i), seed=i, n=170) for i in range(30)]
    settings = {**TINY, "model": {"hidden": 8}}
    result = run_benchmark(events, tmp_path, seeds=1, models=["idm"], metrics=[], settings=settings, progress=False)
    assert result.records[0]["spacing_mse"] == pytest.approx(3.706483215763381, rel=1e-12)
    assert result.records[0]["protocol"] == "each event's first 15 s window (the paper's protocol)"
