"""``transformer``: an encoder over the embedded history, a causal decoder that steps through the horizon.

Unlike the paper's decoder (and TransFollower's), which see only the leader's speed and psi in the horizon,
this decoder is fed back its own simulated state at every step (docs/design.md, "Closed loop"): each new token is
the standardized ``[gap, v_leader, v_follower, dv, (psi)]`` the follower observes now. Decoding is incremental:
each layer keeps the keys and values of the tokens so far in a cache, so each step costs one token's attention.

:meth:`DecoderLayer.forward` is the one definition of a decoder step. Where the keys and values live is the
cache's business: :class:`KVCache` (the default, grown by one token per step), :class:`SlotCache` (a fixed
capacity, whose tensors are the ONNX export's state) or the training fast path's
(:mod:`editfollower.models.fastpath.transformer`); a cache takes one token's queries, keys and values (B, width) and
returns its attention (B, width). :class:`TransformerState` holds the caches between steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple, Protocol

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from editfollower.core import fastpath
from editfollower.data.windows import Normalization
from editfollower.models.base import CarFollowingModel, ModelConfig, bounded_acceleration
from editfollower.models.fastpath.transformer import transformer_rollout
from editfollower.models.knob_branch import KnobBranch

MAX_POSITIONS = 1024  # history + horizon steps the positional table covers


def sinusoidal_positions(n: int, dim: int) -> Tensor:
    """(n, dim) sinusoidal positional encoding (Vaswani et al.)."""
    position = torch.arange(n, dtype=torch.float32).unsqueeze(1)
    frequency = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    table = torch.zeros(n, dim)
    table[:, 0::2] = torch.sin(position * frequency)
    table[:, 1::2] = torch.cos(position * frequency[: dim // 2])
    return table


class Cache(Protocol):
    """Keys and values one decoder layer attends to: the encoded history's and the horizon tokens' so far."""

    def attend_self(self, q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        """Store the new token's k, v (B, D) and return its queries' q (B, D) attention over every token so far
        (itself included: causal by construction), (B, D)."""
        ...

    def attend_memory(self, q: Tensor) -> Tensor:
        """Attention (B, D) of the new token's queries q (B, D) over the encoded history."""
        ...


