"""Export a trained checkpoint's one-step policy to ONNX, so that an embedded ACC can run it step by step.

``export_checkpoint("model.pt", "follower.onnx")`` writes two ONNX graphs (opset 17, float32, dynamic batch):

- ``follower.onnx``, the **step** graph: ``observation`` (B, 4) raw ``[gap m, v_leader m/s, v_follower m/s,
  dv m/s]`` (:class:`~editfollower.types.Feature`), the recurrent state tensors, and ``psi`` (B,) raw for an
  ``Edit_`` model whose step reads it -> ``acceleration`` (B,) [m/s^2], bounded by
  :data:`~editfollower.physics.ACCEL_LIMIT` as :func:`~editfollower.physics.rollout` applies it, and the next
  state (``next_<name>`` for every state input ``<name>``);
- ``follower.begin.onnx``, the **begin** graph: ``history`` (B, H, 4) raw, oldest row first (the last row is the
  state at the first step; H is dynamic, the training H is in the metadata) and ``psi`` (B,) for an ``Edit_``
  model -> the initial state, named as the step graph's state inputs.

Two files, not one: an ONNX file holds one graph, and an embedded caller runs ``begin`` once per (re)start and
``step`` at every control period. Both are written atomically after both have been built and checked against
torch in onnxruntime. The state, per model:

============================  ================================================================================
``lstm``                      ``h``, ``c`` (B, hidden): the decoder cell's state; with a knob branch then
                              ``knob_h``, ``knob_c`` (B, knob_branch), the branch's cell state, and
                              ``knob_event`` (B, 1), the event's offset of the raw command.
``lstm_idm`` per step         ``h``, ``c`` (B, hidden): the decoder cell's state; ``idm_raw`` (B, 6): the
                              event's unsquashed IDM parameters, which each step corrects (not for a checkpoint
                              older than the correction, which re-estimates them from ``h``); with a knob
                              branch then ``knob_h``, ``knob_c`` (B, knob_branch): the branch's cell state.
``lstm_idm`` per event        ``idm_params`` (B, 6): ``[v0 m/s, T s, a m/s^2, b m/s^2, delta, s0 m]``, chosen
                              once by ``begin`` (psi acts there only: the step has no psi input).
``idm``                       ``idm_params`` (B, 6): the six fitted global parameters (``history`` only sets B).
``transformer``               ``step`` (B,) int64, tokens decoded so far, then per decoder layer ``i``:
                              ``key_i``, ``value_i`` (B, heads, max_steps, width / heads), a cache with a fixed
                              capacity, and ``memory_key_i``, ``memory_value_i`` (B, heads, H, width / heads);
                              with a knob branch then ``knob_h``, ``knob_c``, ``knob_event`` as for ``lstm``.
============================  ================================================================================

Transformer (the choice where the task left room): torch's KV cache grows by one token per step; the ONNX state
is a cache of fixed capacity ``max_steps`` (default: the training horizon, 110 steps at 10 Hz), written one slot
per step, with the unwritten slots masked out, so the numbers equal torch's step for step. After ``max_steps``
steps the graph returns NaN accelerations instead of silently wrong ones: re-run ``begin`` from the last H
observations first, as :class:`~editfollower.follower.Follower` does every ``refresh_s`` (the model was trained
on horizons of that length anyway).

Metadata (``metadata_props`` of both files, string values, lists and dicts as JSON): ``editfollower_format``,
``graph`` (``step``/``begin``), ``step_file``, ``begin_file``, ``model`` (registry name), ``display_name``,
``conditioned``, ``metric``, ``psi_scale``, ``psi_median`` (the training median, the typical-driver request;
empty for a baseline), ``dt`` [s], ``history_steps``, ``horizon_steps``, ``max_steps`` (transformer; empty
otherwise), ``accel_limit``, ``observation_features``, ``state``, ``inputs``, ``outputs`` (this graph's),
``step_inputs``, ``step_outputs``, ``begin_inputs``, ``begin_outputs``, ``model_config``,
``editfollower_version``, ``checkpoint_version``, ``dataset_fingerprint``.

Exporter: the TorchScript-based ``torch.onnx.export(..., dynamo=False)``: it needs only ``onnx`` (the
torch.export-based exporter, the default since torch 2.9, needs ``onnxscript`` as well).

Every step graph runs the model's own ``step``; the transformer's with :class:`SlotCache` (the fixed-capacity
cache as graph state) in place of the growing :class:`~editfollower.models.transformer.KVCache`.

Run an exported Edit_LSTM step by step (the inputs of other models: the ``inputs`` metadata; a relative model's
step reads psi from its state, so psi goes only to the graphs whose ``step_inputs``/``begin_inputs`` list it)::

    python -c "import json, numpy as np, onnxruntime as ort
    begin, step = ort.InferenceSession('follower.begin.onnx'), ort.InferenceSession('follower.onnx')
    meta = step.get_modelmeta().custom_metadata_map
    state_names, psi = json.loads(meta['state']), np.array([float(meta['psi_median'])], np.float32)
    history = np.tile(np.array([[30.0, 20.0, 20.0, 0.0]], np.float32), (1, int(meta['history_steps']), 1))
    feeds = lambda names: {'psi': psi} if 'psi' in json.loads(meta[names]) else {}
    state = dict(zip(state_names, begin.run(None, {'history': history, **feeds('begin_inputs')})))
    observation = history[:, -1]
    for _ in range(3):
        acceleration, *next_state = step.run(None, {'observation': observation, **state, **feeds('step_inputs')})
        state = dict(zip(state_names, next_state))
        print(acceleration)  # (1,) [m/s^2]; apply it, observe the new gap and speeds
    "
"""

