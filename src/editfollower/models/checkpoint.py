"""Save and load a trained model: one file with weights, full config, normalization and psi statistics, dataset
fingerprint and package version; enough to rebuild the model with nothing else.

Used by training, evaluation and the ACC Follower alike, so deployment never imports the trainer. Files are
written atomically (temporary file + rename) and read with ``torch.load(weights_only=True)``, which cannot run
code from the file. A corrupt or truncated file, or a file that is not an editfollower checkpoint, is refused
with one clear error naming it, and so is one whose weights or statistics hold NaN or infinite numbers (a
diverged run, a damaged edit): such a model would command NaN.
"""

from __future__ import annotations

import hashlib
import math
import os
import pickle
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from editfollower import __version__
from editfollower.bundled import reference
from editfollower.config import ConfigError, ModelConfig, RunConfig, load_run_config
from editfollower.core.errors import DataError, SchemaError
from editfollower.core.files import atomic_write
from editfollower.core.types import Event
from editfollower.data.windows import Normalization
from editfollower.models import CarFollowingModel, build_model

FORMAT = "editfollower.checkpoint"
FORMAT_VERSION = 1


def dataset_fingerprint(events: Sequence[Event]) -> str:
    """BLAKE2b of every event's id, ``dt`` and arrays: equal fingerprints mean the same data, bit for bit.

    Each field is length-prefixed and arrays carry their dtype, so two different event lists never hash alike by
    shifting bytes from one field into the next.
    """
    digest = hashlib.blake2b(digest_size=16)

    def feed(data: bytes) -> None:
        digest.update(len(data).to_bytes(8, "little"))
        digest.update(data)

    feed(str(len(events)).encode())
    for event in events:
        feed(event.event_id.encode())
        feed(repr(float(event.dt)).encode())
        for name in ("gap", "v_follower", "v_leader"):
            array = np.ascontiguousarray(getattr(event, name))
            feed(array.dtype.str.encode())
            feed(array.tobytes())
    return digest.hexdigest()


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint: the model (in eval mode) and everything stored with it; ``run_config`` is what it was
    trained with (:func:`~editfollower.config.load_run_config`: older files migrated, nothing left to default)."""

    model: CarFollowingModel
    run_config: RunConfig
    normalization: Normalization
    fingerprint: str
    version: str
    extra: dict[str, Any]
    path: Path

    @property
    def config(self) -> ModelConfig:
        """The model's architecture (``run_config.model``)."""
        return self.run_config.model


def checkpoint_payload(
    model: CarFollowingModel,
    run: RunConfig | Mapping[str, Any],
    fingerprint: str,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The dict a checkpoint file holds (plain types and tensors only). ``run``: the run configuration, whose model
    is ``model.config``, or a stored training config (a dict as checkpoints held it before the run
    configuration, read through :func:`~editfollower.config.load_run_config`)."""
    if not isinstance(run, RunConfig):
        run = load_run_config({"model_config": model.config.to_dict(), "train_config": dict(run)}, "checkpoint_payload")
    if run.model != model.config:
        raise ValueError(f"checkpoint_payload: the run's model {run.model} is not the model's {model.config}")
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "package_version": __version__,
        "run_config": run.to_dict(),
        "normalization": model.normalization.to_dict(),
        "dataset_fingerprint": fingerprint,
        "state_dict": model.state_dict(),
        "extra": dict(extra or {}),
    }


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` (from :func:`checkpoint_payload`, possibly with training state) atomically.

    The data reach the disk (fsync) before the rename, so even a power cut leaves the old file or the new one.
    """

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as handle:
            torch.save(payload, handle)
            handle.flush()
            os.fsync(handle.fileno())

    return atomic_write(path, write, suffix=".pt")


#: Keys every checkpoint holds; a file without one of them is refused. Its configuration is ``run_config``, or in
#: a file from before it ``model_config`` and ``train_config``.
REQUIRED_KEYS = ("package_version", "normalization", "dataset_fingerprint", "state_dict")


def _check_archive(path: Path) -> None:
    """Refuse a file that is not a whole, uncorrupted zip archive (what ``torch.save`` writes).

    ``torch.load`` does not verify the archive's CRC-32 checksums, so a damaged tensor would load silently as other
    numbers; every member is checked here first (one extra read of the file).
    """
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError):
        with open(path, "rb") as handle:
            head = handle.read(4)
        if not head:
            raise DataError("checkpoint file is empty (a write that never finished?)", path) from None
        if head.startswith(b"PK"):
            raise DataError("checkpoint is truncated or corrupt (damaged zip archive)", path) from None
        raise DataError("not a checkpoint: not a torch zip archive (corrupt, or another kind of file)", path) from None
    if bad is not None:
        raise DataError(f"checkpoint is corrupt (checksum mismatch in {bad})", path)


