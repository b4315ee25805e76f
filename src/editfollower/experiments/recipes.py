"""The benchmark's per-model recipes: the settings an ``Edit_`` run of one (architecture, psi metric) trains with
on top of the benchmark's shared ones, where the shared settings were measured to miss that model's aims.

Each recipe is what docs/results.md measured over the split seeds: with the shared (cold, free) settings the
headway ``Edit_LSTM``, ``Edit_Transformer`` and per-step ``Edit_LSTM_IDM`` pay for their knob at factor 1 (and
the Transformer with jerk); warm-started with only their psi weights learning, relative to the observed style,
they drive as their baselines at factor 1. Their knob-safety weights differ because the one that keeps the
LSTM's extra requests from colliding (20) stops the Transformer's knob, and the Transformer's (0.1667) does not
keep the LSTM safe ("Collisions at 1.5x with knob-only training"). The paper's recipe (``anchor="recorded"``)
takes no recipe: its tables are the paper's. Nor does the main job (``pipeline``), whose own settings (the
per-event ACC-model LSTM_IDM) meet the aims without one.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Recipe:
    """Overrides for the ``Edit_`` runs of one (architecture, psi metric).

    Attributes:
        train: :class:`~editfollower.train.TrainConfig` fields. model: :class:`~editfollower.models.ModelConfig`
        fields. warm_start: start from the same-seed baseline's kept checkpoint (the benchmark trains it first).
    """

    train: Mapping[str, Any]
    model: Mapping[str, Any] = field(default_factory=dict)
    warm_start: bool = False

    def describe(self) -> str:
        """``warm start, request=relative, knob_only=True, ...``: one line for the benchmark's header."""
        parts = ["warm start"] if self.warm_start else []
        parts += [f"{k}={_text(v)}" for k, v in {**self.model, **self.train}.items()]
        return ", ".join(parts)


def _text(value: Any) -> str:
    """A setting as the command line writes it: ``0.5,1.75``, ``20``, ``True``, ``relative``."""
    if isinstance(value, tuple):
        return ",".join(_text(v) for v in value)
    return f"{value:g}" if isinstance(value, float) else str(value)


#: The comfort terms of the Edit_ models that carry them (the main job's, the recipes'): the knob settings' comfort
#: term at weight 1 and the mean square jerk [m^2/s^6] of every rollout at weight 10.
COMFORT_TERMS: dict[str, Any] = {"comfort_weight": 1.0, "jerk_weight": 10.0}

#: Knob-only training from the baseline, with the comfort terms.
KNOB_ONLY: dict[str, Any] = {"knob_only": True, **COMFORT_TERMS}


def knob_only(**train: Any) -> Recipe:
    """The one shape every recipe has today: warm from the baseline, only the psi weights learning, the request
    relative to the observed style, :data:`KNOB_ONLY` with ``train`` (TrainConfig fields) over it."""
    return Recipe({**KNOB_ONLY, **train}, {"request": "relative"}, warm_start=True)


#: (architecture, psi metric) -> its recipe. Every other Edit_ run trains with the shared settings.
RECIPES: dict[tuple[str, str], Recipe] = {
    # 20 per window on the extra requests, drawn up to 1.75x: 0 collisions on 5 seeds (1 of 9 events without)
    ("lstm", "headway"): knob_only(knob_safety_weight=20.0, request_range=(0.5, 1.75)),
    # 0.1667 (about 1/6, the late-braking penalty at weight 1 shared over a window's six rollouts)
    ("transformer", "headway"): knob_only(knob_safety_weight=0.1667),
    # per step (the benchmark's lstm_idm): cold, it cost 1.18x at factor 1 and kept epoch 2 on two of three seeds
    ("lstm_idm", "headway"): knob_only(),
    # cold, the jerk knob cost 1.5x at factor 1; knob-only at jerk weight 10 it drove 1.8x as jerky as its baseline
    ("lstm_idm", "jerk"): knob_only(jerk_weight=100.0),
}


def recipe_for(
    name: str, metric: str | None, anchor: str, recipes: Mapping[tuple[str, str], Recipe] = RECIPES
) -> Recipe | None:
    """The recipe of an ``Edit_`` run of architecture ``name`` for ``metric`` trained with ``anchor``; None for a
    baseline, a model without one, or the paper's recorded anchor."""
    if metric is None or anchor != "history":
        return None
    return recipes.get((name, metric))
