"""The command line: extract, info, datasets, pipeline; errors as one line and exit status 2."""

import json
import shutil

import pytest

from editfollower.cli import main
from editfollower.cli_commands import parse_options
from editfollower.core.errors import EditFollowerError
from editfollower.data.store import read_events, read_metadata


def test_extract_bundled_and_info(tmp_path, capsys):
    store = tmp_path / "events.parquet"
    assert main(["extract", "fhwa", "bundled", "-o", str(store), "-q"]) == 0
    assert len(read_events(store)) == 82
    assert read_metadata(store)["criteria"]["min_duration"] == 15.0
    assert main(["info", str(store), "--json", str(tmp_path / "info.json")]) == 0
    out = capsys.readouterr().out
    assert "Events by source" in out and "acceleration" in out and "split_half_spearman" in out
    png = tmp_path / "events_summary.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    assert (tmp_path / "info.json").stat().st_size > 100


def test_criteria_options_reach_the_loader(tmp_path):
    store = tmp_path / "events.parquet"
    assert main(["extract", "fhwa", "bundled", "-o", str(store), "-q", "--min-duration", "30"]) == 0
    events = read_events(store)
    assert 0 < len(events) < 82 and min(e.duration for e in events) >= 30


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["extract", "nosuch", "x", "-o", "out.parquet"], "unknown source 'nosuch'"),
        (["extract", "fhwa", "does/not/exist", "-o", "out.parquet"], "does/not/exist: no such file or directory"),
        (["extract", "fhwa", "bundled", "-o", "out.parquet", "--option", "x=1"], "unknown option 'x'"),
        (["extract", "fhwa", "bundled", "-o", "out.parquet", "--min-duration", "-1"], "min_duration"),
        (["info", "missing.parquet"], "missing.parquet: no such event store"),
        (["train", "bundled", "--model", "lstm", "--courtesy", "none", "--cah", "--out", "r"], "--cah applies to"),
        (
            ["train", "bundled", "--model", "idm", "--courtesy", "speed", "--knob-branch", "8", "--out", "r"],
            "--knob-branch applies to --model lstm, lstm_idm and transformer only",
        ),
        (["train", "bundled", "--model", "lstm", "--courtesy", "none", "--knob-branch", "8", "--out", "r"], "Edit_"),
        (
            [
                "train",
                "bundled",
                "--model",
                "lstm_idm",
                "--courtesy",
                "speed",
                "--knob-branch",
                "8",
                "--per-event",
                "--out",
                "r",
            ],
            "per-step (correcting) lstm_idm",
        ),
        (
            ["train", "bundled", "--model", "lstm", "--courtesy", "speed", "--knob-branch", "-3", "--out", "r"],
            "knob_branch (--knob-branch) must be a width",
        ),
        (
            ["benchmark", "bundled", "--knob-branch", "8", "--request", "absolute", "--out", "r"],
            "request='relative'",
        ),
        (["simulate", "model.pt", "--psi", "1.2", "--out", "r"], "--psi needs at least two positive numbers"),
    ],
)
def test_errors_are_one_line_with_status_2(argv, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and "Traceback" not in err
    assert not (tmp_path / "out.parquet").exists()


def _release(tmp_path):
    """Three FHWA pair files, a truncated one and a README-like sheet."""
    from editfollower.bundled import bundled

    root = tmp_path / "in" / "HV"
    root.mkdir(parents=True)
    for path in sorted((bundled("fhwa").path / "HV").glob("run-1-veh-*.csv"))[1:4]:
        shutil.copy(path, root / path.name)
    (root / "run-9-veh-1-pair-2.csv").write_text("timestamp,spacing\n0.0,")
    (root / "vehicle_specifications.csv").write_text("vehicle,length\n")
    return root.parent


def test_extract_skips_a_bad_file_lists_it_and_exits_3(tmp_path, capsys):
    folder, store = _release(tmp_path), tmp_path / "out" / "events.parquet"
    assert main(["extract", "fhwa", str(folder), "-o", str(store), "-q"]) == 3
    out = capsys.readouterr().out
    assert (
        "1 of 4 file(s) skipped (1 data error); 1 non-data file(s) set aside" in out and "events.parquet.skipped" in out
    )
    table = (tmp_path / "out" / "events.parquet.skipped.csv").read_text().splitlines()
    assert len(table) == 3 and "not data" in table[1] and "run-9-veh-1-pair-2.csv" in table[2]
    assert len(read_events(store)) == 3 and len(read_metadata(store)["skipped"]) == 2
    assert main(["extract", "fhwa", str(folder), "-o", str(store), "-q", "--strict"]) == 2
    assert "run-9-veh-1-pair-2.csv" in capsys.readouterr().err
    (folder / "HV" / "run-9-veh-1-pair-2.csv").unlink()
    (folder / "HV" / "vehicle_specifications.csv").unlink()
    assert main(["extract", "fhwa", str(folder), "-o", str(store), "-q"]) == 0
    assert not (tmp_path / "out" / "events.parquet.skipped.csv").exists()  # no stale table of the last run


def test_extract_parts_then_info_reads_the_directory(tmp_path, capsys):
    folder, parts = _release(tmp_path), tmp_path / "parts"
    orphan = tmp_path / ".events.parquet.abcdefgh.tmp.parquet"  # left by a kill -9 of an earlier extract
    orphan.write_bytes(b"PAR1")
    assert main(["extract", "fhwa", str(folder), "-o", str(tmp_path / "events.parquet"), "-q"]) == 3
    assert not orphan.exists()
    assert main(["extract", "fhwa", str(folder), "-o", str(parts), "--parts", "-q", "--workers", "2"]) == 3
    assert main(["extract", "fhwa", folder.as_uri(), "-o", str(parts), "--parts", "-q"]) == 2  # another input
    assert "other settings (path:" in capsys.readouterr().err
    assert main(["extract", "fhwa", str(folder), "-o", str(parts), "--parts", "-q"]) == 3
    assert "3 of 4 parts kept from an earlier run" in capsys.readouterr().out  # the bad file has no part
    assert main(["info", str(parts), "--png", str(tmp_path / "parts.png")]) == 0
    assert f"{parts}: 3 events" in capsys.readouterr().out


def test_extract_checks_the_output_before_reading_the_input(tmp_path, monkeypatch, capsys):
    import editfollower.data

    def never(*args, **kwargs):
        raise AssertionError("the input was read before the output was checked")

    monkeypatch.setattr(editfollower.data, "extract_events", never)
    (tmp_path / "file").write_text("x")
    for output, message in [
        (tmp_path, "is a directory (name a .parquet file, or add --parts)"),
        (tmp_path / "file" / "events.parquet", "is a file, not a directory"),
    ]:
        assert main(["extract", "fhwa", "bundled", "-o", str(output), "-q"]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: {output}: ") and message in err and "Traceback" not in err
    assert main(["extract", "fhwa", "bundled", "-o", str(tmp_path / "x.parquet"), "--workers", "0"]) == 2
    assert "--workers must be at least 1" in capsys.readouterr().err


def test_serve_warns_when_the_page_is_reachable_from_other_machines(monkeypatch, capsys):
    import editfollower.control.web.app

    calls = []
    monkeypatch.setattr(editfollower.control.web.app, "serve", lambda *args, **kwargs: calls.append(kwargs["host"]))
    hosts = {"127.0.0.1": False, "localhost": False, "::1": False, "0.0.0.0": True, "192.168.1.5": True, "myhost": True}
    for host, warned in hosts.items():
        assert main(["serve", "--host", host]) == 0
        err = capsys.readouterr().err
        assert ("no authentication" in err) == warned, host
    assert calls == ["127.0.0.1", "localhost", "::1", "0.0.0.0", "192.168.1.5", "myhost"]


def test_simulate_platoon_is_bounded(tmp_path, capsys):
    for n in ("0", "1001"):
        assert main(["simulate", str(tmp_path / "m.pt"), "--platoon", n, "--out", str(tmp_path / "s")]) == 2
        assert "from 1 to 1000" in capsys.readouterr().err


def test_parse_options_converts_by_default_type():
    defaults = {"classes": ("Car", "Truck"), "dt": 0.1, "n": 3, "flag": False, "name": "a"}
    got = parse_options(["classes=Car", "dt=0.04", "n=5", "flag=yes", "name=b"], defaults, "x")
    assert got == {"classes": ("Car",), "dt": 0.04, "n": 5, "flag": True, "name": "b"}
    with pytest.raises(EditFollowerError, match="cannot read 'fast' as float"):
        parse_options(["dt=fast"], defaults, "x")


def test_datasets_lists_the_bundled_data(capsys):
    assert main(["datasets"]) == 0
    out = capsys.readouterr().out
    assert "fhwa" in out and "188 files" in out and "Apache-2.0" in out


def test_pipeline_data_stages_write_every_file(tmp_path, capsys):
    assert main(["pipeline", "--out", str(tmp_path / "run"), "-q", "--data-only"]) == 0
    for name in ("events.parquet", "labels.csv", "summary.txt", "summary.png"):
        assert (tmp_path / "run" / name).stat().st_size > 0
    import pandas as pd

    labels = pd.read_csv(tmp_path / "run" / "labels.csv")
    assert len(labels) == 82 and set(labels["split"]) == {"train", "val", "test"}
    # docs/design.md's measured psi ranges on the bundled data (5th-95th percentile)
    assert labels["psi_speed"].quantile(0.05) == pytest.approx(0.011, abs=0.001)
    assert labels["psi_speed"].quantile(0.95) == pytest.approx(0.166, abs=0.002)
    assert labels["psi_acceleration"].quantile([0.05, 0.95]).tolist() == pytest.approx([0.42, 1.23], abs=0.01)
    assert labels["psi_jerk"].quantile([0.05, 0.95]).tolist() == pytest.approx([0.78, 1.29], abs=0.01)


def test_the_whole_pipeline_ends_with_a_report(tmp_path, capsys):
    """Every stage of the main command, with tiny models (the real one trains for minutes)."""
    from editfollower.pipeline import run_pipeline

    out = tmp_path / "run"
    tiny = {"train": {"epochs": 1, "batch_size": 64, "max_windows": 64}, "model": {"hidden": 8}}
    files = run_pipeline(out, seeds=1, progress=False, workers=1, settings=tiny)
    printed = capsys.readouterr().out
    assert f"Report: {out / 'report.html'}" in printed
    runs = out / "benchmark" / "runs" / "seed0"
    assert sorted(p.parent.name for p in runs.glob("*/evaluation.json")) == [
        "edit_idm_headway",
        "edit_lstm_idm_headway",
        "idm",
        "lstm_idm",
    ]
    assert not json.loads((runs / "lstm_idm" / "run.json").read_text())["run_config"]["model"]["idm_per_step"]
    edit = json.loads((runs / "edit_lstm_idm_headway" / "run.json").read_text())
    assert edit["preset"] is None  # the benchmark's preset fits the per-step plain-IDM model, not the main job's
    assert edit["run_config"]["train"]["warm_start"] is None and not edit["run_config"]["train"]["knob_only"]
    assert edit["run_config"]["train"]["jerk_weight"] == 10.0 and edit["run_config"]["model"]["cah"]
    base = json.loads((runs / "lstm_idm" / "run.json").read_text())["run_config"]["train"]
    assert base["jerk_weight"] == 0.0 and base["comfort_weight"] == 1.0  # no jerk term for a baseline
    assert (out / "benchmark" / "table_accuracy.md").is_file()
    summary = (out / "controllability" / "summary.csv").read_text().splitlines()
    assert len(summary) == 1 + 2  # a header and the two Edit_ models of the headway knob
    html = files["report"].read_text()
    assert html.count("<img") >= 3 and "Spacing MSE" in html and "manifest" not in files
    manifest = json.loads((out / "manifest.json").read_text())
    assert [s["name"] for s in manifest["steps"]] == [
        "extract",
        "label",
        "summary",
        "train and evaluate",
        "controllability",
        "report",
    ]


def test_controllability_and_report_commands_refuse_bad_input(tmp_path, capsys):
    assert main(["controllability", str(tmp_path / "nowhere.pt"), "bundled", "--out", str(tmp_path / "c")]) == 2
    assert "nowhere.pt: no such checkpoint" in capsys.readouterr().err
    (tmp_path / "x.pt").write_bytes(b"x")
    assert main(["controllability", str(tmp_path / "x.pt"), "bundled", "--out", "c", "--factors", "1"]) == 2
    assert "at least two positive numbers" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "empty"), "-o", str(tmp_path / "r.html")]) == 2
    assert "empty" in capsys.readouterr().err and not (tmp_path / "r.html").exists()


