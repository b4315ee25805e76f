"""The run configuration's command-line flags, generated from the fields of :mod:`editfollower.config`, and the
user's settings they give: ``--config FILE.toml`` <- ``--set key=value`` <- explicit flags.

No torch here: ``editfollower --help`` and every parse run without it.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

from editfollower.config import SECTIONS, ConfigError, flag_name
from editfollower.presets import FIXED, Settings, check_settings, merge, read_toml

#: The field types a setting may have (the annotations of the config dataclasses) -> how a string reads as one.
_NONE = ("none", "null", "")


def _parse_bool(text: str) -> bool:
    lowered = text.strip().lower()
    if lowered not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
        raise ValueError(text)
    return lowered in ("true", "1", "yes", "on")


def _parse_pair(text: str) -> tuple[float, float]:
    lo, hi = (float(x) for x in text.split(","))
    return lo, hi


def field_kind(annotation: str) -> tuple[Any, bool]:
    """(reader of a string, may be None) for a dataclass annotation such as ``float | None``."""
    base = annotation.replace(" ", "")
    optional = base.endswith("|None")
    base = base.removesuffix("|None")
    readers = {"int": int, "float": float, "str": str, "bool": _parse_bool, "tuple[float,float]": _parse_pair}
    return readers[base], optional


def parse_value(section: str, key: str, text: str, source: str) -> Any:
    """``text`` read as the type of field ``section.key``; one ConfigError naming ``source`` and the field."""
    fields = {f.name: f for f in dataclasses.fields(SECTIONS[section])}
    reader, optional = field_kind(str(fields[key].type))
    if optional and text.strip().lower() in _NONE:
        return None
    try:
        return reader(text)
    except ValueError:
        raise ConfigError(f"{source}: {section}.{key}: cannot read {text!r} as {fields[key].type}") from None


def locate(key: str, source: str) -> tuple[str, str]:
    """``train.lr`` or bare ``lr`` (where one section has it) -> (section, field)."""
    if "." in key:
        section, name = key.split(".", 1)
        return section, name
    owners = [s for s, cls in SECTIONS.items() if key in {f.name for f in dataclasses.fields(cls)}]
    if len(owners) != 1:
        where = "no section has it" if not owners else f"ambiguous: {', '.join(owners)}"
        raise ConfigError(f"{source}: unknown setting {key!r} ({where}); write it as section.field")
    return owners[0], key


def parse_sets(pairs: Sequence[str]) -> Settings:
    """``--set`` pairs (``train.lr=0.01``, ``lr=0.01``) as nested settings."""
    settings: Settings = {}
    for pair in pairs:
        if "=" not in pair:
            raise ConfigError(f"--set {pair!r} is not KEY=VALUE")
        key, text = pair.split("=", 1)
        section, name = locate(key.strip(), "--set")
        if section not in SECTIONS or name not in {f.name for f in dataclasses.fields(SECTIONS[section])}:
            raise ConfigError(f"--set: unknown setting {key.strip()!r}")
        settings.setdefault(section, {})[name] = parse_value(section, name, text.strip(), "--set")
    return check_settings(settings, "--set")


def add_config_flags(parser: argparse.ArgumentParser, per_run: bool) -> None:
    """Every field of the run configuration as a flag (``per_run``: with the fields the benchmark sets per run,
    seeds, budget and warm start, and ``--no-preset``), with ``--config``, ``--set`` and ``--preset``; defaults
    and help come from the fields."""
    g = parser.add_argument_group("configuration (presets: configs/*.toml; a flag wins over --set, --config, preset)")
    g.add_argument("--config", metavar="FILE.toml", help="settings as [model], [train], [windows] tables")
    g.add_argument(
        "--set", dest="set_pairs", action="append", default=[], metavar="KEY=VALUE",
        help="any setting, as section.field=value (train.lr=0.01) or field=value where unambiguous (repeatable)",
    )  # fmt: skip
    g.add_argument("--preset", help="use this preset (main, benchmark/lstm-headway, or a .toml path)")
    if per_run:
        g.add_argument("--no-preset", dest="no_preset", action="store_true", help="use no preset")
    for section, cls in SECTIONS.items():
        group = parser.add_argument_group(f"{section} settings ({cls.__name__}; defaults in brackets)")
        for f in dataclasses.fields(cls):
            if f.metadata.get("flag", True) is False or (f.metadata.get("per_run") and not per_run):
                continue
            _add_field_flag(group, section, f)
    parser.add_argument(
        "--per-event", dest="model.idm_per_step", action="store_const", const=False,
        help="lstm_idm: one IDM parameter set per event (the same as --no-idm-per-step)",
    )  # fmt: skip


def _add_field_flag(group: Any, section: str, f: dataclasses.Field) -> None:
    """One field's flag, its value landing in ``section.field`` (None when not given)."""
    meta = f.metadata
    reader, _ = field_kind(str(f.type))
    default = f.default if not isinstance(f.default, tuple) else ",".join(f"{v:g}" for v in f.default)
    shown = "none" if default is None else (f"{default:g}" if isinstance(default, float) else default)
    text = meta["help"] + (f" ({', '.join(meta['only'])} only)" if "only" in meta else "") + f" [{shown}]"
    options: dict[str, Any] = {"dest": f"{section}.{f.name}", "default": None, "help": text.replace("%", "%%")}
    if reader is _parse_bool:
        options["action"] = argparse.BooleanOptionalAction
    else:
        options["type"] = _flag_reader(section, f.name)
        options["metavar"] = "LO,HI" if reader is _parse_pair else f.name.upper()
    if "choices" in meta:
        options["choices"], options["type"] = meta["choices"], str
        options.pop("metavar")
    group.add_argument(flag_name(f.name), **options)