from __future__ import annotations

import copy
import importlib
import inspect
import io
import json
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from editfollower import __version__
from editfollower.checkpoint import Checkpoint, load_checkpoint
from editfollower.errors import EditFollowerError, MissingDependencyError
from editfollower.files import atomic_write
from editfollower.models import CarFollowingModel
from editfollower.models.idm import IDMFollower
from editfollower.models.lstm import LSTMFollower, encode
from editfollower.models.lstm_idm import LSTMIDMFollower
from editfollower.models.transformer import MAX_POSITIONS, TransformerFollower
from editfollower.physics import ACCEL_LIMIT, IDM_BOUNDS, IDMParams
from editfollower.types import N_STATE_FEATURES, Feature
from editfollower.windows import HISTORY_S, HORIZON_S, HZ

FORMAT = "editfollower.onnx/1"
OPSET = 17
BATCH = "batch"
TOLERANCE = 1e-4  # [m/s^2] and state units: the export's own check of onnxruntime against torch


@dataclass(frozen=True)
class OnnxExport:
    """What :func:`export_checkpoint` wrote.

    Attributes:
        step_path, begin_path: the two ONNX files. state: names of the recurrent state tensors, in input order.
        step_inputs, step_outputs, begin_inputs, begin_outputs: the graphs' input and output names, in order.
        metadata: the common metadata stored in both files (``graph``, ``inputs``, ``outputs`` differ per file).
    """

    step_path: Path
    begin_path: Path
    state: tuple[str, ...]
    step_inputs: tuple[str, ...]
    step_outputs: tuple[str, ...]
    begin_inputs: tuple[str, ...]
    begin_outputs: tuple[str, ...]
    metadata: dict[str, str]


def begin_path_for(path: str | Path) -> Path:
    """The begin graph's file beside the step graph's ``path``: ``follower.onnx`` -> ``follower.begin.onnx``."""
    path = Path(path)
    stem = path.name[: -len(".onnx")] if path.name.endswith(".onnx") else path.name
    return path.with_name(f"{stem}.begin.onnx")


def _import_onnx() -> tuple[Any, Any]:
    """(onnx, onnxruntime), or MissingDependencyError naming the ``[export]`` extra."""
    try:
        onnx = importlib.import_module("onnx")
        onnxruntime = importlib.import_module("onnxruntime")
    except ImportError as error:
        raise MissingDependencyError(
            f"ONNX export needs the onnx and onnxruntime packages ({error.name or 'one of them'} is not installed): "
            "pip install 'editfollower[export]'"
        ) from None
    return onnx, onnxruntime


# ---------------------------------------------------------------------------------------------------------------
# The graphs: plain torch ops of each model's begin and step (no fused training paths, no Python-side state)


def _bounded(command: Tensor) -> Tensor:
    """The command as :func:`~editfollower.physics.rollout` applies it [m/s^2]."""
    return command.clamp(-ACCEL_LIMIT, ACCEL_LIMIT)


