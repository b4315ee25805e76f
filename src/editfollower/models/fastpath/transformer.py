"""The Transformer's training fast path: a decoder cache with preallocated keys and values and hand-written
single-query attention backward passes, for rollouts with gradients.

The plain :class:`~editfollower.models.transformer.KVCache` grows by ``torch.cat`` (each step copies the whole
cache) and lets autograd differentiate ``scaled_dot_product_attention`` for one query at a time. Here each layer's
keys and values live in buffers that a step writes one slot of, outside autograd, and the backward adds the key
and value gradients of :data:`LayerCache.CHUNK` steps at once with one batched product: the attention is
memory-bound, so touching the whole cache once per chunk instead of once per step is what pays. Same numbers as
the plain cache to float rounding (tests/test_physics_speed_equivalence.py). Inference keeps the plain cache.
:mod:`editfollower.models.transformer` registers it.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from editfollower.core.physics import Rollout, closed_loop

if TYPE_CHECKING:  # the model module registers this fast path: it imports this module, not the other way round
    from editfollower.models.transformer import TransformerFollower


class LayerCache:
    """One decoder layer's attention state during a rollout, outside autograd: keys and values (B*heads, T, d)
    of the horizon tokens in preallocated buffers, and the gradients that later queries send to them."""

    CHUNK = 16  # steps whose key/value gradients are added to the caches together

    def __init__(self, memory_k: Tensor, memory_v: Tensor) -> None:
        """memory_k, memory_v: (B*heads, H, d) cross-attention keys and values of the encoded history."""
        # a frozen encoder (knob-only training) wants no key/value gradients, and no sink backward collects them
        self.memory_wants_grad = memory_k.requires_grad or memory_v.requires_grad
        self.memory_k, self.memory_v = memory_k.detach(), memory_v.detach()
        self.k: Tensor | None = None
        self.v: Tensor | None = None
        self.length = 0
        self.d_k: Tensor | None = None  # gradients of the cached keys/values from flushed later queries
        self.d_v: Tensor | None = None
        self.last_backward: int | None = None  # self-attention steps must be differentiated last-first
        self.pending: list[tuple[Tensor, Tensor]] = []  # (d_scores, p) of this chunk's later queries
        self.pending_q: Tensor | None = None  # (BH, CHUNK, d): their queries and output gradients, by slot
        self.pending_out: Tensor | None = None
        self.memory_pending: list[tuple[Tensor, Tensor, Tensor, Tensor]] = []  # cross-attention: the same
        self.d_memory_k: Tensor | None = None
        self.d_memory_v: Tensor | None = None

    def append(self, k: Tensor, v: Tensor) -> int:
        """Store one token's keys and values (B*heads, d); returns its index."""
        t = self.length
        if self.k is None or t == self.k.shape[1]:
            capacity = max(128, 2 * t)
            grown_k, grown_v = (k.new_empty(k.shape[0], capacity, k.shape[1]) for _ in range(2))
            if self.k is not None:
                grown_k[:, :t], grown_v[:, :t] = self.k, self.v
            self.k, self.v = grown_k, grown_v
        self.k[:, t], self.v[:, t] = k, v
        self.length = t + 1
        return t

    def self_backward(self, t: int, d_out: Tensor, q: Tensor, p: Tensor, scale: float) -> tuple[Tensor, ...]:
        """Gradients (query, key, value) of step ``t``'s self-attention; steps come last-first."""
        if self.last_backward is not None and t >= self.last_backward:
            raise RuntimeError(
                "fastpath/transformer.py: the cached attention is differentiated once per rollout, last step first "
                "(no retain_graph, no second backward through the same rollout)"
            )
        if self.d_k is None:
            self.d_k, self.d_v = torch.zeros_like(self.k), torch.zeros_like(self.v)
            self.pending_q, self.pending_out = (q.new_empty(q.shape[0], self.CHUNK, q.shape[1]) for _ in range(2))
        self.last_backward = t
        d_q, d_scores = attend_backward(d_out, q, p, self.k[:, : t + 1], self.v[:, : t + 1], scale)
        # slot t's gradient: flushed later chunks + the pending later queries of this chunk + this query
        n = len(self.pending)
        self.pending.append((d_scores, p))
        self.pending_q[:, n], self.pending_out[:, n] = q, d_out
        queries, outs = self.pending_q[:, : n + 1], self.pending_out[:, : n + 1]  # (BH, P, d)
        scores_t = torch.stack([x[0][:, t] for x in self.pending], dim=1).unsqueeze(1)  # (BH, 1, P)
        p_t = torch.stack([x[1][:, t] for x in self.pending], dim=1).unsqueeze(1)
        d_k = torch.baddbmm(self.d_k[:, t : t + 1], scores_t, queries).squeeze(1)
        d_v = torch.baddbmm(self.d_v[:, t : t + 1], p_t, outs).squeeze(1)
        if n + 1 == self.CHUNK or t == 0:
            # the earlier keys 0 .. t-1 get this chunk's queries in one product; slots >= t are done
            if t:
                d_scores = torch.stack([x[0][:, :t] for x in self.pending], dim=2)  # (BH, t, P)
                probabilities = torch.stack([x[1][:, :t] for x in self.pending], dim=2)
                self.d_k[:, :t].baddbmm_(d_scores, queries)
                self.d_v[:, :t].baddbmm_(probabilities, outs)
            self.pending.clear()
        if t == 0:  # the first token comes last: free the buffers
            self.k = self.v = self.d_k = self.d_v = self.pending_q = self.pending_out = None
        return d_q, d_k, d_v

    def memory_backward(self, d_out: Tensor, q: Tensor, p: Tensor, scale: float) -> Tensor:
        """Gradient of one step's cross-attention query; the history's key/value gradients are collected where the
        keys want them."""
        d_q, d_scores = attend_backward(d_out, q, p, self.memory_k, self.memory_v, scale)
        if not self.memory_wants_grad:
            return d_q
        # detached: the saved query carries its graph, whose nodes hold this cache (a cycle gc cannot see)
        self.memory_pending.append((d_scores, q.detach(), p, d_out))
        if len(self.memory_pending) == self.CHUNK:
            self.flush_memory()
        return d_q

    def flush_memory(self) -> None:
        """Add the collected cross-attention key/value gradients with one batched product."""
        if not self.memory_pending:
            return
        d_scores, q, p, d_out = (torch.stack(x, dim=1) for x in zip(*self.memory_pending, strict=True))  # (BH, C, .)
        if self.d_memory_k is None:
            self.d_memory_k, self.d_memory_v = torch.zeros_like(self.memory_k), torch.zeros_like(self.memory_v)
        self.d_memory_k.baddbmm_(d_scores.transpose(1, 2), q)
        self.d_memory_v.baddbmm_(p.transpose(1, 2), d_out)
        self.memory_pending.clear()

    def release(self) -> tuple[Tensor | None, Tensor | None]:
        """After every cross-attention step's backward: the history's key/value gradients (None if none ran)."""
        self.flush_memory()
        grads = self.d_memory_k, self.d_memory_v
        self.d_memory_k = self.d_memory_v = None
        return grads


