"""Named presets (TOML files shipped in ``editfollower/configs/``) and the one resolution of a run's configuration.

A preset file holds ``cites`` (the docs/results.md section that measured it), optional ``warm_start = true``
(the ``Edit_`` run starts from its same-seed baseline, trained first), optional ``[measured_on]`` (ModelConfig
fields of the architecture it was measured on: a run built otherwise does not take it), optional ``[job]`` (what
a job trains: ``models``, ``metrics``, ``seeds``, ``budget_minutes``) and the sections ``[model]``, ``[train]``,
``[windows]`` of :class:`~editfollower.config.RunConfig`. ``configs/benchmark/<architecture>-<metric>.toml`` is
the preset the benchmark and ``train`` use for that ``Edit_`` model; ``configs/main.toml`` is the main job's.

A run resolves as defaults <- preset <- the user's settings (``--config`` file <- ``--set`` <- explicit flags):
an explicit setting always wins, and :attr:`Resolved.overridden` says where it overrode the preset. The
paper's recorded anchor takes no preset (its tables are the paper's).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomllib

from editfollower.config import (
    ARCHITECTURE_OPTIONS,
    SECTIONS,
    ConfigError,
    ModelConfig,
    RunConfig,
    TrainConfig,
    check_type,
)

#: Where the preset files live (package data).
PRESET_DIR = Path(__file__).parent / "configs"
#: Nested settings: section (``model``, ``train``, ``windows``) -> field -> value.
Settings = dict[str, dict[str, Any]]
#: The keys of a preset file outside its sections.
PRESET_KEYS = ("cites", "warm_start", "measured_on", "job", *SECTIONS)
#: The keys of a preset's ``[job]``.
JOB_KEYS = ("models", "metrics", "seeds", "budget_minutes")
#: The fields a preset or the user cannot set: ``--model`` and ``--courtesy`` say them.
FIXED = {"model": ("name", "conditioned", "metric")}


@dataclass(frozen=True)
class Preset:
    """One preset file: its name (path under ``configs/`` without ``.toml``), the section it cites, whether an
    ``Edit_`` run starts from its baseline, what it was measured on, its job and its settings."""

    name: str
    cites: str
    settings: Settings
    warm_start: bool = False
    measured_on: dict[str, Any] = field(default_factory=dict)
    job: dict[str, Any] = field(default_factory=dict)

    def fits(self, model_options: Mapping[str, Any]) -> bool:
        """Whether a run with the ModelConfig fields ``model_options`` (the rest at their defaults) is built as
        the architecture the preset was measured on."""
        defaults = {f.name: f.default for f in dataclasses.fields(ModelConfig)}
        return all(model_options.get(k, defaults[k]) == v for k, v in self.measured_on.items())


def check_settings(settings: Mapping[str, Any], source: str) -> Settings:
    """``settings`` as nested sections whose keys are all fields; one ConfigError naming ``source`` otherwise."""
    checked: Settings = {}
    for section, values in settings.items():
        if section not in SECTIONS or not isinstance(values, Mapping):
            raise ConfigError(f"{source}: unknown section {section!r}; sections: {', '.join(SECTIONS)}")
        names = {f.name for f in dataclasses.fields(SECTIONS[section])}
        for key in values:
            if key not in names or key in FIXED.get(section, ()):
                raise ConfigError(f"{source}: unknown setting {section}.{key}")
            check_type(SECTIONS[section], key, values[key], source)
        checked[section] = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    return checked


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a dict; a missing or malformed one is one ConfigError naming it."""
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except OSError as error:
        raise ConfigError(f"{path}: cannot read ({error.strerror or error})") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: not valid TOML ({error})") from None


def load_preset(name: str) -> Preset:
    """The preset ``name`` (``main``, ``benchmark/lstm-headway``) or a preset file's path."""
    path = Path(name) if name.endswith(".toml") else PRESET_DIR / f"{name}.toml"
    if not path.is_file():
        raise ConfigError(f"unknown preset {name!r}; presets: {', '.join(preset_names())}")
    data = read_toml(path)
    unknown = [k for k in data if k not in PRESET_KEYS]
    if unknown:
        raise ConfigError(f"{path}: unknown key {unknown[0]!r}; a preset holds {', '.join(PRESET_KEYS)}")
    if not isinstance(data.get("cites"), str) or not data["cites"].startswith("docs/results.md#"):
        raise ConfigError(f"{path}: cites must name the docs/results.md section that measured it")
    job = dict(data.get("job", {}))
    if any(k not in JOB_KEYS for k in job):
        raise ConfigError(f"{path}: unknown [job] key; a job holds {', '.join(JOB_KEYS)}")
    measured_on = dict(data.get("measured_on", {}))
    check_settings({"model": measured_on}, str(path))
    settings = check_settings({k: data[k] for k in SECTIONS if k in data}, str(path))
    key = path.relative_to(PRESET_DIR).with_suffix("").as_posix() if path.is_relative_to(PRESET_DIR) else str(path)
    preset = Preset(key, data["cites"], settings, bool(data.get("warm_start", False)), measured_on, job)
    cell = key.removeprefix("benchmark/").split("-") if key.startswith("benchmark/") else ["lstm_idm", "headway"]
    try:  # every value in range, as a run of its cell would build it
        start = {"train": {"warm_start": "baseline/model.pt"}} if preset.warm_start else {}
        build(merge({"model": measured_on}, settings, start), cell[0], cell[-1])
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from None
    return preset