def _flag_reader(section: str, name: str) -> Callable[[str], Any]:
    """argparse's ``type`` for a field: the string read as the field's type, a clear error otherwise. Its range
    is checked where the configuration is built (:func:`~editfollower.config.check_field`, before any work), so
    a flag, ``--set``, ``--config`` and a stored checkpoint are refused alike, with the same message."""

    def read(text: str) -> Any:
        try:
            return parse_value(section, name, text, flag_name(name))
        except ConfigError as error:
            raise argparse.ArgumentTypeError(str(error)) from None

    return read


def number(
    kind: type, low: float | None = None, high: float | None = None, above: float | None = None
) -> Callable[[str], Any]:
    """argparse's ``type`` for a flag outside the run configuration: an ``int`` or a finite ``float`` with
    ``low <= value <= high`` (``above``: an exclusive lower bound); NaN and infinities are refused, one clear
    error (argparse's exit 2) each."""

    def read(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"not {'a whole number' if kind is int else 'a number'}: {text!r}"
            ) from None
        if isinstance(value, float) and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        if low is not None and not value >= low:
            raise argparse.ArgumentTypeError(f"must be at least {low:g}, got {text!r}")
        if above is not None and not value > above:
            raise argparse.ArgumentTypeError(f"must be above {above:g}, got {text!r}")
        if high is not None and not value <= high:
            raise argparse.ArgumentTypeError(f"must be at most {high:g}, got {text!r}")
        return value

    return read


def settings_from_args(args: argparse.Namespace) -> Settings:
    """The user's settings: the ``--config`` file's, then ``--set``'s, then every flag given (each over the ones
    before it)."""
    layers: list[Settings] = []
    if getattr(args, "config", None):
        layers.append(check_settings(_config_file(args), args.config))
    layers.append(parse_sets(getattr(args, "set_pairs", [])))
    flags: Settings = {}
    for dest, value in vars(args).items():
        section, _, name = dest.partition(".")
        if section in SECTIONS and name and value is not None:
            flags.setdefault(section, {})[name] = value
    layers.append(flags)
    return merge(*layers)


def _config_file(args: argparse.Namespace) -> dict[str, Any]:
    """The ``--config`` file's tables; the model it names (a run's ``config.toml`` does) must be the one that
    ``--model`` and ``--courtesy`` say, and is left to them."""
    data = read_toml(args.config)
    model = dict(data.get("model", {}))
    named = {k: model.pop(k) for k in FIXED["model"] if k in model}
    if named:
        metric = named.get("metric") if named.get("conditioned", named.get("metric") is not None) else None
        asked = (getattr(args, "model", None), getattr(args, "courtesy", "none").lower())
        if asked[0] is None or (named.get("name", asked[0]), metric or "none") != asked:
            shown = f"{named.get('name')} {metric or 'baseline'}"
            raise ConfigError(f"{args.config}: it names the model {shown}; give it as --model and --courtesy")
    return {**data, "model": model} if "model" in data else data