def attend(q: Tensor, keys: Tensor, values: Tensor, scale: float) -> tuple[Tensor, Tensor]:
    """Single-query attention: q (BH, d), keys/values (BH, T, d) -> (output (BH, d), probabilities (BH, T))."""
    scores = torch.bmm(q.unsqueeze(1), keys.transpose(1, 2)).squeeze(1).mul_(scale)
    p = torch.softmax(scores, dim=-1)
    return torch.bmm(p.unsqueeze(1), values).squeeze(1), p


def attend_backward(
    d_out: Tensor, q: Tensor, p: Tensor, keys: Tensor, values: Tensor, scale: float
) -> tuple[Tensor, Tensor]:
    """Adjoint of :func:`attend` for the query: (d_q (BH, d), d_scores (BH, T), scaled)."""
    d_p = torch.bmm(d_out.unsqueeze(1), values.transpose(1, 2)).squeeze(1)
    d_scores = p * (d_p - (p * d_p).sum(-1, keepdim=True))
    d_scores.mul_(scale)
    return torch.bmm(d_scores.unsqueeze(1), keys).squeeze(1), d_scores


class _SelfAttention(torch.autograd.Function):
    """The new token (queries, keys, values (BH, d)) attends to itself and every cached earlier token."""

    @staticmethod
    def forward(ctx, q: Tensor, k: Tensor, v: Tensor, cache: LayerCache, scale: float):  # type: ignore[override]
        t = cache.append(k, v)
        out, p = attend(q, cache.k[:, : t + 1], cache.v[:, : t + 1], scale)
        ctx.cache, ctx.t, ctx.scale = cache, t, scale
        ctx.save_for_backward(q, p)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, d_out: Tensor):  # type: ignore[override]
        q, p = ctx.saved_tensors
        return (*ctx.cache.self_backward(ctx.t, d_out, q, p, ctx.scale), None, None)