def _idm_params(params: Tensor) -> IDMParams:
    """The (B, 6) state tensor ``[v0, T, a, b, delta, s0]`` (ordered as IDM_BOUNDS) as IDMParams of (B,) each."""
    return IDMParams(*params.unbind(-1))


class _Graph(nn.Module):
    """A begin or step graph of ``model``; ``forward(*inputs)`` in the order of the graph's input names."""

    def __init__(self, model: CarFollowingModel) -> None:
        super().__init__()
        self.model = model

    def psi(self, args: Sequence[Tensor]) -> Tensor | None:
        """The trailing psi input of an Edit_ graph, or None: a begin graph's request, a step graph's request or
        (:func:`_carries_psi`) the state's ``psi_input``."""
        return args[-1] if self.model.config.conditioned else None

    def read_psi(self, history: Tensor, args: Sequence[Tensor]) -> Tensor | None:
        """A begin graph's psi as the network reads it (:meth:`CarFollowingModel.request_input`)."""
        return self.model.request_input(history, self.psi(args))

    def carry(self, outputs: tuple[Tensor, ...], psi: Tensor | None) -> tuple[Tensor, ...]:
        """Begin and step outputs, with the psi the network reads appended where the state carries it."""
        return (*outputs, psi) if _carries_psi(self.model) else outputs


class _LSTMBegin(_Graph):
    def forward(self, history: Tensor, *psi: Tensor) -> tuple[Tensor, ...]:
        m = self.model
        if m.knob is not None:  # h, c, the branch's cell state and the event's offset
            h, c, psi_, (knob_h, knob_c), knob_event = m.begin(history, self.psi(psi))  # LSTMFollower.begin
            return self.carry((h, c, knob_h, knob_c, knob_event), psi_)
        psi_ = self.read_psi(history, psi)
        return self.carry(encode(m.encoder, m.inputs(history, psi_)), psi_)


class _LSTMStep(_Graph):
    def forward(self, observation: Tensor, h: Tensor, c: Tensor, *rest: Tensor) -> tuple[Tensor, ...]:
        if self.model.knob is not None:
            knob_h, knob_c, knob_event, *psi = rest
            state = (h, c, self.psi(psi), (knob_h, knob_c), knob_event)
            command, (h, c, _, (knob_h, knob_c), _) = self.model.step(state, observation)  # LSTMFollower.step
            return self.carry((_bounded(command), h, c, knob_h, knob_c, knob_event), self.psi(psi))
        command, (h, c, _) = self.model.step((h, c, self.psi(rest)), observation)  # LSTMFollower.step: plain ops
        return self.carry((_bounded(command), h, c), self.psi(rest))


class _LSTMIDMBegin(_Graph):
    def forward(self, history: Tensor, *psi: Tensor) -> tuple[Tensor, ...]:
        m = self.model
        h, c, psi_, event_raw, params, *knob = m.begin(history, self.psi(psi))  # LSTMIDMFollower.begin
        if m.decoder is None:
            return (torch.stack([params.v0, params.T, params.a, params.b, params.delta, params.s0], dim=-1),)
        if m.knob is not None:  # the branch's cell state
            return self.carry((h, c, event_raw, *knob[0]), psi_)
        return self.carry((h, c, event_raw) if m.step_head is not None else (h, c), psi_)


class _LSTMIDMStep(_Graph):
    def forward(self, observation: Tensor, *state: Tensor) -> tuple[Tensor, ...]:
        m = self.model
        if m.decoder is None:  # per event: the parameters begin chose
            (params,) = state
            command, _ = m.step((None, None, None, None, _idm_params(params)), observation)  # LSTMIDMFollower.step
            return _bounded(command), params
        if m.knob is not None:  # h, c, idm_raw, knob_h, knob_c, psi_input
            h, c, event_raw, knob_h, knob_c, *psi = state
            step_state = (h, c, self.psi(psi), event_raw, None, (knob_h, knob_c))
            command, (h, c, _, _, _, (knob_h, knob_c)) = m.step(step_state, observation)  # LSTMIDMFollower.step
            return self.carry((_bounded(command), h, c, event_raw, knob_h, knob_c), self.psi(psi))
        if m.step_head is None:  # re-estimated per step (checkpoints older than the correction)
            (h, c, *psi), event_raw = state, None
        else:
            h, c, event_raw, *psi = state
        command, (h, c, *_) = m.step((h, c, self.psi(psi), event_raw, None), observation)  # LSTMIDMFollower.step
        outputs = (_bounded(command), h, c) if event_raw is None else (_bounded(command), h, c, event_raw)
        return self.carry(outputs, self.psi(psi))


