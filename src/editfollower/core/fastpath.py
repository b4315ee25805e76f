"""Optional fast paths: accelerators of a model's plain ``begin`` / ``step``, kept apart from the models.

A model module is the whole definition of a model; a fast path computes the same numbers faster (to float
rounding, tests/test_physics_speed_equivalence.py) from the model's own typed state (its ``begin``) and weights,
and is registered here per model class (the exact class: a subclass that changes the architecture gets none).
The model module registers its fast paths when it is imported: it imports its fast path module, which never
imports a model (this package is a leaf below the models; :mod:`editfollower.core.physics` consults its registry).

A model without one, a changed architecture, or any model with the switch off trains and runs through its plain
``begin`` / ``step`` (:func:`editfollower.core.physics.rollout` falls back to the stepped loop; the Follower to
``model.step``).

Switch: the environment variable ``EDITFOLLOWER_FAST_PATHS=0`` (read at every call) turns every fast path off;
in code, ``with fastpath.disabled():`` / ``with fastpath.enabled():`` or :func:`set_enabled` override it.

Two kinds, each optional per class:

- ``inference(model, history, psi, horizon)``: a forward-only :class:`InferenceStep` for closed-loop control
  without gradients (the Follower, the simulator, evaluation rollouts), or None to decline.
- ``rollout(model, history, leader_speed, dt, psi)``: a whole training rollout with gradients
  (:class:`~editfollower.core.physics.Rollout`), or None to decline.

Registered (by :mod:`editfollower.models.lstm`, ``lstm_idm`` and ``transformer``): ``lstm``'s inference
(:mod:`editfollower.models.fastpath.lstm`); per-step (correcting) ``lstm_idm``'s training rollout and inference
(:mod:`editfollower.models.fastpath.lstm_idm`); the ``transformer``'s training rollout
(:mod:`editfollower.models.fastpath.transformer`).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol

from torch import Tensor

ENV = "EDITFOLLOWER_FAST_PATHS"  # "0" (or "false", "off", "no") turns every fast path off


class InferenceStep(Protocol):
    """A forward-only closed-loop step begun from a history: the commands of the model's own ``step``."""

    def forward(self, k: int, observation: Tensor) -> Tensor:
        """Step k (0, 1, ... since the begin): observation (B, 4) raw ``[gap, v_leader, v_follower, dv]`` ->
        (B,) command [m/s^2]."""
        ...


InferenceBegin = Callable[[Any, Tensor, Tensor | None, int], InferenceStep | None]
RolloutFunction = Callable[[Any, Tensor, Tensor, float, Tensor | None], Any]


@dataclass(frozen=True)
class FastPath:
    """The fast paths of one model class (None: that kind has none)."""

    inference: InferenceBegin | None = None
    rollout: RolloutFunction | None = None


_registry: dict[type, FastPath] = {}
_override: bool | None = None  # set_enabled / enabled() / disabled(); None: the environment decides


def register(cls: type, *, inference: InferenceBegin | None = None, rollout: RolloutFunction | None = None) -> None:
    """Register the fast paths of model class ``cls`` (replacing any registered before)."""
    _registry[cls] = FastPath(inference=inference, rollout=rollout)


def is_enabled() -> bool:
    """Whether fast paths run: the override of :func:`set_enabled` if set, else ``EDITFOLLOWER_FAST_PATHS``."""
    if _override is not None:
        return _override
    return os.environ.get(ENV, "1").strip().lower() not in ("0", "false", "off", "no")


def set_enabled(value: bool | None) -> None:
    """Turn every fast path on (True) or off (False) for this process; None hands the choice back to the
    environment variable."""
    global _override
    _override = value


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Run the block with every fast path off (the plain modules only)."""
    with _overridden(False):
        yield


@contextlib.contextmanager
def enabled() -> Iterator[None]:
    """Run the block with fast paths on, whatever the environment variable says."""
    with _overridden(True):
        yield


@contextlib.contextmanager
def _overridden(value: bool) -> Iterator[None]:
    previous = _override
    set_enabled(value)
    try:
        yield
    finally:
        set_enabled(previous)


def find(model: Any) -> FastPath | None:
    """The fast paths registered for ``type(model)``, or None (none registered, or switched off)."""
    if not is_enabled():
        return None
    return _registry.get(type(model))


def has_inference(model: Any) -> bool:
    """Whether ``model`` has an inference fast path now (registered and switched on)."""
    fast = find(model)
    return fast is not None and fast.inference is not None


def inference_step(model: Any, history: Tensor, psi: Tensor | None, horizon: int) -> InferenceStep | None:
    """The inference fast path of ``model`` begun from ``history`` (B, H, 4) raw and psi (B,) raw (None for a
    baseline), for up to ``horizon`` steps; None where there is none (the caller steps ``model.step``)."""
    fast = find(model)
    if fast is None or fast.inference is None:
        return None
    return fast.inference(model, history, psi, horizon)


def rollout(model: Any, history: Tensor, leader_speed: Tensor, dt: float, psi: Tensor | None) -> Any:
    """The training fast path's :class:`~editfollower.core.physics.Rollout`, or None where there is none or it
    declines (the caller runs the plain stepped loop). Arguments as :func:`editfollower.core.physics.rollout`."""
    fast = find(model)
    if fast is None or fast.rollout is None:
        return None
    return fast.rollout(model, history, leader_speed, dt, psi)