class _MemoryAttention(torch.autograd.Function):
    """The new token's queries (BH, d) attend to the encoded history; the history's key and value gradients are
    deferred to the layer cache (summed in :class:`_MemorySink`)."""

    @staticmethod
    def forward(ctx, q: Tensor, memory_k: Tensor, memory_v: Tensor, cache: LayerCache, scale: float):  # type: ignore[override]
        out, p = attend(q, memory_k, memory_v, scale)
        ctx.cache, ctx.scale = cache, scale
        ctx.save_for_backward(q, p)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, d_out: Tensor):  # type: ignore[override]
        q, p = ctx.saved_tensors
        return ctx.cache.memory_backward(d_out, q, p, ctx.scale), None, None, None, None


class _MemorySink(torch.autograd.Function):
    """Identity on the history's cross-attention keys and values (BH, H, d). Every step's attention uses its
    outputs, so autograd runs its backward after all of theirs: that is where the deferred gradients join."""

    @staticmethod
    def forward(ctx, memory_k: Tensor, memory_v: Tensor, cache: LayerCache):  # type: ignore[override]
        ctx.cache = cache
        return memory_k.view_as(memory_k), memory_v.view_as(memory_v)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, d_k: Tensor, d_v: Tensor):  # type: ignore[override]
        d_memory_k, d_memory_v = ctx.cache.release()
        if d_memory_k is None:  # no step was differentiated
            return d_k, d_v, None
        return d_k + d_memory_k, d_v + d_memory_v, None


class TrainingCache:
    """A :class:`~editfollower.models.transformer.Cache` over :class:`LayerCache`: what
    :meth:`~editfollower.models.transformer.DecoderLayer.forward` calls, in the (B, D) layout it uses."""

    def __init__(self, memory_k: Tensor, memory_v: Tensor) -> None:
        """memory_k, memory_v: (B, heads, H, D / heads), as ``DecoderLayer.memory`` gives them."""
        b, self.heads, n, d = memory_k.shape
        self.scale = 1.0 / math.sqrt(d)  # scaled_dot_product_attention's default
        k, v = (x.reshape(b * self.heads, n, d) for x in (memory_k, memory_v))
        self.layer = LayerCache(k, v)
        self.memory = _MemorySink.apply(k, v, self.layer)

    def heads_of(self, x: Tensor) -> Tensor:
        """(B, D) -> (B * heads, D / heads)."""
        return x.reshape(x.shape[0] * self.heads, -1)

    def attend_self(self, q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        b = q.shape[0]
        heads = self.heads_of
        return _SelfAttention.apply(heads(q), heads(k), heads(v), self.layer, self.scale).reshape(b, -1)

    def attend_memory(self, q: Tensor) -> Tensor:
        b = q.shape[0]
        return _MemoryAttention.apply(self.heads_of(q), *self.memory, self.layer, self.scale).reshape(b, -1)


def transformer_rollout(
    model: TransformerFollower, history: Tensor, leader_speed: Tensor, dt: float, psi: Tensor | None
) -> Rollout:
    """The training rollout of a Transformer with :class:`TrainingCache` in every decoder layer: the model's own
    ``begin`` and ``step``, the closed loop of :func:`editfollower.core.physics.closed_loop`."""
    state = model.begin(history, psi, cache=TrainingCache)

    def step(k: int, observation: Tensor) -> Tensor:
        nonlocal state
        command, state = model.step(state, observation)
        return command

    return closed_loop(step, history, leader_speed, dt)
