"""Reference models shipped in the package, so that the Follower, ``serve``, ``simulate`` and ``export`` work on a
fresh install before any training.

They are trained on the bundled FHWA pairs by ``scripts/make_reference_models.py``; ``bundled/models/models.json``
holds, per model, its file, the command that trained it, the data fingerprint and the figures of its test split.
Wherever a checkpoint path is taken (:func:`~editfollower.models.checkpoint.load_checkpoint`, hence ``Follower.load``
and the CLI), a name of :func:`reference_models` (or ``"default"``) that is not an existing path means the
shipped file. ``"default"`` is the ACC's knob: headway, the one that moves the time gap as an ACC setting does.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

MODELS_DIR = Path(__file__).parent / "models"
INDEX = MODELS_DIR / "models.json"
DEFAULT = "default"


@dataclass(frozen=True)
class ReferenceModel:
    """One shipped checkpoint.

    Attributes:
        name: what ``Follower.load`` takes. title: what it is, in words. path: the ``.pt`` file.
        command: the command that trained it. fingerprint: the training data's fingerprint.
        figures: test-split figures (name -> value), as ``models.json`` gives them.
    """

    name: str
    title: str
    path: Path
    command: str
    fingerprint: str
    figures: dict[str, Any]


def _index() -> dict[str, Any]:
    """``models.json`` (empty where the package holds no models)."""
    return json.loads(INDEX.read_text()) if INDEX.is_file() else {"default": None, "models": {}}


def reference_models() -> dict[str, ReferenceModel]:
    """The shipped models by name (empty where the package holds none)."""
    return {
        name: ReferenceModel(
            name=name,
            title=entry["title"],
            path=MODELS_DIR / entry["file"],
            command=entry["command"],
            fingerprint=entry["data_fingerprint"],
            figures=entry.get("figures", {}),
        )
        for name, entry in _index()["models"].items()
    }


def default_name() -> str | None:
    """The name ``"default"`` stands for (None where no model is shipped)."""
    return _index()["default"]


def resolve(checkpoint: str | Path) -> Path:
    """``checkpoint`` as a path; where no such file or directory exists and it names a shipped model
    (``"default"`` included), that model's file."""
    path = Path(checkpoint)
    if path.exists() or str(checkpoint) != path.name:  # an existing path, or one with folders: as given
        return path
    name = default_name() if str(checkpoint) == DEFAULT else str(checkpoint)
    model = reference_models().get(name or "")
    return model.path if model is not None else path
