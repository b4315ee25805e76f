"""Warm start: an ``Edit_`` model that starts as the trained baseline of its architecture at every request.

An ``Edit_`` model differs from its baseline only where psi enters. :meth:`CarFollowingModel.inputs` appends the
standardized psi as the LAST input feature, and every architecture concatenates that input last (``[h, x]`` in
the heads, ``[h, z]`` in the LSTM_IDM trunk), so each tensor that reads the input has exactly one more column,
the last: the LSTM encoder's first-layer and decoder ``weight_ih``, the heads' first Linear, the Transformer's
input embeddings, the LSTM_IDM trunk. The tensors a baseline lacks (Edit_IDM's ``slope``, the LSTM_IDM
``slope_head`` and per-step ``step_slope_head``) multiply the request. Copying the baseline's tensors and columns
and zeroing the psi column and the psi-only tensors therefore gives a model that ignores the request and drives as
the baseline does; training then only has to learn the knob (with ``anchor="history"`` the factor-1 request
carries the baseline's loss). A knob branch (:mod:`editfollower.models.knob_branch`) is the exception: its
tensors keep their initialization, whose zero output heads already change nothing, because a zeroed cell would
never learn.

:func:`train_knob_only` goes one step further: only those psi weights learn (:func:`psi_weight_masks`), the
baseline's stay as they were. A relative model (``ModelConfig.request="relative"``) asked for the driver's own
style reads a psi input of 0, which every psi weight multiplies: at factor 1 it then drives exactly as its
baseline, and the knob is all that training adds.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch
from torch import Tensor

from editfollower.core.errors import EditFollowerError
from editfollower.models import CarFollowingModel, build_model
from editfollower.models.checkpoint import load_checkpoint
from editfollower.models.knob_branch import KNOB_BRANCH

#: ModelConfig fields that decide the shapes of a model's tensors: a baseline must share them.
SHAPE_FIELDS = ("name", "hidden", "layers", "decoder_layers", "heads", "idm_per_step", "idm_step_correction")
#: The Edit_ model's own psi standardization (a baseline holds 0 and 1): never copied.
PSI_BUFFERS = frozenset({"psi_mean", "psi_std"})
#: The input standardization: a baseline fitted on other training windows would drive another function.
STATE_BUFFERS = ("state_mean", "state_std")


def warm_start(model: CarFollowingModel, baseline: CarFollowingModel) -> None:
    """Set the ``Edit_`` ``model``'s weights, in place, so that it drives as ``baseline`` at every request.

    Every baseline tensor is copied where the shapes match; where the Edit_ tensor has one more input column (the
    psi input, the last column), the baseline's columns are copied and the psi column set to zero; the Edit_
    tensors the baseline lacks (the psi-only ones) are set to zero, but a knob branch's keep their initialization
    (its heads start at zero). ``model.psi_mean`` and ``psi_std`` stay.
    The baseline is a model rather than a state dict so that its config can be checked first.

    Raises:
        EditFollowerError: ``model`` is not an Edit_ model, ``baseline`` is not a baseline, they differ in
        architecture (name, hidden size, layers, heads, ``idm_per_step``, ``idm_step_correction``), or the
        baseline's input standardization differs (trained on other windows: another split, data or
        ``max_windows``).
    """
    if not model.config.conditioned or baseline.config.conditioned:
        raise EditFollowerError(
            f"a warm start copies a baseline into an Edit_ model; got {baseline.config.display_name} into "
            f"{model.config.display_name}"
        )
    differ = [
        f"{k} {getattr(baseline.config, k)!r} there, {getattr(model.config, k)!r} here"
        for k in SHAPE_FIELDS
        if getattr(baseline.config, k) != getattr(model.config, k)
    ]
    if differ:
        raise EditFollowerError(f"the warm-start baseline is another architecture ({'; '.join(differ)})")
    target, source = model.state_dict(), baseline.state_dict()
    for name in STATE_BUFFERS:
        if not torch.equal(source[name].to(target[name].dtype), target[name]):
            raise EditFollowerError(
                f"the warm-start baseline's input standardization ({name}) differs from this run's: it was "
                "trained on other windows (another split seed, data or max_windows)"
            )
    missing = sorted(set(source) - set(target))
    if missing:  # cannot happen for two models of one SHAPE_FIELDS; a guard against a new architecture
        raise EditFollowerError(f"the warm-start baseline holds tensors the Edit_ model lacks: {', '.join(missing)}")
    with torch.no_grad():
        for name, tensor in target.items():
            if name in PSI_BUFFERS:
                continue
            if name.startswith(f"{KNOB_BRANCH}."):
                continue  # a knob branch's own start: zero heads, so the request changes nothing yet
            if name not in source:
                tensor.zero_()  # a psi-only tensor: zero means the request changes nothing
                continue
            value = source[name].to(tensor.dtype)
            if value.shape == tensor.shape:
                tensor.copy_(value)
            elif value.dim() == 2 and tensor.shape == (value.shape[0], value.shape[1] + 1):
                tensor[:, :-1].copy_(value)
                tensor[:, -1].zero_()  # the psi input column
            else:
                raise EditFollowerError(
                    f"warm start: {name} is {tuple(value.shape)} in the baseline, {tuple(tensor.shape)} here"
                )


def load_baseline(path: str | Path, fingerprint: str) -> CarFollowingModel:
    """The baseline model kept in the checkpoint ``path``, refused unless it was trained on the events of
    ``fingerprint`` (:func:`~editfollower.models.checkpoint.dataset_fingerprint`).

    Raises:
        EditFollowerError: an unreadable checkpoint, or one trained on other events.
    """
    try:
        baseline = load_checkpoint(path)
    except EditFollowerError as error:
        raise EditFollowerError(f"cannot warm-start: {error}") from None
    if baseline.fingerprint != fingerprint:
        raise EditFollowerError(f"cannot warm-start from {path}: it was trained on other events")
    return baseline.model


def psi_weight_masks(model: CarFollowingModel) -> dict[str, Tensor]:
    """Per parameter of the ``Edit_`` ``model``, a mask of its shape: 1 on the psi weights (a tensor its
    architecture's baseline lacks, or the last, psi input, column of one that has one more column than the
    baseline's), 0 on the weights a baseline has too (what :func:`warm_start` copies)."""
    baseline_config = dataclasses.replace(model.config, conditioned=False, metric=None)
    baseline = dict(build_model(baseline_config, model.normalization).named_parameters())
    masks = {}
    for name, parameter in model.named_parameters():
        mask = torch.zeros_like(parameter)
        if name not in baseline:
            mask.fill_(1.0)
        elif baseline[name].shape != parameter.shape:
            mask[:, -1] = 1.0
        masks[name] = mask
    return masks


def train_knob_only(model: CarFollowingModel) -> None:
    """Let only the psi weights of the ``Edit_`` ``model`` learn (:func:`psi_weight_masks`), in place: a tensor
    without one stops requiring a gradient; in one with a psi column every other gradient entry is zeroed as it is
    computed, so Adam, whose moments of those entries stay 0, never moves them."""
    masks = psi_weight_masks(model)
    for name, parameter in model.named_parameters():
        mask = masks[name]
        if not bool(mask.any()):
            parameter.requires_grad_(False)
        elif not bool(mask.all()):
            parameter.register_hook(lambda grad, mask=mask: grad * mask.to(grad.dtype))