class _IDMBegin(_Graph):
    def forward(self, history: Tensor, *psi: Tensor) -> tuple[Tensor, ...]:
        p = self.model.begin(history, self.psi(psi))  # IDMFollower.begin: global, or per request for Edit_IDM
        values = torch.stack([p.v0, p.T, p.a, p.b, p.delta, p.s0], dim=-1)  # (6,) or (B, 6)
        return (torch.zeros_like(history[:, 0, :1]) + values,)  # (B, 6): history gives B


class _IDMStep(_Graph):
    def forward(self, observation: Tensor, params: Tensor) -> tuple[Tensor, ...]:
        command, _ = self.model.step(_idm_params(params), observation)  # IDMFollower.step
        return _bounded(command), params


def _encoder_layer(layer: nn.TransformerEncoderLayer, x: Tensor) -> Tensor:
    """nn.TransformerEncoderLayer (norm_first, no mask, eval) on x (B, H, D) in plain ops: its nn.MultiheadAttention
    traces with the batch and history sizes frozen into reshapes; here only the width is split."""
    attention = layer.self_attn
    split = lambda t: t.unflatten(-1, (attention.num_heads, -1)).transpose(1, 2)  # noqa: E731 (B, heads, H, d)
    q, k, v = (
        split(t) for t in F.linear(layer.norm1(x), attention.in_proj_weight, attention.in_proj_bias).chunk(3, -1)
    )
    scale = 1.0 / math.sqrt(q.shape[-1])
    attended = torch.matmul(torch.softmax(torch.matmul(q, k.transpose(-1, -2)) * scale, dim=-1), v)
    x = x + attention.out_proj(attended.transpose(1, 2).flatten(-2))
    return x + layer.linear2(layer.activation(layer.linear1(layer.norm2(x))))


class _TransformerBegin(_Graph):
    """Encoder and cross-attention keys/values of TransformerFollower.begin; an empty fixed-capacity cache."""

    def __init__(self, model: TransformerFollower, max_steps: int) -> None:
        super().__init__(model)
        self.max_steps = max_steps

    def forward(self, history: Tensor, *psi: Tensor) -> tuple[Tensor, ...]:
        m, psi_ = self.model, self.read_psi(history, psi)
        x = m.embed_history(m.network_inputs(history, psi_)) + m.positions[: history.shape[1]]
        for layer in m.encoder.layers:
            x = _encoder_layer(layer, x)
        memory = m.encoder_norm(x)  # (B, H, D)
        state: list[Tensor] = [torch.zeros_like(history[:, 0, 0], dtype=torch.long)]
        for layer in m.decoder:
            k, v = layer.memory(memory)  # (B, heads, H, d)
            # from the input itself: the exporter folds zeros_like(k)'s shape to a constant, batch size included
            size = (1, layer.heads, self.max_steps, k.shape[-1])
            empty = [torch.zeros_like(history[:, 0, :1]).unsqueeze(-1).unsqueeze(-1).repeat(size) for _ in "kv"]
            state += [*empty, k, v]
        if m.knob is not None:  # the branch's cell state and the event's offset
            (knob_h, knob_c), knob_event = m.knob_begin(history, psi_)
            state += [knob_h, knob_c, knob_event]
        return self.carry(tuple(state), psi_)