@pytest.mark.parametrize("flag, value", [("--jerk-weight", "-1"), ("--knob-safety-weight", "nan"), ("--alpha", "inf")])
def test_a_negative_or_non_finite_loss_weight_is_refused_before_anything_is_written(tmp_path, capsys, flag, value):
    out = tmp_path / "run"
    argv = ["train", "bundled", "--model", "lstm", "--courtesy", "headway", flag, value, "--out", str(out)]
    assert main(argv) == 2
    assert f"({flag}) must be a finite number >= 0" in capsys.readouterr().err
    assert not out.exists()


def test_simulate_writes_trajectories_for_each_psi(tmp_path, capsys):
    from editfollower.data.synthetic import idm_population
    from editfollower.data.windows import Normalization, make_windows
    from editfollower.models import ModelConfig, build_model
    from editfollower.models.checkpoint import checkpoint_payload, save_checkpoint
    from editfollower.training.train import TrainConfig

    events, _ = idm_population(8, duration_s=16.0, seed=3)
    model = build_model(
        ModelConfig("lstm_idm", conditioned=True, metric="headway", hidden=8), Normalization.fit(make_windows(events))
    )
    path = save_checkpoint(tmp_path / "m.pt", checkpoint_payload(model.eval(), TrainConfig().to_dict(), "test"))
    out = tmp_path / "sim"
    assert main(["simulate", str(path), "--lead", "cut-in", "--out", str(out)]) == 0
    import pandas as pd

    frame = pd.read_parquet(out / "trajectories.parquet")
    assert sorted(frame["psi_factor"].unique()) == [0.5, 1.0, 1.5]  # the default factors of an Edit_ model
    assert (frame["gap_m"].dropna() > 0).all() and (out / "trajectories.png").stat().st_size > 10_000
    assert main(["simulate", str(path), "--lead", "warp", "--out", str(out)]) == 2
    assert "unknown lead profile 'warp'" in capsys.readouterr().err