def read_payload(path: str | Path) -> dict[str, Any]:
    """The raw dict of a checkpoint file, checked for the editfollower format stamp and the required keys.

    Raises:
        DataError: the file is missing, empty, truncated or corrupt. SchemaError: a readable torch file that is not
        an editfollower checkpoint (another program's, or another checkpoint format version).
    """
    path = Path(path)
    if not path.is_file():
        raise DataError("no such checkpoint file", path)
    _check_archive(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise SchemaError(
            "not an editfollower checkpoint: it holds Python objects other than tensors and plain containers", path
        ) from None
    except Exception as error:  # torch raises many types for damaged archives
        raise DataError(f"checkpoint is truncated or corrupt ({type(error).__name__})", path) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise SchemaError("not an editfollower checkpoint (a torch file without the editfollower format stamp)", path)
    if payload.get("format_version") != FORMAT_VERSION:
        raise SchemaError(
            f"checkpoint format version {payload.get('format_version')}, this editfollower reads {FORMAT_VERSION}",
            path,
        )
    missing = [key for key in REQUIRED_KEYS if key not in payload]
    if "run_config" not in payload:
        missing += [key for key in ("model_config", "train_config") if key not in payload]
    if missing:
        raise SchemaError(f"checkpoint lacks {', '.join(missing)}", path)
    return payload


def non_finite_weights(state: Mapping[str, Any]) -> list[str]:
    """Names of the floating-point tensors of a state dict (parameters and buffers) holding NaN or infinity."""
    return [
        name
        for name, tensor in state.items()
        if isinstance(tensor, torch.Tensor) and tensor.is_floating_point() and not torch.isfinite(tensor).all()
    ]


def _check_finite(state: Mapping[str, Any], config: ModelConfig, normalization: Normalization, path: Path) -> None:
    """Refuse non-finite weights (the standardization buffers among them) and a non-finite psi median of the
    model's metric (the follower's default request): a model built from them commands NaN."""
    bad = non_finite_weights(state)
    if bad:
        first = state[bad[0]]
        count = int((~torch.isfinite(first)).sum())
        more = f" and {len(bad) - 1} more" if len(bad) > 1 else ""
        raise DataError(
            f"checkpoint weights hold NaN or infinite values ({bad[0]}: {count} of {first.numel()}{more}); "
            "a diverged or damaged model is refused",
            path,
        )
    if config.conditioned and config.metric:
        median = normalization.psi_median.get(config.metric, math.nan)
        if not math.isfinite(median) or (config.psi_scale == "log" and not median > 0):
            raise DataError(f"checkpoint's training median of {config.metric} psi is {median}", path)


def _check_shapes(config: ModelConfig, normalization: Normalization, state: Any, path: Path) -> None:
    """Refuse weights that do not fit the stored architecture, before the model is built: the architecture is
    built on torch's ``meta`` device (shapes only, no memory), so a small file claiming a huge model is refused
    without allocating it."""
    if not isinstance(state, Mapping):
        raise SchemaError(
            f"checkpoint content does not rebuild a model: its state_dict is a {type(state).__name__}, not a "
            "mapping of tensors",
            path,
        )
    with torch.device("meta"):
        expected = {name: tuple(t.shape) for name, t in build_model(config, normalization).state_dict().items()}
    stored = {name: tuple(t.shape) for name, t in state.items() if isinstance(t, torch.Tensor)}
    missing = sorted(set(expected) - set(stored))
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise SchemaError(
            f"checkpoint content does not rebuild a model: it lacks the weights {missing[0]}{more} of its stored "
            "architecture",
            path,
        )
    wrong = [name for name in expected if stored[name] != expected[name]]
    if wrong:
        name = wrong[0]
        raise SchemaError(
            f"checkpoint content does not rebuild a model: its weights do not fit its stored architecture ({name}: "
            f"shape {list(stored[name])}, the configuration needs {list(expected[name])})",
            path,
        )


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Rebuild the model stored in ``path`` (or the shipped reference model that ``path`` names, ``"default"``
    included: :func:`editfollower.bundled.reference.resolve`).

    Raises:
        DataError: missing, truncated or corrupt file, or weights (or the psi median) holding NaN or infinite
        values; SchemaError: not an editfollower checkpoint, or weights that do not fit the stored config.
    """
    path = reference.resolve(path)
    payload = read_payload(path)
    try:
        run = load_run_config(payload, "its configuration")
    except ConfigError as error:
        raise SchemaError(f"checkpoint content does not rebuild a model: {error}", path) from None
    config = run.model
    try:
        normalization = Normalization.from_dict(payload["normalization"])
        _check_shapes(config, normalization, payload["state_dict"], path)  # before anything is allocated
        model = build_model(config, normalization)
        model.load_state_dict(payload["state_dict"])
    except SchemaError:  # _check_shapes': it names the file already
        raise
    except (KeyError, TypeError, ValueError, RuntimeError) as error:
        detail = (str(error).strip().splitlines() or [type(error).__name__])[0]
        raise SchemaError(f"checkpoint content does not rebuild a model ({detail})", path) from None
    _check_finite(payload["state_dict"], config, normalization, path)
    model.eval()
    return Checkpoint(
        model=model,
        run_config=run,
        normalization=normalization,
        fingerprint=payload.get("dataset_fingerprint", ""),
        version=payload.get("package_version", ""),
        extra=payload.get("extra", {}),
        path=Path(path),
    )
