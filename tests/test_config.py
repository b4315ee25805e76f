"""The one run configuration: flags generated from its fields, --config and --set, presets and their precedence,
and the one loader of stored configurations."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
from pathlib import Path

import pytest

from editfollower.cli import build_parser
from editfollower.cli_config import settings_from_args
from editfollower.config import (
    SECTIONS,
    ConfigError,
    ModelConfig,
    RunConfig,
    TrainConfig,
    WindowConfig,
    flag_name,
    load_run_config,
)
from editfollower.core.errors import EditFollowerError
from editfollower.experiments.benchmark import RunSpec, resolve_spec
from editfollower.presets import PRESET_DIR, cell_preset, load_preset, preset_names, resolve

ROOT = Path(__file__).resolve().parents[1]
TRAIN = ["train", "bundled", "--model", "lstm_idm", "--courtesy", "headway", "--out", "x"]

#: What bbe5faf's benchmark trained each (architecture, metric) with by default (its ``_with_recipe`` with the
#: shared defaults; computed from its experiments/recipes.py): the TrainConfig and ModelConfig fields that differ
#: from the defaults, and whether the run started from its baseline.
EXPECTED = {
    ("idm", None): ({}, {}, False),
    ("idm", "speed"): ({}, {}, False),
    ("idm", "acceleration"): ({"comfort_weight": 1.0, "jerk_weight": 10.0}, {}, True),
    ("idm", "jerk"): ({"lr": 0.01, "comfort_weight": 1.0, "jerk_weight": 10.0, "knob_only": True}, {}, True),
    ("idm", "headway"): ({"comfort_weight": 1.0, "jerk_weight": 10.0}, {}, True),
    ("lstm", None): ({}, {}, False),
    ("lstm", "speed"): ({}, {}, False),
    ("lstm", "acceleration"): (
        {"lr": 0.003, "comfort_weight": 10.0, "jerk_weight": 10.0, "knob_only": True, "knob_safety_weight": 20.0},
        {"request": "relative", "knob_branch": 32},
        True,
    ),
    ("lstm", "jerk"): (
        {"lr": 0.003, "comfort_weight": 10.0, "jerk_weight": 10.0, "knob_only": True, "knob_safety_weight": 20.0},
        {"request": "relative", "knob_branch": 32},
        True,
    ),
    ("lstm", "headway"): (
        {
            "request_range": [0.5, 1.75],
            "comfort_weight": 1.0,
            "jerk_weight": 10.0,
            "knob_only": True,
            "knob_safety_weight": 20.0,
        },
        {"request": "relative"},
        True,
    ),
    ("lstm_idm", None): ({}, {}, False),
    ("lstm_idm", "speed"): (
        {"lr": 0.01, "comfort_weight": 1.0, "jerk_weight": 10.0, "knob_only": True},
        {"request": "relative"},
        True,
    ),
    ("lstm_idm", "acceleration"): (
        {"lr": 0.003, "comfort_weight": 1.0, "jerk_weight": 10.0},
        {"request": "relative", "knob_branch": 32},
        True,
    ),
    ("lstm_idm", "jerk"): ({}, {}, False),
    ("lstm_idm", "headway"): (
        {"comfort_weight": 1.0, "jerk_weight": 10.0, "knob_only": True},
        {"request": "relative"},
        True,
    ),
    ("transformer", None): ({}, {}, False),
    ("transformer", "speed"): (
        {"lr": 0.003, "comfort_weight": 10.0, "jerk_weight": 10.0, "knob_only": True, "knob_safety_weight": 0.1667},
        {"request": "relative", "knob_branch": 32},
        True,
    ),
    ("transformer", "acceleration"): (
        {"lr": 0.003, "comfort_weight": 10.0, "jerk_weight": 10.0, "knob_only": True, "knob_safety_weight": 0.1667},
        {"request": "relative", "knob_branch": 32},
        True,
    ),
    ("transformer", "jerk"): (
        {
            "epochs": 12,
            "lr": 0.01,
            "comfort_weight": 1.0,
            "jerk_weight": 10.0,
            "knob_only": True,
            "knob_safety_weight": 0.1667,
        },
        {"request": "relative"},
        True,
    ),
    ("transformer", "headway"): (
        {"comfort_weight": 1.0, "jerk_weight": 10.0, "knob_only": True, "knob_safety_weight": 0.1667},
        {"request": "relative"},
        True,
    ),
}


def _changed(actual: dict, default: dict) -> dict:
    return {k: v for k, v in actual.items() if default[k] != v}


def test_building_the_parser_imports_no_torch():
    code = "import editfollower.cli, sys; editfollower.cli.build_parser(); assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, env={"PYTHONPATH": str(ROOT / "src")})


def test_every_field_has_help_and_is_reachable_by_a_flag_and_by_set():
    parser = build_parser()
    for section, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            assert f.metadata.get("help"), f"{section}.{f.name} has no help"
            if f.metadata.get("flag", True) is False:
                continue
            value = {bool: "true", int: "3", float: "0.25", str: None}.get(type(f.default))
            if f.name == "request_range":
                value = "0.25,2"
            elif "choices" in f.metadata:
                value = f.metadata["choices"][-1]
            elif value is None:
                value = {"budget_minutes": "2", "max_windows": "7", "warm_start": "b.pt", "device": "cpu"}[f.name]
            flag = flag_name(f.name)
            argv = [flag] if isinstance(f.default, bool) else [flag, value]
            by_flag = settings_from_args(parser.parse_args([*TRAIN, *argv]))
            by_set = settings_from_args(parser.parse_args([*TRAIN, "--set", f"{section}.{f.name}={value}"]))
            assert by_flag == by_set and f.name in by_flag[section], (section, f.name)


def test_the_parsers_defaults_are_the_fields_and_the_flags_leave_them_unset():
    parser = build_parser()
    assert settings_from_args(parser.parse_args(TRAIN)) == {}
    text = parser._subparsers._group_actions[0].choices["train"].format_help()
    assert f"[{TrainConfig.epochs}]" in text and f"[{WindowConfig.horizon_s:g}]" in text
    assert settings_from_args(parser.parse_args([*TRAIN, "--per-event"])) == {"model": {"idm_per_step": False}}
    assert settings_from_args(parser.parse_args([*TRAIN, "--no-cah"])) == {"model": {"cah": False}}
    # the benchmark sets seeds, budget and the warm start per run: it has no flags for them
    benchmark = ["benchmark", "bundled", "--out", "x"]
    with pytest.raises(SystemExit):
        parser.parse_args([*benchmark, "--split-seed", "3"])
    assert parser.parse_args([*benchmark, "--no-recipes"]).presets is False


def test_config_file_then_set_then_flags(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[train]\nlr = 0.5\nepochs = 4\n\n[windows]\nstride_s = 2.0\n")
    args = build_parser().parse_args([*TRAIN, "--config", str(path), "--set", "lr=0.25", "--set", "epochs=5"])
    assert settings_from_args(args) == {"train": {"lr": 0.25, "epochs": 5}, "windows": {"stride_s": 2.0}}
    args = build_parser().parse_args([*TRAIN, "--config", str(path), "--set", "train.lr=0.25", "--lr", "0.125"])
    assert settings_from_args(args)["train"] == {"lr": 0.125, "epochs": 4}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[train]\nlearning_rate = 1\n", "unknown setting train.learning_rate"),
        ("[train]\nlr = 'fast'\n", "lr (--lr) must be float"),
        ("[train]\nepochs = true\n", "epochs (--epochs) must be int"),
        ("[optim]\nlr = 1\n", "unknown section 'optim'"),
        ("[train\nlr = 1\n", "not valid TOML"),
        ("[model]\nname = 'lstm'\n", "it names the model lstm baseline; give it as --model and --courtesy"),
        ("[model]\nmetric = 'speed'\nconditioned = true\n", "it names the model None speed"),
    ],
)
def test_a_bad_config_file_is_one_clear_error(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=re.escape(message)) as error:
        settings_from_args(build_parser().parse_args([*TRAIN, "--config", str(path)]))
    assert str(path) in str(error.value)


def test_bad_set_values_and_ranges_name_the_setting():
    parser = build_parser()
    for pair, message in [("lr=fast", "train.lr: cannot read 'fast'"), ("nope=1", "unknown setting 'nope'")]:
        with pytest.raises(ConfigError, match=re.escape(message)):
            settings_from_args(parser.parse_args([*TRAIN, "--set", pair]))
    with pytest.raises(ConfigError, match=r"epochs \(--epochs\) must be at least 1"):
        TrainConfig(epochs=0)
    with pytest.raises(ConfigError, match=r"hz \(--hz\) must be above 0"):
        WindowConfig(hz=0.0)
    with pytest.raises(ConfigError, match=r"request_range \(--request-range\) needs 0 < LO <= HI"):
        TrainConfig(request_range=(2.0, 1.0))


def test_a_bad_preset_file_is_one_clear_error(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text('cites = "docs/results.md#x"\n[train]\nlr = -1.0\n')
    with pytest.raises(ConfigError, match=r"p.toml: lr \(--lr\) must be above 0"):
        load_preset(str(path))
    path.write_text("[train]\nlr = 1.0\n")
    with pytest.raises(ConfigError, match="cites must name the docs/results.md section"):
        load_preset(str(path))
    with pytest.raises(ConfigError, match="unknown preset 'nope'; presets: benchmark/"):
        load_preset("nope")


def test_every_preset_loads_cites_an_existing_section_and_carries_no_figure():
    from tests.test_docs import heading_anchors

    anchors = heading_anchors((ROOT / "docs/results.md").read_text(encoding="utf-8"))
    names = preset_names()
    assert "main" in names and len([n for n in names if n.startswith("benchmark/")]) == 13
    for name in names:
        preset = load_preset(name)
        assert preset.cites.removeprefix("docs/results.md#") in anchors, name
        lines = (PRESET_DIR / f"{name}.toml").read_text().splitlines()
        comments = [line.split("# ", 1)[1] for line in lines if line.startswith("#") or " # " in line]
        assert not any(re.search(r"\d(\.\d+)?x\b|\d %|\bseed \d|Spearman \d", c) for c in comments), name


@pytest.mark.parametrize(("cell", "expected"), list(EXPECTED.items()), ids=lambda v: str(v))
def test_each_benchmark_cell_resolves_to_what_bbe5faf_trained(cell, expected, tmp_path):
    name, metric = cell
    resolved = resolve_spec(RunSpec(name, metric, 0), tmp_path, {}, {}, True, False)
    train_fields, model_fields, warm = expected
    default = RunConfig(ModelConfig(name, metric is not None, metric))
    train = _changed(resolved.run.train.to_dict(), default.train.to_dict())
    baseline = str(tmp_path / "runs/seed0" / name / "model.pt")
    assert train == {**train_fields, **({"warm_start": baseline} if warm else {})}
    assert _changed(resolved.run.model.to_dict(), default.model.to_dict()) == model_fields
    assert resolved.run.windows == WindowConfig()
    # the recorded anchor and another architecture than the measured one take no preset
    paper = resolve_spec(RunSpec(name, metric, 0), tmp_path, {"train": {"anchor": "recorded"}}, {}, True, False)
    assert paper.preset is None and not paper.run.train.knob_only
    if name == "lstm_idm" and metric:
        per_event = resolve(name, metric, {"model": {"idm_per_step": False}})
        acc = resolve(name, metric, {"model": {"cah": True}})
        assert per_event.preset is None and acc.preset is None


def test_an_explicit_setting_wins_over_the_preset_and_says_so():
    resolved = resolve("lstm_idm", "speed", {"train": {"lr": 0.002, "epochs": 3}})
    assert resolved.run.train.lr == 0.002 and resolved.run.train.knob_only  # the rest of the preset stays
    assert resolved.overridden == ("train.lr=0.002 (preset 0.01)",)
    assert "explicit settings over it: train.lr=0.002 (preset 0.01)" in resolved.describe()
    assert resolve("lstm_idm", "speed", preset=False).preset is None
    assert resolve("lstm", "speed", preset=load_preset("benchmark/lstm_idm-speed")).run.train.lr == 0.01
    assert cell_preset("lstm_idm", None) is None  # baselines train with the shared settings


def test_the_train_command_says_which_preset_it_used_and_what_overrode_it(capsys, monkeypatch):
    from editfollower import cli_commands

    monkeypatch.setattr(cli_commands, "_read_store", lambda path: (_ for _ in ()).throw(EditFollowerError("stop")))
    from editfollower.cli import main

    assert main([*TRAIN, "--lr", "0.02", "-q"]) == 2
    out = capsys.readouterr().out
    assert "Edit_LSTM_IDM: preset benchmark/lstm_idm-headway (docs/results.md#" in out
    assert "warm start; explicit settings over it: train.lr=0.02 (preset 0.001)" not in out  # lr not in preset
    assert main([*TRAIN, "--no-knob-only", "-q"]) == 2
    assert "explicit settings over it: train.knob_only=False (preset True)" in capsys.readouterr().out
    assert main([*TRAIN, "--no-preset", "-q"]) == 2
    assert "Edit_LSTM_IDM: no preset" in capsys.readouterr().out


def test_an_old_checkpoint_dict_loads_to_the_old_defaults():
    old = {
        "model_config": {"name": "lstm_idm", "conditioned": True, "metric": "headway", "hidden": 16},
        "train_config": {"epochs": 3, "lr": 1e-3, "hz": 25.0, "history_s": 2.0, "request_range": [0.5, 1.5]},
    }
    run = load_run_config(old)
    assert run.train.anchor == "recorded"  # from before the anchor: trained on the recorded psi
    assert (run.train.warm_start, run.train.comfort_weight, run.train.jerk_weight) == (None, 0.0, 0.0)
    assert (run.train.knob_only, run.train.knob_safety_weight, run.train.epochs) == (False, 0.0, 3)
    assert run.model.request == "absolute" and run.model.idm_step_correction is False  # as trained then
    assert (run.windows.hz, run.windows.history_s, run.windows.horizon_s) == (25.0, 2.0, WindowConfig.horizon_s)
    assert load_run_config({"run_config": run.to_dict()}) == run
    idm = load_run_config(
        {"model_config": {"name": "idm", "conditioned": True, "metric": "speed", "idm_request": "absolute"}}
    )
    assert idm.model.request == "absolute" and idm.train == TrainConfig(anchor="recorded")
    with pytest.raises(ConfigError, match="f.pt: stored configuration cannot be read"):
        load_run_config({"model_config": {"name": "lstm"}, "train_config": {"learning_rate": 1}}, "f.pt")
    with pytest.raises(ConfigError, match="f.pt: stored configuration cannot be read"):
        load_run_config({"model_config": {"name": "lstm", "psi_scale": "cubic"}}, "f.pt")


def test_the_main_job_is_a_preset():
    job = load_preset("main")
    assert job.job == {"models": ["idm", "lstm_idm"], "metrics": ["headway"], "seeds": 3, "budget_minutes": 11.0}
    assert job.settings == {
        "model": {"idm_per_step": False, "cah": True},
        "train": {"comfort_weight": 1.0, "jerk_weight": 10.0},
    }
    args = build_parser().parse_args(["pipeline"])
    assert (args.seeds, args.budget_minutes) == (3, 11.0)


def test_a_runs_config_toml_reads_back_through_config(tmp_path):
    from editfollower.training.run_dir import write_run_config

    run = resolve("lstm_idm", "headway", {"train": {"epochs": 3, "max_windows": 7}}).run
    write_run_config(tmp_path / "config.toml", run)
    args = build_parser().parse_args([*TRAIN, "--config", str(tmp_path / "config.toml")])
    again = resolve("lstm_idm", "headway", settings_from_args(args), preset=False).run
    assert again == run  # every field, the preset's included, as the run resolved it