def test_anchor_flag_reaches_the_train_config():
    from editfollower.cli import build_parser
    from editfollower.cli_config import settings_from_args
    from editfollower.presets import resolve

    parser = build_parser()
    train = ["train", "bundled", "--model", "lstm", "--courtesy", "speed", "--out", "x"]

    def config(argv):
        return resolve("lstm", "speed", settings_from_args(parser.parse_args(argv))).run.train

    for verb in (train, ["benchmark", "b", "--out", "x"]):
        assert config(verb).anchor == "history"
        assert config([*verb, "--anchor", "recorded"]).anchor == "recorded"
    with pytest.raises(SystemExit):
        parser.parse_args([*train, "--anchor", "future"])
    assert config([*train, "--warm-start", "b.pt"]).warm_start == "b.pt"
    bench = parser.parse_args(["benchmark", "b", "--out", "x", "--warm-start"])
    assert bench.warm_start_runs and settings_from_args(bench) == {}
    assert config([*train, "--warm-start", "b.pt", "--knob-only"]).knob_only


def test_benchmark_knob_only_needs_a_warm_start(tmp_path, capsys):
    out = tmp_path / "bench"
    assert main(["benchmark", "bundled", "--out", str(out), "--models", "lstm", "--knob-only", "-q"]) == 2
    assert "--knob-only trains the psi weights of a warm start: give --warm-start too" in capsys.readouterr().err
    assert not out.exists()  # refused before anything is written


@pytest.mark.parametrize("verb", [["simulate", "default", "--out", "o"], ["sumo", "default", "--out", "o"], ["serve"]])
def test_the_closed_loop_verbs_run_on_one_torch_thread_unless_told(verb):
    from editfollower.cli import build_parser

    assert build_parser().parse_args(verb).threads == 1
    assert build_parser().parse_args([*verb, "--threads", "3"]).threads == 3