class SlotCache:
    """A decoder layer's :class:`~editfollower.models.transformer.Cache` as ONNX graph state: the horizon tokens'
    keys and values in a fixed capacity C, written one slot per step with the unwritten slots masked out, so
    the attention equals that of the growing cache step for step.

    Attributes:
        k, v: (B, heads, C, D / heads), after :meth:`attend_self` with this step's token in slot ``slot``.
    """

    def __init__(self, k: Tensor, v: Tensor, memory_k: Tensor, memory_v: Tensor, slot: Tensor) -> None:
        """k, v: the cache (B, heads, C, D / heads); memory_k, memory_v: the history's (B, heads, H, D / heads);
        slot: (B,) int64, this step's token index since begin."""
        self.k, self.v, self.memory_k, self.memory_v = k, v, memory_k, memory_v
        slots = torch.arange(k.shape[2], device=slot.device)
        self.written = (slots.unsqueeze(0) == slot.unsqueeze(1))[:, None, :, None]  # (B, 1, C, 1): this slot
        self.valid = (slots.unsqueeze(0) <= slot.unsqueeze(1))[:, None, :]  # (B, 1, C): it and the earlier ones
        self.scale = 1.0 / math.sqrt(k.shape[-1])

    def split(self, x: Tensor) -> Tensor:
        """(B, D) -> (B, heads, D / heads)."""
        return x.unflatten(-1, (self.k.shape[1], -1))

    def attend(self, q: Tensor, keys: Tensor, values: Tensor, mask: Tensor | None = None) -> Tensor:
        """Single-query attention: q (B, D), keys/values (B, heads, T, d), mask (B, 1, T) True where a key
        counts -> (B, D)."""
        scores = torch.matmul(self.split(q).unsqueeze(2), keys.transpose(-1, -2)).squeeze(2) * self.scale
        if mask is not None:
            scores = scores.masked_fill(~mask, -math.inf)  # (B, heads, T)
        return torch.matmul(torch.softmax(scores, dim=-1).unsqueeze(2), values).squeeze(2).flatten(1)

    def attend_self(self, q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        self.k = torch.where(self.written, self.split(k).unsqueeze(2), self.k)
        self.v = torch.where(self.written, self.split(v).unsqueeze(2), self.v)
        return self.attend(q, self.k, self.v, self.valid)

    def attend_memory(self, q: Tensor) -> Tensor:
        return self.attend(q, self.memory_k, self.memory_v)


class _TransformerStep(_Graph):
    """TransformerFollower.step itself, each layer's cache a :class:`SlotCache` of the graph's state inputs."""

    def forward(self, observation: Tensor, slot: Tensor, *rest: Tensor) -> tuple[Tensor, ...]:
        m = self.model
        state = rest[: 4 * len(m.decoder)]
        caches = [SlotCache(*state[4 * i : 4 * i + 4], slot) for i in range(len(m.decoder))]
        capacity = state[0].shape[2]
        # the history's length H, then one position per decoded token
        position = slot + state[2].shape[2]
        step_state = {"caches": caches, "position": position, "psi": self.psi(rest)}
        if m.knob is not None:  # knob_h, knob_c, knob_event after the caches
            knob_h, knob_c, knob_event = rest[4 * len(m.decoder) : 4 * len(m.decoder) + 3]
            step_state["knob"] = ((knob_h, knob_c), knob_event)
        command, step_state = m.step(step_state, observation)  # TransformerFollower.step
        # past the capacity the token has no slot: NaN, not a silently wrong command
        command = torch.where(slot < capacity, _bounded(command), torch.full_like(command, math.nan))
        next_state = [t for cache in caches for t in (cache.k, cache.v, cache.memory_k, cache.memory_v)]
        if m.knob is not None:
            (knob_h, knob_c), knob_event = step_state["knob"]
            next_state += [knob_h, knob_c, knob_event]
        return self.carry((command, slot + 1, *next_state), self.psi(rest))


def _graphs(model: CarFollowingModel, max_steps: int) -> tuple[_Graph, _Graph, list[str]]:
    """(begin graph, step graph, state names) of ``model``; a relative model's step reads its psi from the state
    (:func:`_carries_psi`), its last entry ``psi_input``."""
    begin, step, state = _architecture_graphs(model, max_steps)
    return begin, step, [*state, "psi_input"] if _carries_psi(model) else state


def _architecture_graphs(model: CarFollowingModel, max_steps: int) -> tuple[_Graph, _Graph, list[str]]:
    """(begin graph, step graph, state names without ``psi_input``) of ``model``."""
    if isinstance(model, LSTMFollower):
        knob = ["knob_h", "knob_c", "knob_event"] if model.knob is not None else []  # the knob branch's state
        return _LSTMBegin(model), _LSTMStep(model), ["h", "c", *knob]
    if isinstance(model, LSTMIDMFollower):
        state = ["idm_params"] if model.decoder is None else ["h", "c"]
        if model.step_head is not None:  # the event's raw parameters, which every step corrects
            state.append("idm_raw")
        if model.knob is not None:  # the knob branch's cell
            state += ["knob_h", "knob_c"]
        return _LSTMIDMBegin(model), _LSTMIDMStep(model), state
    if isinstance(model, IDMFollower):
        return _IDMBegin(model), _IDMStep(model), ["idm_params"]
    if isinstance(model, TransformerFollower):
        state = ["step"] + [
            f"{name}_{i}" for i in range(len(model.decoder)) for name in ("key", "value", "memory_key", "memory_value")
        ]
        if model.knob is not None:  # the knob branch's state
            state += ["knob_h", "knob_c", "knob_event"]
        return _TransformerBegin(model, max_steps), _TransformerStep(model), state
    raise EditFollowerError(f"ONNX export does not know the model class {type(model).__name__}")


def _step_uses_psi(model: CarFollowingModel) -> bool:
    """Whether an Edit_ model's step reads psi (Edit_IDM's and per-event lstm_idm's psi act in begin only)."""
    if not model.config.conditioned or isinstance(model, IDMFollower):
        return False
    return not (isinstance(model, LSTMIDMFollower) and model.decoder is None)


def _carries_psi(model: CarFollowingModel) -> bool:
    """Whether the psi a step reads travels in the state (``psi_input``, from begin): a relative model's network
    reads the request's departure from the style of the history, which only begin sees."""
    return _step_uses_psi(model) and model.config.request == "relative"


def _step_reads_psi(model: CarFollowingModel) -> bool:
    """Whether the step graph takes the request ``psi`` as an input (an absolute model whose step uses it)."""
    return _step_uses_psi(model) and not _carries_psi(model)


# ---------------------------------------------------------------------------------------------------------------
# Export


def _to_onnx(graph: _Graph, args: tuple[Tensor, ...], inputs: list[str], outputs: list[str], dynamic: dict) -> bytes:
    """Serialized ONNX of ``graph`` traced on ``args`` (TorchScript exporter, dynamic axes as given)."""
    buffer = io.BytesIO()
    options: dict[str, Any] = {}
    if "dynamo" in inspect.signature(torch.onnx.export).parameters:
        options["dynamo"] = False
    with warnings.catch_warnings():
        # the exporter's deprecation notice, and tracer notes on nn.LSTM's internals: the
        # export is checked in onnxruntime at another batch size and history length below
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", message=".*(legacy TorchScript|will be removed|batch_size other than 1)")
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", category=FutureWarning)
        torch.onnx.export(
            graph,
            args,
            buffer,
            input_names=inputs,
            output_names=outputs,
            dynamic_axes=dynamic,
            opset_version=OPSET,
            do_constant_folding=True,
            **options,
        )
    return buffer.getvalue()


def _dynamic_axes(names: list[str], history_axis: str | None = None) -> dict[str, dict[int, str]]:
    axes: dict[str, dict[int, str]] = {name: {0: BATCH} for name in names}
    if history_axis is not None:
        axes[history_axis] = {0: BATCH, 1: "history"}
    for name in names:  # the transformer's cross-attention keys/values span the history
        if name.startswith(("memory_", "next_memory_")):
            axes[name] = {0: BATCH, 2: "history"}
    return axes


def _example(batch: int, steps: int, seed: int) -> Tensor:
    """A plausible raw history (B, H, 4): gap ~30 m, speeds ~20 m/s, consistent dv."""
    g = torch.Generator().manual_seed(seed)
    v_leader = 20.0 + 2.0 * torch.randn(batch, steps, generator=g)
    v = v_leader + 0.5 * torch.randn(batch, steps, generator=g)
    gap = 30.0 + 5.0 * torch.rand(batch, steps, generator=g)
    return torch.stack([gap, v_leader, v, v_leader - v], dim=-1)


def _with_metadata(onnx: Any, data: bytes, metadata: dict[str, str]) -> bytes:
    proto = onnx.load_from_string(data)
    del proto.metadata_props[:]
    for key, value in metadata.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.producer_name = "editfollower"
    proto.producer_version = __version__
    onnx.checker.check_model(proto)
    return proto.SerializeToString()


def _check(ort: Any, data: bytes, graph: _Graph, args: tuple[Tensor, ...], inputs: list[str], what: str) -> None:
    """Run the serialized graph in onnxruntime on ``args``; refuse an export whose outputs differ from torch's."""
    session = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    got = session.run(None, {name: a.numpy() for name, a in zip(inputs, args, strict=True)})
    with torch.no_grad():
        want = graph(*args)
    for output, value, reference in zip(session.get_outputs(), got, want, strict=True):
        reference = reference.numpy()
        if value.shape != reference.shape:
            detail = f"shape {value.shape}, torch {reference.shape}"
        elif not np.allclose(value, reference, rtol=TOLERANCE, atol=TOLERANCE, equal_nan=True):
            detail = f"max difference {np.nanmax(np.abs(value - reference)):.3g}"
        else:
            continue
        raise EditFollowerError(
            f"ONNX export check failed: {what} output {output.name!r} in onnxruntime differs from torch ({detail})"
        )


def export_model(
    model: CarFollowingModel,
    path: str | Path,
    *,
    dt: float = 1.0 / HZ,
    history_steps: int = round(HISTORY_S * HZ),
    horizon_steps: int = round(HORIZON_S * HZ),
    max_steps: int | None = None,
    info: dict[str, str] | None = None,
) -> OnnxExport:
    """Export ``model``'s begin and step graphs to ``path`` and :func:`begin_path_for` ``(path)``.

    Args:
        model: any registered model; exported in eval mode and float32 (the model itself is not changed).
        path: the step graph's file; missing directories are created.
        dt: the control period [s] the model was trained at. history_steps: the training H.
        horizon_steps: the training horizon F (steps); the transformer's default cache capacity.
        max_steps: transformer only: cache capacity, steps between two ``begin`` calls (default horizon_steps).
        info: extra metadata (for example the checkpoint's version and dataset fingerprint).

    Raises:
        MissingDependencyError: onnx or onnxruntime is not installed.
        EditFollowerError: an unusable ``max_steps``, or an export whose onnxruntime outputs differ from torch.
    """
    onnx, ort = _import_onnx()
    config = model.config
    capacity = int(max_steps if max_steps is not None else horizon_steps)
    if isinstance(model, TransformerFollower):
        if capacity < 1 or history_steps + capacity > MAX_POSITIONS:
            raise EditFollowerError(
                f"transformer export: max_steps must be 1 .. {MAX_POSITIONS - history_steps} "
                f"(history {history_steps} + decoded steps within the {MAX_POSITIONS} positions), got {capacity}"
            )
    elif max_steps is not None:
        raise EditFollowerError(f"max_steps is for the transformer's cache; {config.display_name} has no cache")
    original = model
    model = _frozen_copy(model)
    begin, step, state = _graphs(model, capacity)
    psi_in = ["psi"] if config.conditioned else []
    begin_inputs, begin_outputs = ["history", *psi_in], list(state)
    step_inputs = ["observation", *state, *(["psi"] if _step_reads_psi(model) else [])]
    step_outputs = ["acceleration", *(f"next_{name}" for name in state)]

    def arguments(batch: int, steps: int, seed: int, advance: int) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...]]:
        """Example (begin inputs, step inputs); the step's state ``advance`` torch steps after begin."""
        history = _example(batch, steps, seed)
        psi = _psi_example(model, batch, seed)
        begin_args = (history, *([psi] if psi_in else []))
        step_psi = [psi] if "psi" in step_inputs else []
        observation = history[:, -1].clone()
        with torch.no_grad():
            state_now = begin(*begin_args)
            for _ in range(advance):
                _, *state_now = step(observation, *state_now, *step_psi)
        return begin_args, (observation, *state_now, *step_psi)

    trace_begin, trace_step = arguments(2, history_steps, 0, advance=0)
    begin_data = _to_onnx(
        begin, trace_begin, begin_inputs, begin_outputs, _dynamic_axes(begin_inputs + begin_outputs, "history")
    )
    step_data = _to_onnx(step, trace_step, step_inputs, step_outputs, _dynamic_axes(step_inputs + step_outputs))
    common = _metadata(original, path, dt, history_steps, horizon_steps, capacity, state, info)
    common.update(
        begin_inputs=json.dumps(begin_inputs),
        begin_outputs=json.dumps(begin_outputs),
        step_inputs=json.dumps(step_inputs),
        step_outputs=json.dumps(step_outputs),
    )
    begin_data = _with_metadata(
        onnx,
        begin_data,
        {**common, "graph": "begin", "inputs": common["begin_inputs"], "outputs": common["begin_outputs"]},
    )
    step_data = _with_metadata(
        onnx, step_data, {**common, "graph": "step", "inputs": common["step_inputs"], "outputs": common["step_outputs"]}
    )
    # checked at another batch size, history length and step than traced: what the tracer froze shows here
    check_begin, check_step = arguments(3, history_steps + 3, 1, advance=2)
    _check(ort, begin_data, begin, check_begin, begin_inputs, "begin")
    _check(ort, step_data, step, check_step, step_inputs, "step")

    step_path, begin_file = Path(path), begin_path_for(path)
    atomic_write(begin_file, lambda tmp: tmp.write_bytes(begin_data), suffix=".onnx")
    atomic_write(step_path, lambda tmp: tmp.write_bytes(step_data), suffix=".onnx")
    return OnnxExport(
        step_path=step_path,
        begin_path=begin_file,
        state=tuple(state),
        step_inputs=tuple(step_inputs),
        step_outputs=tuple(step_outputs),
        begin_inputs=tuple(begin_inputs),
        begin_outputs=tuple(begin_outputs),
        metadata=common,
    )


