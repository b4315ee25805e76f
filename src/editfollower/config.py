"""The one run configuration: the architecture, the training and the windows of a run, as frozen dataclasses.

Every field is written once, here, with its help text (units included) and its kind in
``dataclasses.field(metadata=...)``: the CLI's flags (:mod:`editfollower.cli_config`), the checks of
``__post_init__``, the stored form in checkpoints and run directories, and the derived name lists
(:data:`ARCHITECTURE_OPTIONS`, :attr:`TrainConfig.EDIT_ONLY`, :attr:`TrainConfig.LOSS_WEIGHTS`) all read it.
:func:`load_run_config` is the one reader of a stored configuration and holds every migration of older files.

Metadata keys: ``help`` (the flag's help, units in brackets), ``choices``, ``min`` (inclusive lower bound),
``above`` (exclusive lower bound), ``max`` (inclusive upper bound: what a stored or given size, rate or duration
may claim before anything is allocated for it), ``weight`` (a loss weight: finite and >= 0), ``edit_only`` (read by an
``Edit_`` model's training only), ``only`` (the architectures that read the field), ``flag`` (False: no
command-line flag, set by ``--model``/``--courtesy``), ``per_run`` (set per run by the benchmark, not shared).

This module imports no torch, so that the command line parses without it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from editfollower.core.errors import EditFollowerError
from editfollower.core.names import display_name

#: The psi metrics, in table order (:func:`editfollower.core.discourtesy.discourtesy` computes them).
METRICS: tuple[str, ...] = ("speed", "acceleration", "jerk", "headway")
#: The psi options of :func:`editfollower.core.discourtesy.discourtesy`.
MODES: tuple[str, ...] = ("magnitude", "paper")
#: What an ``Edit_`` model's requests are factors of (:func:`editfollower.training.losses.request_anchor`).
ANCHORS: tuple[str, ...] = ("history", "recorded")
#: How the kept checkpoint is chosen (:mod:`editfollower.training.train`, "Selection").
SELECTIONS: tuple[str, ...] = ("knob", "loss")
#: How an Edit_ model reads a request (:attr:`ModelConfig.request`).
REQUESTS: tuple[str, ...] = ("relative", "absolute")
#: The request an architecture's Edit_ model reads unless told otherwise: relative where it was measured to pay
#: (docs/results.md: Edit_IDM, "Edit_IDM relative to the observed style").
DEFAULT_REQUEST: dict[str, str] = {
    "idm": "relative",
    "lstm": "absolute",
    "lstm_idm": "absolute",
    "transformer": "absolute",
}
HZ = 10.0  # [1/s] default model rate
HISTORY_S = 4.0  # [s]
HORIZON_S = 11.0  # [s]

# The largest values a run's settings may claim (field metadata ``max``): a stored checkpoint or a flag beyond them
# is refused before anything is allocated for it, so a small file cannot ask for gigabytes.
MAX_WIDTH = 4096  # hidden size, knob-branch width
MAX_LAYERS = 16
MAX_HEADS = 64
MAX_HZ = 1000.0  # [1/s]
MAX_HISTORY_S = 60.0  # [s]
MAX_HORIZON_S = 120.0  # [s], also the stride's bound
MAX_SMOOTH = 1001  # [samples]
MAX_EPOCHS = 1_000_000
MAX_BATCH = 1_000_000  # windows per step
MAX_WINDOWS = 1_000_000_000
MAX_EXTRA_REQUESTS = 100
MAX_BUDGET_MINUTES = 1e6  # [min]
MAX_SEED = 2**32 - 1  # numpy's and torch's seed range, alike on every platform


class ConfigError(EditFollowerError, ValueError):
    """A configuration value out of its range, an unknown key, or a configuration file that cannot be read."""


def setting(default: Any, help: str, **facts: Any) -> Any:
    """A dataclass field with its help text and facts (see the module docstring) as metadata."""
    return field(default=default, metadata={"help": help, **facts})


def flag_name(name: str) -> str:
    """``knob_weight`` -> ``--knob-weight``: the flag of a field."""
    return "--" + name.replace("_", "-")


def _shown(bound: float) -> str:
    """A bound as a person reads it: an int whole (4294967295), a float short (0.5)."""
    return str(bound) if isinstance(bound, int) else f"{bound:g}"


def check_field(f: dataclasses.Field, value: Any) -> None:
    """The range, choice, weight and finiteness checks that field ``f``'s metadata declares, on ``value`` (already
    of the field's type); one ConfigError naming the field and its flag. Every config dataclass runs it when built,
    so a flag, ``--set``, ``--config`` and a stored checkpoint or run are refused alike, with the same message."""
    meta, where = f.metadata, f"{f.name} ({flag_name(f.name)})"
    if value is None:
        return
    if "choices" in meta and value not in meta["choices"]:
        what = meta.get("what", "value")
        raise ConfigError(f"{where}: unknown {what} {value!r}; choose one of {', '.join(meta['choices'])}")
    numbers = value if isinstance(value, tuple | list) else (value,)
    finite = all(math.isfinite(v) for v in numbers if isinstance(v, float))
    if meta.get("weight") and not (finite and value >= 0):
        raise ConfigError(f"{where} must be a finite number >= 0 (a loss weight), got {value:g}")
    if not finite:
        raise ConfigError(f"{where} must be a finite number, got {value!r}")
    if "min" in meta and not value >= meta["min"]:
        raise ConfigError(f"{where} must be at least {_shown(meta['min'])}, got {value!r}")
    if "above" in meta and not value > meta["above"]:
        raise ConfigError(f"{where} must be above {_shown(meta['above'])}, got {value!r}")
    if "max" in meta and not value <= meta["max"]:
        raise ConfigError(f"{where} must be at most {_shown(meta['max'])}, got {value!r}")


def _check_fields(config: Any) -> None:
    """Every field of a config dataclass: of its annotated type (:func:`check_type`), then :func:`check_field`."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        check_type(type(config), f.name, value, type(config).__name__)
        check_field(f, value)


