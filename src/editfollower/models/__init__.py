"""Car-following models, registered by name. Each exists as a baseline and as an ``Edit_`` (psi-conditioned)
variant; ``Edit_IDM`` (six IDM parameters affine in the request's departure from the history's style) is the
baseline every ``Edit_`` model is judged against at the same request."""

from __future__ import annotations

from editfollower.data.windows import Normalization
from editfollower.models.base import ARCHITECTURE_OPTIONS, CarFollowingModel, ModelConfig
from editfollower.models.idm import IDMFollower
from editfollower.models.lstm import LSTMFollower
from editfollower.models.lstm_idm import LSTMIDMFollower
from editfollower.models.transformer import TransformerFollower

MODELS: dict[str, type[CarFollowingModel]] = {}


def register(name: str, cls: type[CarFollowingModel]) -> None:
    """Add a model class under ``name``; a name can be registered once."""
    if name in MODELS:
        raise ValueError(f"model {name!r} is already registered")
    MODELS[name] = cls


register("lstm", LSTMFollower)
register("lstm_idm", LSTMIDMFollower)
register("transformer", TransformerFollower)
register("idm", IDMFollower)


def build_model(config: ModelConfig, normalization: Normalization) -> CarFollowingModel:
    """A new model of ``config.name``; an unknown name lists the registered ones."""
    if config.name not in MODELS:
        raise ValueError(f"unknown model {config.name!r}; models: {', '.join(MODELS)}")
    return MODELS[config.name](config, normalization)


__all__ = ["ARCHITECTURE_OPTIONS", "MODELS", "CarFollowingModel", "ModelConfig", "build_model", "register"]