class KVCache:
    """The plain cache of a rollout: keys and values (B, heads, T, D / heads), grown by ``torch.cat`` per token,
    attended with ``scaled_dot_product_attention``; autograd differentiates all of it."""

    def __init__(self, memory_k: Tensor, memory_v: Tensor) -> None:
        """memory_k, memory_v: (B, heads, H, D / heads), the history's cross-attention keys and values."""
        self.heads = memory_k.shape[1]
        self.memory_k, self.memory_v = memory_k, memory_v
        self.k: Tensor | None = None  # (B, heads, T, D / heads) of the horizon tokens so far
        self.v: Tensor | None = None

    def split(self, x: Tensor) -> Tensor:
        """(B, D) -> (B, heads, 1, D / heads)."""
        return x.unflatten(-1, (self.heads, -1)).unsqueeze(2)

    def attend_self(self, q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        k, v = self.split(k), self.split(v)
        self.k = k if self.k is None else torch.cat([self.k, k], dim=2)
        self.v = v if self.v is None else torch.cat([self.v, v], dim=2)
        return F.scaled_dot_product_attention(self.split(q), self.k, self.v).flatten(1)

    def attend_memory(self, q: Tensor) -> Tensor:
        return F.scaled_dot_product_attention(self.split(q), self.memory_k, self.memory_v).flatten(1)


class SlotCache:
    """A cache of fixed capacity C: the horizon tokens' keys and values written one slot per step, the unwritten
    slots masked out, so that the attention is that of :class:`KVCache` to float rounding. Its tensors are plain
    graph state (the ONNX export's); a token past the capacity has no slot, and its attention is NaN, never a
    silently wrong command.

    Attributes:
        k, v: (B, heads, C, D / heads) the stored tokens. memory_k, memory_v: (B, heads, H, D / heads) the history's.
        slot: (B,) int64, the slot the next token is written to (tokens stored so far).
    """

    def __init__(self, k: Tensor, v: Tensor, memory_k: Tensor, memory_v: Tensor, slot: Tensor) -> None:
        self.k, self.v, self.memory_k, self.memory_v, self.slot = k, v, memory_k, memory_v, slot
        self.scale = 1.0 / math.sqrt(k.shape[-1])  # scaled_dot_product_attention's default

    @classmethod
    def empty(cls, capacity: int) -> Callable[[Tensor, Tensor], SlotCache]:
        """The cache factory of :meth:`TransformerFollower.begin` for ``capacity`` tokens after the history."""

        def make(memory_k: Tensor, memory_v: Tensor) -> SlotCache:
            # zeros from the keys themselves: a traced zeros_like of an intermediate freezes its batch size
            zeros = (memory_k[:, :, :1] * 0.0).repeat(1, 1, capacity, 1)
            slot = torch.zeros(memory_k.shape[0], dtype=torch.long, device=memory_k.device)
            return cls(zeros, zeros.clone(), memory_k, memory_v, slot)

        return make

    @classmethod
    def resume(cls, k: Tensor, v: Tensor, memory_k: Tensor, memory_v: Tensor, position: Tensor) -> SlotCache:
        """The cache of a :class:`TransformerState` whose ``position`` (B,) int64 is the next token's (H + tokens
        stored), from its tensors (as :attr:`k`, :attr:`v`, :attr:`memory_k`, :attr:`memory_v`)."""
        return cls(k, v, memory_k, memory_v, position - memory_k.shape[2])

    def tensors(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(k, v, memory_k, memory_v): the cache as :meth:`resume` takes it."""
        return self.k, self.v, self.memory_k, self.memory_v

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
        slots = torch.arange(self.k.shape[2], device=self.slot.device).unsqueeze(0)  # (1, C)
        written = (slots == self.slot.unsqueeze(1))[:, None, :, None]  # (B, 1, C, 1): this token's slot
        self.k = torch.where(written, self.split(k).unsqueeze(2), self.k)
        self.v = torch.where(written, self.split(v).unsqueeze(2), self.v)
        out = self.attend(q, self.k, self.v, (slots <= self.slot.unsqueeze(1))[:, None, :])  # it and the earlier
        out = torch.where((self.slot < self.k.shape[2]).unsqueeze(1), out, math.nan)
        self.slot = self.slot + 1
        return out

    def attend_memory(self, q: Tensor) -> Tensor:
        return self.attend(q, self.memory_k, self.memory_v)


class TransformerState(NamedTuple):
    """The state of :class:`TransformerFollower` between two steps (the ONNX export's state, by field order). The
    caches take each new token in place; a field a configuration does not use is None.

    Attributes:
        position: the next token's position, H + tokens decoded since begin: an int, or (B,) int64 (the ONNX
            export's).
        caches: one :class:`Cache` per decoder layer.
        knob_h, knob_c: (B, knob_branch) the knob branch's cell state.
        knob_event: (B, 1) the event's offset of the raw command from the knob branch.
        psi: (B,) the raw psi the network reads (:meth:`~editfollower.models.base.CarFollowingModel.request_input`);
            None for a baseline.
    """

    position: int | Tensor
    caches: tuple[Cache, ...]
    knob_h: Tensor | None
    knob_c: Tensor | None
    knob_event: Tensor | None
    psi: Tensor | None


class DecoderLayer(nn.Module):
    """Pre-norm decoder layer: causal self-attention over cached tokens, cross-attention to the history, MLP."""

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"transformer width {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.norm_self, self.norm_cross, self.norm_mlp = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.self_out = nn.Linear(dim, dim)
        self.cross_q = nn.Linear(dim, dim)
        self.cross_kv = nn.Linear(dim, 2 * dim)
        self.cross_out = nn.Linear(dim, dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))
        self.dropout = nn.Dropout(dropout)

    def memory(self, memory: Tensor) -> tuple[Tensor, Tensor]:
        """Cross-attention keys and values (B, heads, H, D / heads) of the encoded history (B, H, D)."""
        k, v = self.cross_kv(memory).chunk(2, dim=-1)  # (B, H, D) each
        return tuple(t.unflatten(-1, (self.heads, -1)).transpose(1, 2) for t in (k, v))  # type: ignore[return-value]

    def forward(self, x: Tensor, cache: Cache) -> Tensor:
        """One new token x (B, D) -> (B, D); ``cache`` holds the history's and the earlier tokens' keys/values."""
        q, k, v = self.qkv(self.norm_self(x)).chunk(3, dim=-1)
        x = x + self.dropout(self.self_out(cache.attend_self(q, k, v)))
        x = x + self.dropout(self.cross_out(cache.attend_memory(self.cross_q(self.norm_cross(x)))))
        return x + self.dropout(self.mlp(self.norm_mlp(x)))


class TransformerFollower(CarFollowingModel):
    """Transformer car-following model with a closed-loop, incrementally decoded horizon."""

    def __init__(self, config: ModelConfig, normalization: Normalization) -> None:
        super().__init__(config, normalization)
        dim = config.hidden
        n = self.n_network_inputs  # without psi beside a knob branch
        self.embed_history = nn.Linear(n, dim)  # (B, H, n) -> (B, H, D)
        self.embed_step = nn.Linear(n, dim)  # (B, n) -> (B, D)
        self.register_buffer("positions", sinusoidal_positions(MAX_POSITIONS, dim), persistent=False)
        layer = nn.TransformerEncoderLayer(
            dim, config.heads, 4 * dim, config.dropout, batch_first=True, norm_first=True
        )
        self.encoder = nn.TransformerEncoder(layer, config.layers, enable_nested_tensor=False)
        self.encoder_norm = nn.LayerNorm(dim)
        self.decoder = nn.ModuleList(
            DecoderLayer(dim, config.heads, config.dropout) for _ in range(config.decoder_layers)
        )
        self.decoder_norm = nn.LayerNorm(dim)
        # [decoded token, x] (B, D + n) -> raw command (B, 1)
        self.head = nn.Sequential(nn.Linear(dim + n, dim), nn.Tanh(), nn.Linear(dim, 1))
        # the knob branch: it reads the decoded token and offsets the raw command
        self.knob = KnobBranch(self.n_inputs, config.knob_branch, 1, dim) if config.knob_branch else None

    def begin(
        self, history: Tensor, psi: Tensor | None, cache: Callable[[Tensor, Tensor], Cache] = KVCache
    ) -> TransformerState:
        """Encode the history (B, H, 4) raw with the requests psi (B,) raw: the state before the first step, each
        decoder layer's cache made by ``cache`` from the history's keys and values (:class:`KVCache`,
        :meth:`SlotCache.empty`, or a fast path's)."""
        psi = self.request_input(history, psi)
        n = history.shape[1]
        x = self.embed_history(self.network_inputs(history, psi)) + self.positions[:n]
        memory = self.encoder_norm(self.encoder(x))  # (B, H, D)
        caches = tuple(cache(*layer.memory(memory)) for layer in self.decoder)
        if self.knob is None:
            return TransformerState(n, caches, None, None, None, psi)
        (knob_h, knob_c), knob_event = self.knob_begin(history, psi)
        return TransformerState(n, caches, knob_h, knob_c, knob_event, psi)

    def step(self, state: TransformerState, observation: Tensor) -> tuple[Tensor, TransformerState]:
        """observation (B, 4) raw -> acceleration (B,) [m/s^2] and the next state; the caches take the new token."""
        x_in = self.network_inputs(observation, state.psi)  # (B, n)
        position = state.position
        if isinstance(position, int) and position >= MAX_POSITIONS:
            raise ValueError(f"transformer positions cover {MAX_POSITIONS} steps; the window is longer")
        x = self.embed_step(x_in) + self.positions[position]  # (B, D)
        for layer, cache in zip(self.decoder, state.caches, strict=True):
            x = layer(x, cache)
        h = self.decoder_norm(x)
        raw = self.head(torch.cat([h, x_in], dim=-1))  # (B, 1)
        state = state._replace(position=position + 1)
        if self.knob is None:
            return bounded_acceleration(raw.squeeze(-1)), state
        # the branch reads the decoded token and offsets the command
        offset, (knob_h, knob_c) = self.knob_step((state.knob_h, state.knob_c), observation, state.psi, h)
        raw = raw + state.knob_event + offset
        return bounded_acceleration(raw.squeeze(-1)), state._replace(knob_h=knob_h, knob_c=knob_c)


# the model's fast paths (editfollower.core.fastpath): the dependency points from the model to its accelerator
fastpath.register(TransformerFollower, rollout=transformer_rollout)