#: The annotations of the config fields -> the Python types a stored or written value may have.
_TYPES: dict[str, tuple[type, ...]] = {
    "int": (int,),
    "float": (int, float),
    "str": (str,),
    "bool": (bool,),
    "tuple[float,float]": (tuple, list),
}


def check_type(cls: type, name: str, value: Any, source: str) -> None:
    """Refuse a value of field ``name`` of dataclass ``cls`` that is not of its annotated type (one ConfigError
    naming ``source``); ints stand for floats, never booleans for numbers."""
    annotation = str(next(f.type for f in dataclasses.fields(cls) if f.name == name)).replace(" ", "")
    base = annotation.removesuffix("|None")
    if value is None and base != annotation:
        return
    kinds = _TYPES.get(base, (object,))
    ok = isinstance(value, kinds) and not (isinstance(value, bool) and bool not in kinds)
    if ok and base.startswith("tuple"):
        ok = len(value) == 2 and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
    if not ok:
        kind = annotation.replace("|", " | ")
        raise ConfigError(f"{source}: {name} ({flag_name(name)}) must be {kind}, got {value!r}")


def names_with(cls: type, key: str) -> tuple[str, ...]:
    """The fields of dataclass ``cls`` whose metadata holds ``key`` (truthy)."""
    return tuple(f.name for f in dataclasses.fields(cls) if f.metadata.get(key))


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of a model; stored in every checkpoint, enough to rebuild it (help texts: the fields').

    ``idm_per_step``: per step, the knob of the paper's speed, acceleration and jerk metrics is stronger, since
    one IDM parameter set per event cannot change a horizon's speed variation in one consistent direction.
    ``knob_branch``: a network of its own (:mod:`editfollower.models.knob_branch`) moves the baseline network's
    command (``lstm``, ``transformer``) or IDM parameters (``lstm_idm``) by the relative request, while the
    baseline network reads no psi; with a branch the request is relative, and at factor 1 the model is its
    baseline network.
    """

    name: str = field(metadata={"help": "registry key (idm, lstm, lstm_idm, transformer)", "flag": False})
    conditioned: bool = setting(False, "the Edit_ variant (psi as input and a courtesy loss)", flag=False)
    metric: str | None = setting(None, "the psi metric an Edit_ model obeys", flag=False)
    hidden: int = setting(64, "LSTM hidden size / Transformer width", min=1, max=MAX_WIDTH)
    layers: int = setting(1, "encoder layers", min=1, max=MAX_LAYERS)
    decoder_layers: int = setting(1, "Transformer decoder layers", min=1, max=MAX_LAYERS, only=("transformer",))
    heads: int = setting(4, "Transformer attention heads", min=1, max=MAX_HEADS, only=("transformer",))
    idm_per_step: bool = setting(
        True, "an LSTM cell re-estimates the IDM parameters at every horizon step (off: once per event)",
        only=("lstm_idm",),
    )  # fmt: skip
    idm_step_correction: bool = setting(
        True, "per-step: the cell corrects the event's IDM parameters (off: re-estimates them from its state)",
        only=("lstm_idm",),
    )  # fmt: skip
    dropout: float = setting(0.0, "dropout probability inside the networks", min=0.0, max=1.0)
    psi_scale: str = setting(
        "log", "psi standardized as log psi (every metric positive, right-skewed) or linear (the paper's)",
        choices=("log", "linear"),
    )  # fmt: skip
    cah: bool = setting(
        False, "drive the ACC model (IDM with the constant-acceleration heuristic), not the plain IDM",
        only=("idm", "lstm_idm"),
    )  # fmt: skip
    request: str | None = setting(
        None, "Edit_: the request relative to the style the history shows, or absolute [per architecture: "
        + ", ".join(f"{k} {v}" for k, v in DEFAULT_REQUEST.items()) + "; relative with a knob branch]",
        choices=REQUESTS, edit_only=True,
    )  # fmt: skip
    knob_branch: int = setting(
        0, "Edit_: width of a knob branch that moves the baseline network's command (lstm_idm: its IDM "
        "parameters); 0 = psi is a network input", min=0, max=MAX_WIDTH, edit_only=True,
        only=("lstm", "lstm_idm", "transformer"),
    )  # fmt: skip

    def __post_init__(self) -> None:
        if isinstance(self.knob_branch, bool) or not isinstance(self.knob_branch, int) or self.knob_branch < 0:
            raise ConfigError(f"knob_branch (--knob-branch) must be a width >= 0, got {self.knob_branch!r}")
        if not self.conditioned:  # a baseline has no knob: one canonical value
            object.__setattr__(self, "knob_branch", 0)
        if self.request is None and self.knob_branch:
            object.__setattr__(self, "request", "relative")
        if self.request is None or not self.conditioned:  # a baseline reads no request: one canonical value
            object.__setattr__(self, "request", DEFAULT_REQUEST.get(self.name, "absolute"))
        if self.request not in REQUESTS:
            raise ConfigError(f"request must be one of {', '.join(REQUESTS)}, got {self.request!r}")
        if self.conditioned and self.metric not in METRICS:
            raise ConfigError(f"an Edit_ model needs a psi metric, one of {', '.join(METRICS)}; got {self.metric!r}")
        if not self.conditioned and self.metric is not None:
            object.__setattr__(self, "metric", None)
        if not (self.name == "lstm_idm" and self.idm_per_step):  # read by per-step lstm_idm only: one value
            object.__setattr__(self, "idm_step_correction", True)
        if self.psi_scale not in ("log", "linear"):
            raise ConfigError(f"psi_scale must be 'log' or 'linear', got {self.psi_scale!r}")
        _check_fields(self)
        if self.name == "transformer" and self.hidden % self.heads:
            raise ConfigError(f"hidden (--hidden) {self.hidden} must be a multiple of heads (--heads) {self.heads}")
        if self.knob_branch:
            correcting = self.name == "lstm_idm" and self.idm_per_step and self.idm_step_correction
            if not (correcting or self.name in ("lstm", "transformer")):
                raise ConfigError(
                    "a knob branch is built for lstm, transformer and the per-step (correcting) lstm_idm only"
                )
            if self.request != "relative":
                raise ConfigError("a knob branch reads the request relative to the observed style: request='relative'")

    @property
    def display_name(self) -> str:
        """The table name: ``IDM``, ``LSTM``, ``LSTM_IDM``, ``Transformer`` (the paper's), ``Edit_`` before it for
        the conditioned variant (``Edit_IDM``, ``Edit_LSTM_IDM``...)."""
        return display_name(self.name, self.conditioned)

    @property
    def coolness(self) -> float:
        """The ``coolness`` an IDM-driven model passes to :func:`~editfollower.core.physics.idm_acceleration`."""
        from editfollower.core.physics import COOLNESS  # torch: only when a model is driven

        return COOLNESS if self.cah else 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`, with the migrations of older files (part of :func:`load_run_config`): a
        stored ``Edit_`` config without ``request`` (older than it) loads as ``absolute``, what it was trained
        with; Edit_IDM's earlier name of the field, ``idm_request``, is read as ``request``; a stored per-step
        ``lstm_idm`` config without ``idm_step_correction`` as False. TypeError or ValueError if malformed."""
        data = dict(data)
        if "idm_request" in data:
            data.setdefault("request", data.pop("idm_request"))
        elif data.get("conditioned") and "request" not in data:
            data["request"] = "absolute"
        if data.get("name") == "lstm_idm" and data.get("idm_per_step", True):
            data.setdefault("idm_step_correction", False)
        return cls(**data)


#: ModelConfig fields that only some architectures read -> those architectures (elsewhere the field is ignored,
#: so the CLI refuses it and the benchmark leaves it at its default).
ARCHITECTURE_OPTIONS: dict[str, tuple[str, ...]] = {
    f.name: f.metadata["only"] for f in dataclasses.fields(ModelConfig) if "only" in f.metadata
}


@dataclass(frozen=True)
class WindowConfig:
    """How events become training and evaluation windows (:func:`editfollower.data.windows.make_windows`), and the
    psi options of their labels; a trained model is read with the same ones."""

    hz: float = setting(HZ, "model rate [1/s]", above=0.0, max=MAX_HZ)
    history_s: float = setting(HISTORY_S, "history the model begins from [s]", above=0.0, max=MAX_HISTORY_S)
    horizon_s: float = setting(HORIZON_S, "horizon the model drives [s]", above=0.0, max=MAX_HORIZON_S)
    stride_s: float = setting(1.0, "training window stride [s]", above=0.0, max=MAX_HORIZON_S)
    courtesy_mode: str = setting("magnitude", "psi option of the labels", choices=MODES)
    smooth: int = setting(1, "psi smoothing window [samples], odd", min=1, max=MAX_SMOOTH)

    def __post_init__(self) -> None:
        _check_fields(self)
        if self.smooth % 2 == 0:  # a centred window
            raise ConfigError(f"smooth (--smooth) must be odd, got {self.smooth}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form."""
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class TrainConfig:
    """Everything besides the architecture and the windows that decides a training run's numbers (help texts:
    the fields'; :mod:`editfollower.training.train` describes the anchor, the selection and the budget)."""

    epochs: int = setting(30, "most epochs", min=1, max=MAX_EPOCHS)
    batch_size: int = setting(128, "windows per optimizer step (the global batch under torchrun)", min=1, max=MAX_BATCH)
    lr: float = setting(1e-3, "network learning rate (IDM parameter heads learn 10x faster)", above=0.0, max=1.0)
    grad_clip: float = setting(1.0, "gradient-norm bound", above=0.0)
    patience: int = setting(15, "epochs without validation improvement before stopping", min=1, max=MAX_EPOCHS)
    seed: int = setting(0, "weights, shuffling and psi requests seed", min=0, max=MAX_SEED, per_run=True)
    split_seed: int = setting(0, "grouped split seed", min=0, max=MAX_SEED, per_run=True)
    alpha: float = setting(10.0, "courtesy loss weight", weight=True, edit_only=True)
    request_range: tuple[float, float] = setting(
        (0.5, 1.5), "extra psi request factors LO,HI around the anchor", edit_only=True
    )
    extra_requests: int = setting(
        5,
        "extra psi requests per window (each one more rollout; 0 = the paper's recipe)",
        min=0,
        max=MAX_EXTRA_REQUESTS,
        edit_only=True,
    )
    budget_minutes: float | None = setting(
        None,
        "stop starting epochs after this training wall time [min] (none: no limit)",
        above=0.0,
        max=MAX_BUDGET_MINUTES,
        per_run=True,
    )
    device: str = setting("cpu", "cpu, cuda or cuda:N (under torchrun each rank takes cuda:LOCAL_RANK)")
    max_windows: int | None = setting(
        None, "cap on training windows, for quick runs (none: all)", min=1, max=MAX_WINDOWS
    )
    knob_weight: float = setting(
        10.0, "weight of the knob term (behaved psi moves as the request did), 0 = the paper's recipe",
        weight=True, edit_only=True,
    )  # fmt: skip
    rank_weight: float = setting(10.0, "weight of the knob-direction hinge", weight=True, edit_only=True)
    selection: str = setting(
        "knob", "kept epoch: validation loss x (1 + knob and comfort shortfall on a validation sweep), or loss alone",
        choices=SELECTIONS, what="selection", edit_only=True,
    )  # fmt: skip
    anchor: str = setting(
        "history", "Edit_ requests are factors of: history = the calibrated psi of each window's own history "
        "(leak-free), recorded = the recorded horizon's psi (the paper's recipe)", choices=ANCHORS, what="psi anchor",
        edit_only=True,
    )  # fmt: skip
    warm_start: str | None = setting(
        None, "Edit_: start from this trained baseline's model.pt (same model, events, split, max_windows)",
        edit_only=True, per_run=True,
    )  # fmt: skip
    comfort_weight: float = setting(
        0.0, "weight of the comfort term of the knob's other settings, 0 = off", weight=True, edit_only=True
    )
    jerk_weight: float = setting(0.0, "weight of the mean square jerk of the rollouts [m^2/s^6], 0 = off", weight=True)
    knob_only: bool = setting(
        False, "with a warm start: only the psi weights learn (request relative: the baseline at factor 1)",
        edit_only=True,
    )  # fmt: skip
    knob_safety_weight: float = setting(
        0.0, "weight of the extra requests' safety per window, with late braking (DRAC over 2 m/s^2), 0 = off",
        weight=True, edit_only=True,
    )  # fmt: skip

    #: Settings that only an ``Edit_`` model's training reads (a baseline's loss has no psi, and it always keeps
    #: the epoch of lowest validation loss).
    EDIT_ONLY: ClassVar[tuple[str, ...]]
    #: Settings that weight a loss term: a negative one would train the model to seek what the term penalises.
    LOSS_WEIGHTS: ClassVar[tuple[str, ...]]

    def __post_init__(self) -> None:
        _check_fields(self)
        lo, hi = self.request_range
        if not 0 < lo <= hi:
            raise ConfigError(f"request_range (--request-range) needs 0 < LO <= HI, got {lo:g},{hi:g}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form."""
        data = dataclasses.asdict(self)
        data["request_range"] = list(self.request_range)
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict` with the migrations of older files (part of :func:`load_run_config`):
        unknown keys are a TypeError; a dict from before the anchor existed was trained on the recorded psi, one
        from before the comfort terms, the knob-only training or the knob safety without them."""
        data = dict(data)
        data.setdefault("anchor", "recorded")
        if "request_range" in data:
            data["request_range"] = tuple(data["request_range"])
        return cls(**data)


TrainConfig.EDIT_ONLY = names_with(TrainConfig, "edit_only")
TrainConfig.LOSS_WEIGHTS = names_with(TrainConfig, "weight")
#: The sections of a :class:`RunConfig` and their classes.
SECTIONS: dict[str, type] = {"model": ModelConfig, "train": TrainConfig, "windows": WindowConfig}


@dataclass(frozen=True)
class RunConfig:
    """One run: the architecture, the training and the windows; what crosses every module boundary and what a
    checkpoint and a run directory store."""

    model: ModelConfig
    train: TrainConfig = field(default_factory=TrainConfig)
    windows: WindowConfig = field(default_factory=WindowConfig)

    def __post_init__(self) -> None:
        if self.train.warm_start is not None and not self.model.conditioned:
            raise ConfigError("a warm start is for Edit_ models (a baseline starts afresh)")
        if self.train.knob_only and self.model.conditioned and self.train.warm_start is None:
            raise ConfigError("knob_only trains the psi weights of a warm start: give warm_start too")

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form: ``{"model": ..., "train": ..., "windows": ...}``."""
        return {"model": self.model.to_dict(), "train": self.train.to_dict(), "windows": self.windows.to_dict()}


def load_run_config(stored: Mapping[str, Any], source: str | Path = "configuration") -> RunConfig:
    """The one reader of a stored configuration, with every migration of older files.

    ``stored`` holds ``run_config`` (:meth:`RunConfig.to_dict`), or, as files before it did, ``model_config`` and
    ``train_config`` (the windows' fields inside the latter; absent ones take the defaults they were trained
    with). Raises one ConfigError naming ``source`` when a value is unknown or out of range.
    """
    try:
        sections = [stored.get("run_config"), stored.get("model_config"), stored.get("train_config")]
        for name, value in zip(("run_config", "model_config", "train_config"), sections, strict=True):
            if value is not None and not isinstance(value, Mapping):
                raise ConfigError(f"{name} is a {type(value).__name__}, not a table of settings")
        if "run_config" in stored:
            for name in ("model", "train", "windows"):
                if not isinstance(stored["run_config"].get(name, {}), Mapping):
                    raise ConfigError(
                        f"run_config's {name} is a {type(stored['run_config'][name]).__name__}, not a table"
                    )
            run = dict(stored["run_config"])
            model, train, windows = dict(run["model"]), dict(run.get("train", {})), dict(run.get("windows", {}))
        else:
            model, train = dict(stored["model_config"]), dict(stored.get("train_config") or {})
            names = [f.name for f in dataclasses.fields(WindowConfig)]
            windows = {k: train.pop(k) for k in names if k in train}
        return RunConfig(ModelConfig.from_dict(model), TrainConfig.from_dict(train), WindowConfig(**windows))
    except (KeyError, TypeError, ValueError) as error:
        detail = (str(error).strip().splitlines() or [type(error).__name__])[0]
        raise ConfigError(f"{source}: stored configuration cannot be read ({detail})") from None


def _toml_value(value: Any) -> str:
    """One TOML value: a string, a bool, an int, a float (``repr``: the exact number back) or a list of them."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value) if math.isfinite(value) else ("nan" if value != value else ("inf" if value > 0 else "-inf"))
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")


def toml_text(sections: Mapping[str, Mapping[str, Any]], header: str = "", top: Mapping[str, Any] | None = None) -> str:
    """A TOML document of flat tables (``[model]``, ``[train]``...), ``top`` keys first and ``header`` as comment
    lines; None values are left out (every field that may be None defaults to None)."""
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    lines += [f"{k} = {_toml_value(v)}" for k, v in (top or {}).items() if v is not None]
    for name, table in sections.items():
        lines += ["", f"[{name}]"] + [f"{k} = {_toml_value(v)}" for k, v in table.items() if v is not None]
    return "\n".join(lines).lstrip("\n") + "\n"
