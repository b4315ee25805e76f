"""The benchmark's per-model recipes: the settings a run of one (architecture, psi metric) trains with on top of
the benchmark's shared ones, where the shared settings were measured to miss that model's aims.

A baseline reads only the shared settings that are not the ``Edit_`` runs' (the comfort terms, ``jerk_weight``
among them, are theirs) and its own recipe (key ``(architecture, None)``), of which there is none today: the
per-step LSTM_IDM baseline, which corrects the event's IDM parameters per step, beats IDM without one
(docs/results.md, "The per-step LSTM_IDM corrects the event's parameters").

Each recipe is what docs/results.md measured over the split seeds: with the shared (cold, free) settings the
headway ``Edit_LSTM``, ``Edit_Transformer`` and per-step ``Edit_LSTM_IDM`` pay for their knob at factor 1 (and
the Transformer with jerk); warm-started with only their psi weights learning, relative to the observed style,
they drive as their baselines at factor 1. Their knob-safety weights differ because the one that keeps the
LSTM's extra requests from colliding (20) stops the Transformer's knob, and the Transformer's (0.1667) does not
keep the LSTM safe ("Collisions at 1.5x with knob-only training"). Three ``Edit_IDM`` models cost at factor 1
when cold; warm-started with every weight learning, only ``Edit_IDM`` (jerk) still costs, 1.19x ("Warm, every
weight learning"), so it trains knob-only: at factor 1 it is the fitted IDM, and its knob fails either way. The
per-step ``Edit_LSTM_IDM`` (speed) missed its knob cold; knob-only it needs a learning rate of 1e-2 (at 1e-3 the
knob stayed short), and so does the jerk ``Edit_Transformer``, with the headway one's knob-safety weight
("Knob-only at a higher learning rate"). The jerk ``Edit_LSTM_IDM`` trains cold ("The per-step LSTM_IDM corrects
the event's parameters"). The acceleration and jerk ``Edit_LSTM`` cost at factor 1 cold and warm, and knob-only
through their psi columns their knobs stayed short; they train knob-only with a knob branch beside their
baseline's network ("The knob branch"); so do the acceleration and speed ``Edit_Transformer``, which cost 1.29x
and 1.06x cold ("The speed Edit_Transformer with a knob branch"). The acceleration ``Edit_LSTM_IDM`` cost 1.34x
cold, and its knob stayed short knob-only through a branch: it trains warm with a branch and every weight learning
("The knob branch with the network learning"). The paper's recipe (``anchor="recorded"``) takes no recipe: its
tables are the paper's. Nor does the main job (``pipeline``), whose own settings (the per-event ACC-model
LSTM_IDM) meet the aims without one.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any

from editfollower.models import ModelConfig


@dataclass(frozen=True)
class Recipe:
    """Overrides for the ``Edit_`` runs of one (architecture, psi metric).

    Attributes:
        train: :class:`~editfollower.train.TrainConfig` fields. model: :class:`~editfollower.models.ModelConfig`
        fields. warm_start: start from the same-seed baseline's kept checkpoint (the benchmark trains it first).
        measured_on: ModelConfig fields of the architecture the recipe was measured on; a run built with other
        values (the benchmark's ``--per-event`` or ``--cah``) trains without it.
    """

    train: Mapping[str, Any]
    model: Mapping[str, Any] = field(default_factory=dict)
    warm_start: bool = False
    measured_on: Mapping[str, Any] = field(default_factory=dict)

    def fits(self, options: Mapping[str, Any]) -> bool:
        """Whether a run with the ModelConfig fields ``options`` (the rest at their defaults) is what the recipe
        was measured on."""
        defaults = {f.name: f.default for f in fields(ModelConfig)}
        return all(options.get(k, defaults[k]) == v for k, v in self.measured_on.items())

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

#: The architectures the IDM-driven recipes were measured on: plain IDM, per step (correcting) for LSTM_IDM (the
#: benchmark's defaults).
PLAIN_IDM: dict[str, Any] = {"cah": False}
PER_STEP_LSTM_IDM: dict[str, Any] = {"idm_per_step": True, "idm_step_correction": True, **PLAIN_IDM}


def warm(measured_on: Mapping[str, Any] | None = None, **train: Any) -> Recipe:
    """The shape of every Edit_ recipe today: warm from the baseline, the request relative to the observed style,
    :data:`COMFORT_TERMS` with ``train`` (TrainConfig fields) over it; every weight learns."""
    return Recipe({**COMFORT_TERMS, **train}, {"request": "relative"}, warm_start=True, measured_on=measured_on or {})


def knob_only(measured_on: Mapping[str, Any] | None = None, **train: Any) -> Recipe:
    """:func:`warm` with only the psi weights learning: at factor 1 the model drives exactly as its baseline."""
    recipe = warm(measured_on, **train)
    return replace(recipe, train={"knob_only": True, **recipe.train})


def knob_branch(
    width: int, measured_on: Mapping[str, Any] | None = None, *, frozen: bool = True, **train: Any
) -> Recipe:
    """:func:`knob_only` with a knob branch of ``width`` (:mod:`editfollower.models.knob_branch`) as the psi
    weights: the baseline's network stays as trained and reads no psi, the branch alone learns. ``frozen=False``:
    :func:`warm` with the branch, the baseline's network learning beside it (still reading no psi), so at factor 1
    the model drives as the fine-tuned network."""
    recipe = (knob_only if frozen else warm)(measured_on, **train)
    return replace(recipe, model={**recipe.model, "knob_branch": width})


#: (architecture, psi metric) -> its recipe; psi metric None: the architecture's baseline. Every other Edit_ run
#: trains with the shared settings, every other baseline without a jerk term.
RECIPES: dict[tuple[str, str | None], Recipe] = {
    # 20 per window on the extra requests, drawn up to 1.75x: 0 collisions on 5 seeds (1 of 9 events without)
    ("lstm", "headway"): knob_only(knob_safety_weight=20.0, request_range=(0.5, 1.75)),
    # 0.1667 (about 1/6, the late-braking penalty at weight 1 shared over a window's six rollouts)
    ("transformer", "headway"): knob_only(knob_safety_weight=0.1667),
    # warm with every weight learning it cost 1.75x at factor 1 (seed 0); knob-only without the safety term it
    # collided at the extreme factors (7-27 % of events); 12 epochs met the knob aims
    ("transformer", "jerk"): knob_only(knob_safety_weight=0.1667, lr=0.01, epochs=12),
    # per step (the benchmark's lstm_idm): cold, it cost 1.18x at factor 1 and kept epoch 2 on two of three seeds
    # (re-estimating form); knob-only, Spearman 1.00 on 3 of 3 seeds (correcting form)
    ("lstm_idm", "headway"): knob_only(PER_STEP_LSTM_IDM),
    # cold, its knob missed (sweep Spearman 0.87); knob-only at the shared lr 1e-3 it stayed short (Spearman 0.86
    # and 0.82 on two seeds), at 1e-2 it meets the knob aims (re-estimating form; correcting: Spearman 0.93);
    # the jerk Edit_LSTM_IDM trains cold: knob-only its knob stayed short
    ("lstm_idm", "speed"): knob_only(PER_STEP_LSTM_IDM, lr=0.01),
    # cold it cost 1.34x at factor 1; knob-only its knob stayed short through the psi columns (0.15-0.47) and
    # through a knob branch (0.84-0.87), and warm with every weight learning through the psi columns (0.79); a
    # knob branch with the network learning beside it meets the knob aims at 1.02x (weight seeds 7 and 13: 1.47x
    # and 1.58x, cold 1.74x at seed 7; the network at 1e-3 beside the branch at 3e-3 gave 1.23x)
    ("lstm_idm", "acceleration"): knob_branch(32, PER_STEP_LSTM_IDM, frozen=False, lr=0.003),
    # cold, these cost 1.13x and 1.76x at factor 1 and collided (3.3 % and 6.4 %); knob-only through their psi
    # columns their knobs stayed short; warm with every weight learning the acceleration one still cost 1.29x and
    # its knob missed, and both collided in one event at their worst factor (the full benchmark); with a knob
    # branch they are their baselines at factor 1, meet the knob aims and collide at no factor (the knob-safety
    # weight keeps the acceleration one's extreme factors from colliding)
    ("lstm", "acceleration"): knob_branch(32, lr=0.003, comfort_weight=10.0, knob_safety_weight=20.0),
    ("lstm", "jerk"): knob_branch(32, lr=0.003, comfort_weight=10.0, knob_safety_weight=20.0),
    # cold, it cost 1.29x at factor 1 and collided in one event (seed 1); warm with every weight learning 1.85x
    # (seed 0), knob-only through its psi columns its knob stayed short (under 0.7); with a knob branch it is its
    # baseline at factor 1, meets the knob aims and collides at no factor (the headway recipe's knob-safety weight)
    ("transformer", "acceleration"): knob_branch(32, lr=0.003, comfort_weight=10.0, knob_safety_weight=0.1667),
    # cold it cost 1.06x at factor 1 (the network learning: a cost that moves with the weight seed); knob-only
    # through its psi columns its knob stayed short (0.87); the acceleration recipe's knob branch
    ("transformer", "speed"): knob_branch(32, lr=0.003, comfort_weight=10.0, knob_safety_weight=0.1667),
    # Edit_IDM, the reference at equal requests: cold it cost 1.26x, 1.63x and 1.10x IDM's at factor 1
    ("idm", "acceleration"): warm(PLAIN_IDM),
    # warm with every weight learning the jerk Edit_IDM still cost 1.19x; its knob fails either way (IDM is not
    # steerable by the jerk psi), and knob-only its factor 1 is the fitted IDM's
    ("idm", "jerk"): knob_only(PLAIN_IDM, lr=0.01),
    ("idm", "headway"): warm(PLAIN_IDM),
}


def recipe_for(
    name: str,
    metric: str | None,
    anchor: str,
    recipes: Mapping[tuple[str, str | None], Recipe] = RECIPES,
    options: Mapping[str, Any] | None = None,
) -> Recipe | None:
    """The recipe of a run of architecture ``name`` for ``metric`` (None: the baseline), trained with ``anchor``
    and the ModelConfig fields ``options``; None for a model without one, for a run on another architecture than
    the recipe's (:meth:`Recipe.fits`) and for the paper's recorded anchor."""
    recipe = recipes.get((name, metric)) if anchor == "history" else None
    return recipe if recipe is not None and recipe.fits(options or {}) else None