def _frozen_copy(model: CarFollowingModel) -> CarFollowingModel:
    """An eval-mode float32 copy without gradients (the caller's model keeps its mode and dtype)."""
    copied = copy.deepcopy(model).float().eval()
    for parameter in copied.parameters():
        parameter.requires_grad_(False)
    return copied


def _psi_example(model: CarFollowingModel, batch: int, seed: int) -> Tensor:
    """Requests around the training median (0.5x .. 1.5x), or zeros for a baseline."""
    metric = model.config.metric
    if not metric:
        return torch.zeros(batch)
    median = float(model.normalization.psi_median[metric])
    g = torch.Generator().manual_seed(seed + 100)
    return median * (0.5 + torch.rand(batch, generator=g))


def _metadata(
    model: CarFollowingModel,
    path: str | Path,
    dt: float,
    history_steps: int,
    horizon_steps: int,
    capacity: int,
    state: list[str],
    info: dict[str, str] | None,
) -> dict[str, str]:
    config = model.config
    metric = config.metric or ""
    median = float(model.normalization.psi_median[metric]) if config.conditioned else None
    return {
        "editfollower_format": FORMAT,
        "step_file": Path(path).name,
        "begin_file": begin_path_for(path).name,
        "model": config.name,
        "display_name": config.display_name,
        "conditioned": json.dumps(config.conditioned),
        "metric": metric,
        "psi_scale": config.psi_scale,
        "psi_median": "" if median is None else repr(median),
        "dt": repr(float(dt)),
        "history_steps": str(int(history_steps)),
        "horizon_steps": str(int(horizon_steps)),
        "max_steps": str(capacity) if isinstance(model, TransformerFollower) else "",
        "accel_limit": repr(float(ACCEL_LIMIT)),
        "observation_features": json.dumps([f.name.lower() for f in Feature if f < N_STATE_FEATURES]),
        "idm_params": json.dumps(list(IDM_BOUNDS)),
        "state": json.dumps(state),
        "model_config": json.dumps(config.to_dict()),
        "editfollower_version": __version__,
        **(info or {}),
    }


def export_checkpoint(
    checkpoint: str | Path | Checkpoint, path: str | Path, *, max_steps: int | None = None
) -> OnnxExport:
    """Export a checkpoint file (or a loaded :class:`~editfollower.checkpoint.Checkpoint`) to ONNX.

    ``dt``, H and F come from the checkpoint's training config (``hz``, ``history_s``, ``horizon_s``). See
    :func:`export_model` for ``path``, ``max_steps`` and the errors; a missing, corrupt or foreign checkpoint
    raises the checkpoint's own DataError / SchemaError naming the file.
    """
    _import_onnx()  # before loading: a missing extra is the first thing to tell
    ck = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint)
    windows = ck.run_config.windows
    hz = windows.hz
    history = max(1, round(windows.history_s * hz))
    horizon = max(1, round(windows.horizon_s * hz))
    info = {"checkpoint_version": ck.version, "dataset_fingerprint": ck.fingerprint}
    return export_model(
        ck.model, path, dt=1.0 / hz, history_steps=history, horizon_steps=horizon, max_steps=max_steps, info=info
    )