def preset_names() -> list[str]:
    """Every shipped preset's name."""
    return sorted(p.relative_to(PRESET_DIR).with_suffix("").as_posix() for p in PRESET_DIR.rglob("*.toml"))


def cell_preset(name: str, metric: str | None) -> Preset | None:
    """The benchmark's preset for the ``Edit_`` model of architecture ``name`` and ``metric`` (None for a
    baseline: baselines train with the shared settings)."""
    if metric is None or not (PRESET_DIR / "benchmark" / f"{name}-{metric}.toml").is_file():
        return None
    return load_preset(f"benchmark/{name}-{metric}")


def merge(*layers: Mapping[str, Mapping[str, Any]]) -> Settings:
    """The nested settings of ``layers``, each over the ones before it."""
    merged: Settings = {}
    for layer in layers:
        for section, values in layer.items():
            merged.setdefault(section, {}).update(values)
    return merged


def own_options(name: str, options: Mapping[str, Any]) -> dict[str, Any]:
    """The ModelConfig fields of ``options`` that architecture ``name`` reads (:data:`ARCHITECTURE_OPTIONS`)."""
    return {k: v for k, v in options.items() if name in ARCHITECTURE_OPTIONS.get(k, (name,))}


def build(settings: Mapping[str, Mapping[str, Any]], name: str, metric: str | None) -> RunConfig:
    """The RunConfig of architecture ``name`` (``Edit_`` of ``metric``, None: the baseline) with ``settings``
    (model fields the architecture does not read are left out)."""
    model = own_options(name, settings.get("model", {}))
    try:
        return RunConfig(
            ModelConfig(name, conditioned=metric is not None, metric=metric, **model),
            TrainConfig(**settings.get("train", {})),
            SECTIONS["windows"](**settings.get("windows", {})),
        )
    except TypeError as error:
        raise ConfigError(str(error)) from None


@dataclass(frozen=True)
class Resolved:
    """A resolved run: its configuration, the preset it took (None: none), whether it starts from its same-seed
    baseline, and the user's settings that overrode the preset's (``train.lr=0.01 (preset 0.003)``)."""

    run: RunConfig
    preset: Preset | None = None
    warm_start: bool = False
    overridden: tuple[str, ...] = ()

    def describe(self) -> str:
        """One line: the preset and every explicit setting over it."""
        if self.preset is None:
            return "no preset"
        text = f"preset {self.preset.name} ({self.preset.cites})" + (", warm start" if self.warm_start else "")
        return text + (f"; explicit settings over it: {', '.join(self.overridden)}" if self.overridden else "")


def resolve(
    name: str,
    metric: str | None,
    user: Mapping[str, Mapping[str, Any]] | None = None,
    *,
    preset: Preset | bool | None = True,
    shared: Mapping[str, Mapping[str, Any]] | None = None,
    baseline: str = "baseline/model.pt",
) -> Resolved:
    """The run of architecture ``name`` (``Edit_`` of ``metric``; None: the baseline): defaults <- ``shared`` (a
    job's settings) <- the preset <- ``user`` (explicit settings, which win).

    ``preset``: True: the benchmark's preset of the cell (:func:`cell_preset`), taken only by a history-anchored
    run built as it was measured on (:meth:`Preset.fits`); False: none; a Preset: that one, as it is.
    ``baseline``: the ``model.pt`` an ``Edit_`` run of a warm-starting preset starts from (unless ``user`` names
    one).
    """
    user, shared = check_settings(user or {}, "settings"), check_settings(shared or {}, "settings")
    asked = merge(shared, user)
    chosen: Preset | None = None
    if preset is True:
        chosen = cell_preset(name, metric)
        anchor = asked.get("train", {}).get("anchor", TrainConfig.anchor)
        if chosen is not None and (anchor != "history" or not chosen.fits(own_options(name, asked.get("model", {})))):
            chosen = None
    elif isinstance(preset, Preset):
        chosen = preset
    own = chosen.settings if chosen is not None else {}
    overridden = tuple(
        f"{section}.{k}={_text(v)} (preset {_text(own[section][k])})"
        for section, values in user.items()
        for k, v in values.items()
        if k in own.get(section, {}) and own[section][k] != v
    )
    warm = bool(chosen is not None and chosen.warm_start and metric is not None)
    start = {"train": {"warm_start": baseline}} if warm else {}
    run = build(merge(shared, own, start, user), name, metric)
    return Resolved(run, chosen, warm, overridden)


def baseline_settings(settings: Mapping[str, Mapping[str, Any]]) -> Settings:
    """The settings a warm start's baseline trains with: ``settings`` without the jerk term (the comfort terms
    are the ``Edit_`` runs')."""
    return {
        section: {k: v for k, v in values.items() if (section, k) != ("train", "jerk_weight")}
        for section, values in settings.items()
    }


def differences(run: RunConfig) -> list[str]:
    """``section.field=value`` for every field of ``run`` that differs from the defaults of its architecture."""
    default = RunConfig(ModelConfig(run.model.name, run.model.conditioned, run.model.metric)).to_dict()
    return [
        f"{section}.{k}={_text(v)}"
        for section, values in run.to_dict().items()
        for k, v in values.items()
        if default[section].get(k) != v
    ]


def _text(value: Any) -> str:
    """A setting as the command line writes it: ``0.5,1.75``, ``20``, ``True``, ``relative``."""
    if isinstance(value, list | tuple):
        return ",".join(_text(v) for v in value)
    return f"{value:g}" if isinstance(value, float) else str(value)
