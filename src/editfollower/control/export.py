"""Export a trained checkpoint's one-step policy to ONNX, so that an embedded ACC can run it step by step.

``export_checkpoint("model.pt", "follower.onnx")`` writes two ONNX graphs (opset 17, float32, dynamic batch):

- ``follower.onnx``, the **step** graph: ``observation`` (B, 4) raw ``[gap m, v_leader m/s, v_follower m/s,
  dv m/s]`` (:class:`~editfollower.core.types.Feature`), the recurrent state tensors, and ``psi`` (B,) raw for an
  absolute ``Edit_`` model whose step reads it -> ``acceleration`` (B,) [m/s^2], the model's own command
  (within :data:`~editfollower.core.physics.ACCEL_LIMIT`), and the next state (``next_<name>`` for every state
  input ``<name>``);
- ``follower.begin.onnx``, the **begin** graph: ``history`` (B, H, 4) raw, oldest row first (the last row is the
  state at the first step; H is dynamic, except for the transformer, whose begin takes exactly the training H:
  the metadata's ``history_steps``) and ``psi`` (B,) for an ``Edit_`` model -> the initial state, named as the
  step graph's state inputs.

Both graphs are the model's own ``begin`` and ``step``, traced: thin wrappers flatten the model's typed state
(:class:`~editfollower.models.lstm.LSTMState`, :class:`~editfollower.models.lstm_idm.LSTMIDMState`,
:class:`~editfollower.models.idm.IDMState`, :class:`~editfollower.models.transformer.TransformerState`) to
tensors by its field order (:class:`_Layout`); a relative model's state ends with ``psi_input``, the psi its
network reads (only begin sees the history it is relative to).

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
``transformer``               ``position`` (B,) int64, the next token's position (H + tokens decoded since begin),
                              then per decoder layer ``i``: ``key_i``, ``value_i`` (B, heads, max_steps,
                              width / heads), a cache with a fixed capacity, and ``memory_key_i``,
                              ``memory_value_i`` (B, heads, H, width / heads); with a knob branch then
                              ``knob_h``, ``knob_c``, ``knob_event`` as for ``lstm``.
============================  ================================================================================

Transformer (the choice where the task left room): torch's KV cache grows by one token per step; the ONNX state
is a cache of fixed capacity ``max_steps`` (default: the training horizon, 110 steps at 10 Hz), written one slot
per step, with the unwritten slots masked out, so the numbers equal torch's step for step. After ``max_steps``
steps the graph returns NaN accelerations instead of silently wrong ones: re-run ``begin`` from the last H
observations first, as :class:`~editfollower.control.follower.Follower` does every ``refresh_s`` (the model was trained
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

The transformer's graphs run with :class:`~editfollower.models.transformer.SlotCache` (the fixed-capacity cache,
graph state) in place of the growing :class:`~editfollower.models.transformer.KVCache`, and its encoder with
nn.TransformerEncoderLayer's plain ops (its fused inference kernel has no ONNX form); the sequence length of
traced nn.MultiheadAttention is frozen, hence the begin graph's fixed H.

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

import contextlib
import copy
import importlib
import inspect
import io
import json
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from editfollower import __version__
from editfollower.core.errors import EditFollowerError, MissingDependencyError
from editfollower.core.files import atomic_write, check_output, check_outputs_apart
from editfollower.core.physics import ACCEL_LIMIT, IDM_BOUNDS, IDMParams
from editfollower.core.types import N_STATE_FEATURES, Feature
from editfollower.data.windows import HISTORY_S, HORIZON_S, HZ
from editfollower.models import CarFollowingModel
from editfollower.models.checkpoint import Checkpoint, load_checkpoint
from editfollower.models.transformer import MAX_POSITIONS, SlotCache, TransformerFollower

FORMAT = "editfollower.onnx/2"  # 2: the transformer's state ``position`` (was ``step``)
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


def check_export_outputs(path: str | Path, inputs: Sequence[str | Path | Checkpoint] = ()) -> None:
    """Refuse an export path (the step graph's, or the begin graph's beside it) that cannot be written, or that
    is one of ``inputs`` (the checkpoint), before anything is traced or written.

    Raises:
        OutputError: naming the path (see :func:`editfollower.core.files.check_output`).
    """
    outputs = [Path(path), begin_path_for(path)]
    for output in outputs:
        check_output(output)
    check_outputs_apart(outputs, [i for i in inputs if not isinstance(i, Checkpoint)])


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
# The graphs: the model's own begin and step, its typed state flattened to tensors by field order


class _Layout:
    """How a model's typed state (a NamedTuple: :class:`~editfollower.models.lstm.LSTMState`, ...) travels as graph
    tensors, by field order: a None field stays out; a tensor is itself; :class:`IDMParams` one (B, 6) tensor
    ``[v0, T, a, b, delta, s0]``; an int position a (B,) int64 tensor; the transformer's caches
    (:class:`SlotCache`) four tensors per decoder layer. The ``psi`` field (the psi the network reads) is the
    state's tensor ``psi_input`` for a relative model (only begin sees the history it is relative to) and the step
    graph's input ``psi`` for an absolute one (the request itself: a caller may change it at any step).

    Attributes:
        state_type: the NamedTuple class. kinds: field -> how it travels (``none``, ``tensor``, ``params``,
            ``position``, ``caches``, ``psi_input``, ``psi``). names: the state tensors' names, in order.
        step_psi: whether the step graph takes ``psi`` as an input.
    """

    def __init__(self, template: Any, relative: bool) -> None:
        """``template``: a state from the model's begin (which fields it fills); ``relative``: whether the model
        reads its request relative to the history."""
        self.state_type = type(template)
        self.kinds: dict[str, str] = {}
        self.names: list[str] = []
        for field, value in zip(template._fields, template, strict=True):
            kind = self._kind(field, value, relative)
            self.kinds[field] = kind
            if kind == "caches":
                self.names += [
                    f"{n}_{i}" for i in range(len(value)) for n in ("key", "value", "memory_key", "memory_value")
                ]
            elif kind == "psi_input":
                self.names.append("psi_input")
            elif kind not in ("none", "psi"):
                self.names.append(field)
        self.step_psi = "psi" in self.kinds.values()

    @staticmethod
    def _kind(field: str, value: Any, relative: bool) -> str:
        if value is None:
            return "none"
        if field == "psi":
            return "psi_input" if relative else "psi"
        if isinstance(value, IDMParams):
            return "params"
        if isinstance(value, int):
            return "position"
        return "caches" if isinstance(value, tuple) else "tensor"

    def flatten(self, state: Any, history: Tensor | None = None) -> tuple[Tensor, ...]:
        """The state's tensors in :attr:`names` order; ``history`` (B, H, 4), in a begin graph, sets the batch of
        the fields a begin leaves without one (a global IDM's parameters, the first position)."""
        out: list[Tensor] = []
        for field, value in zip(state._fields, state, strict=True):
            kind = self.kinds[field]
            if kind == "params":
                values = torch.stack(list(value.as_dict().values()), dim=-1)  # (6,) or (B, 6)
                out.append(values if history is None else torch.zeros_like(history[:, 0, :1]) + values)
            elif kind == "position":
                out.append(value if history is None else torch.zeros_like(history[:, 0, 0], dtype=torch.long) + value)
            elif kind == "caches":
                out += [t for cache in value for t in cache.tensors()]
            elif kind in ("tensor", "psi_input"):
                out.append(value)
        return tuple(out)

    def unflatten(self, tensors: Sequence[Tensor], psi: Tensor | None) -> Any:
        """The typed state from :meth:`flatten`'s tensors, and the step graph's request ``psi`` where it takes one."""
        values: dict[str, Any] = {}
        rest = iter(tensors)
        for field, kind in self.kinds.items():
            if kind == "none":
                values[field] = None
            elif kind == "psi":
                values[field] = psi
            elif kind == "params":
                values[field] = IDMParams(*next(rest).unbind(-1))
            elif kind == "caches":  # after the position, which says where each cache writes next
                layers = sum(name.startswith("key_") for name in self.names)
                tensors_ = [next(rest) for _ in range(4 * layers)]
                position = values["position"]
                values[field] = tuple(
                    SlotCache.resume(*tensors_[i : i + 4], position) for i in range(0, len(tensors_), 4)
                )
            else:
                values[field] = next(rest)
        return self.state_type(**values)


class _Begin(nn.Module):
    """The begin graph: ``history`` (B, H, 4) [, ``psi`` (B,)] -> the state tensors of the model's own ``begin``."""

    def __init__(self, model: CarFollowingModel, layout: _Layout, options: dict[str, Any]) -> None:
        super().__init__()
        self.model, self.layout, self.options = model, layout, options

    def forward(self, history: Tensor, *psi: Tensor) -> tuple[Tensor, ...]:
        state = self.model.begin(history, psi[0] if psi else None, **self.options)
        return self.layout.flatten(state, history)


class _Step(nn.Module):
    """The step graph: ``observation`` (B, 4), the state tensors [, ``psi`` (B,)] -> the command of the model's own
    ``step`` (B,) [m/s^2] and the next state tensors."""

    def __init__(self, model: CarFollowingModel, layout: _Layout) -> None:
        super().__init__()
        self.model, self.layout = model, layout

    def forward(self, observation: Tensor, *inputs: Tensor) -> tuple[Tensor, ...]:
        n = len(self.layout.names)
        psi = inputs[n] if self.layout.step_psi else None
        command, state = self.model.step(self.layout.unflatten(inputs[:n], psi), observation)
        return (command, *self.layout.flatten(state))


def _graphs(model: CarFollowingModel, max_steps: int) -> tuple[_Begin, _Step, _Layout]:
    """(begin graph, step graph, state layout) of ``model``; the transformer's caches are fixed-capacity
    :class:`SlotCache` objects of ``max_steps`` tokens."""
    options = {"cache": SlotCache.empty(max_steps)} if isinstance(model, TransformerFollower) else {}
    with torch.no_grad():
        history = _example(1, 2, 0)
        psi = _psi_example(model, 1, 0) if model.config.conditioned else None
        template = model.begin(history, psi, **options)
    layout = _Layout(template, model.config.request == "relative")
    return _Begin(model, layout, options), _Step(model, layout), layout


# ---------------------------------------------------------------------------------------------------------------
# Export


@contextlib.contextmanager
def _unfused_attention() -> Iterator[None]:
    """nn.TransformerEncoderLayer's plain ops, not its fused inference kernel (which has no ONNX form)."""
    before = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        yield
    finally:
        torch.backends.mha.set_fastpath_enabled(before)


def _to_onnx(graph: nn.Module, args: tuple[Tensor, ...], inputs: list[str], outputs: list[str], dynamic: dict) -> bytes:
    """Serialized ONNX of ``graph`` traced on ``args`` (TorchScript exporter, dynamic axes as given)."""
    buffer = io.BytesIO()
    options: dict[str, Any] = {}
    if "dynamo" in inspect.signature(torch.onnx.export).parameters:
        options["dynamo"] = False
    with warnings.catch_warnings(), _unfused_attention():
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


def _check(ort: Any, data: bytes, graph: nn.Module, args: tuple[Tensor, ...], inputs: list[str], what: str) -> None:
    """Run the serialized graph in onnxruntime on ``args``; refuse an export whose outputs differ from torch's."""
    session = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    got = session.run(None, {name: a.numpy() for name, a in zip(inputs, args, strict=True)})
    with torch.no_grad(), _unfused_attention():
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
    check_export_outputs(path)
    capacity = _capacity(model, history_steps, horizon_steps, max_steps)
    original, model = model, _frozen_copy(model)
    begin, step, layout = _graphs(model, capacity)
    state = layout.names
    begin_inputs = ["history", *(["psi"] if model.config.conditioned else [])]
    step_inputs = ["observation", *state, *(["psi"] if layout.step_psi else [])]
    step_outputs = ["acceleration", *(f"next_{name}" for name in state)]
    # the transformer's begin takes exactly H rows: traced nn.MultiheadAttention freezes the sequence length
    history_axis = None if isinstance(model, TransformerFollower) else "history"
    trace_begin, trace_step = _arguments(begin, step, layout, 2, history_steps, 0, advance=0)
    begin_data = _to_onnx(begin, trace_begin, begin_inputs, state, _dynamic_axes(begin_inputs + state, history_axis))
    step_data = _to_onnx(step, trace_step, step_inputs, step_outputs, _dynamic_axes(step_inputs + step_outputs))
    common = _metadata(original, path, dt, history_steps, horizon_steps, capacity, state, info)
    common.update(
        begin_inputs=json.dumps(begin_inputs),
        begin_outputs=json.dumps(state),
        step_inputs=json.dumps(step_inputs),
        step_outputs=json.dumps(step_outputs),
    )
    begin_data, step_data = (
        _with_metadata(
            onnx,
            data,
            {**common, "graph": graph, "inputs": common[f"{graph}_inputs"], "outputs": common[f"{graph}_outputs"]},
        )
        for graph, data in (("begin", begin_data), ("step", step_data))
    )
    # checked at another batch size, history length (where it is dynamic) and step than traced: what the tracer
    # froze shows here
    check_history = history_steps if history_axis is None else history_steps + 3
    check_begin, check_step = _arguments(begin, step, layout, 3, check_history, 1, advance=2)
    _check(ort, begin_data, begin, check_begin, begin_inputs, "begin")
    _check(ort, step_data, step, check_step, step_inputs, "step")

    step_path, begin_file = Path(path), begin_path_for(path)
    had_begin = begin_file.exists()
    atomic_write(begin_file, lambda tmp: tmp.write_bytes(begin_data), suffix=".onnx")
    try:
        atomic_write(step_path, lambda tmp: tmp.write_bytes(step_data), suffix=".onnx")
    except BaseException:
        if not had_begin:  # no begin graph of its own left beside a step graph that was not written
            begin_file.unlink(missing_ok=True)
        raise
    return OnnxExport(
        step_path=step_path,
        begin_path=begin_file,
        state=tuple(state),
        step_inputs=tuple(step_inputs),
        step_outputs=tuple(step_outputs),
        begin_inputs=tuple(begin_inputs),
        begin_outputs=tuple(state),
        metadata=common,
    )


def _capacity(model: CarFollowingModel, history_steps: int, horizon_steps: int, max_steps: int | None) -> int:
    """The transformer's cache capacity (``max_steps``, default ``horizon_steps``), checked; ``horizon_steps`` for
    the other models, which refuse ``max_steps``."""
    capacity = int(max_steps if max_steps is not None else horizon_steps)
    if isinstance(model, TransformerFollower):
        if capacity < 1 or history_steps + capacity > MAX_POSITIONS:
            raise EditFollowerError(
                f"transformer export: max_steps must be 1 .. {MAX_POSITIONS - history_steps} "
                f"(history {history_steps} + decoded steps within the {MAX_POSITIONS} positions), got {capacity}"
            )
    elif max_steps is not None:
        raise EditFollowerError(f"max_steps is for the transformer's cache; {model.config.display_name} has no cache")
    return capacity


def _arguments(
    begin: _Begin, step: _Step, layout: _Layout, batch: int, steps: int, seed: int, advance: int
) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...]]:
    """Example (begin inputs, step inputs) of ``batch`` histories of ``steps`` rows; the step's state ``advance``
    torch steps after begin."""
    history = _example(batch, steps, seed)
    psi = _psi_example(begin.model, batch, seed)
    begin_args = (history, psi) if begin.model.config.conditioned else (history,)
    step_psi = (psi,) if layout.step_psi else ()
    observation = history[:, -1].clone()
    with torch.no_grad(), _unfused_attention():
        state = begin(*begin_args)
        for _ in range(advance):
            _, *state = step(observation, *state, *step_psi)
    return begin_args, (observation, *state, *step_psi)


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
    """Export a checkpoint file (or a loaded :class:`~editfollower.models.checkpoint.Checkpoint`) to ONNX.

    ``dt``, H and F come from the checkpoint's training config (``hz``, ``history_s``, ``horizon_s``). See
    :func:`export_model` for ``path``, ``max_steps`` and the errors; a missing, corrupt or foreign checkpoint
    raises the checkpoint's own DataError / SchemaError naming the file.
    """
    _import_onnx()  # before loading: a missing extra is the first thing to tell
    check_export_outputs(path, [checkpoint])
    ck = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint)
    windows = ck.run_config.windows
    hz = windows.hz
    history = max(1, round(windows.history_s * hz))
    horizon = max(1, round(windows.horizon_s * hz))
    info = {"checkpoint_version": ck.version, "dataset_fingerprint": ck.fingerprint}
    return export_model(
        ck.model, path, dt=1.0 / hz, history_steps=history, horizon_steps=horizon, max_steps=max_steps, info=info
    )
