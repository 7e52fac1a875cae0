"""Action-chunked transformer policy and critic ensemble, and their config (REFERENCE.md §8).

Observations are flat vectors (B, O) that concatenate the input tokens in ``token_dims`` order
(default: MiniLM language 384, DINOv2 top camera 768, DINOv2 side camera 768, proprio 12), so they fit
the replay buffer's (C, O) rows unchanged. Each token is projected to ``d_model`` and gets a learned
type embedding.

- ``ChunkedPolicy``: a 1-layer transformer decoder (8 heads) whose ``chunk_len`` learned queries (one
  per future step) self-attend and cross-attend to the input tokens; a linear head per query gives the
  mean and the state-dependent log-std of every action dimension. The policy is a tanh-Gaussian over
  the FLATTENED chunk (B, H * A) (step-major: index h * A + a), so ``networks.tanh_gaussian_log_prob``,
  ``sample_tanh_gaussian`` and ``gaussian_kl`` apply unchanged. No LayerNorm (the paper keeps
  LayerNorm only in the critics). ~1.5M parameters at the default config.
- ``ChunkCritic``: a 1-layer transformer encoder (pre-LayerNorm) over [input tokens, H action tokens,
  a readout token]; Q is read from the readout token. ``ChunkCriticEnsemble`` vmaps 5 members.
- ``ChunkedConfig`` holds the architecture and the hyper-parameters of both learners that train these
  networks: AWR + IQL offline (``rl/chunked_iql.py``) and KL-regularised SAC online (``rl/chunked.py``).
- Acting: ``deterministic_chunks`` (tanh of the mean, no sampling at rollout) and ``ensembled_actions``
  (one rollout step through the temporal ensemble of ``rl/chunking.py``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from rewind_jax.rl import chunking
from rewind_jax.rl import networks as nets

GRASP_KL_ALPHA = 20.0
"""KL weight alpha for grasping tasks (paper §8)."""
DEFAULT_KL_ALPHA = 10.0
"""KL weight alpha for every other task."""


def kl_alpha_for(grasping: bool) -> float:
    """The paper's per-task KL weight: 20 for grasping tasks, 10 otherwise."""
    return GRASP_KL_ALPHA if grasping else DEFAULT_KL_ALPHA


@dataclasses.dataclass(frozen=True)
class ChunkedConfig:
    """Chunked policy / critic architecture and KL-regularised SAC hyper-parameters (defaults: paper §8)."""

    token_dims: Sequence[int] = (384, 768, 768, 12)
    """Widths of the input tokens concatenated in the observation: language, camera views..., proprio."""
    chunk_len: int = 60
    """H: future actions predicted per step (60 = 2 s at 30 Hz)."""
    act_dim: int = 12
    """A: action dimensions per step (two 6-joint arms, absolute joint targets in [-1, 1])."""
    d_model: int = 256
    """Transformer width (policy and critic)."""
    num_heads: int = 8
    """Attention heads."""
    ff_dim: int = 1024
    """Hidden width of the transformer feed-forward block."""
    num_critics: int = 5
    """Critic ensemble size N."""
    critics_sampled: int = 2
    """Target members k drawn without replacement per critic step; the target uses their minimum."""
    kl_alpha: float = DEFAULT_KL_ALPHA
    """Initial weight of KL(pi || pi_pretrained) in the actor loss and the critic target (10; 20 for
    grasping). Copied into ``ChunkedSACState.kl_alpha`` (a traced scalar), so one compiled update serves
    every task's alpha."""
    backup_kl: bool = True
    """Subtract gamma * alpha * KL(s') in the critic target, as in the paper."""
    prior_log_std_min: float | None = None
    """Floor on the prior's log-std inside every KL (None = none, the paper); e.g. -2.0 keeps a
    near-deterministic AWR prior from making the KL, and the loss, huge."""
    utd: int = 5
    """Critic updates per actor update; ``update`` expects batches (utd, B, ...)."""
    batch_size: int = 256
    """Minibatch size B of each critic step."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the critic ensemble."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak rate of the target critics."""

    def __post_init__(self):
        object.__setattr__(self, "token_dims", tuple(int(d) for d in self.token_dims))
        checks = [
            ("token_dims", len(self.token_dims) >= 1 and min(self.token_dims) >= 1, "a non-empty tuple of widths >= 1"),
            ("chunk_len", self.chunk_len >= 1, ">= 1"),
            ("act_dim", self.act_dim >= 1, ">= 1"),
            ("d_model", self.d_model >= 1 and self.d_model % self.num_heads == 0, "a positive multiple of num_heads"),
            ("num_heads", self.num_heads >= 1, ">= 1"),
            ("ff_dim", self.ff_dim >= 1, ">= 1"),
            ("num_critics", self.num_critics >= 1, ">= 1"),
            ("critics_sampled", 1 <= self.critics_sampled <= self.num_critics, "in [1, num_critics]"),
            ("kl_alpha", self.kl_alpha >= 0, ">= 0"),
            ("prior_log_std_min", self.prior_log_std_min is None or math.isfinite(self.prior_log_std_min),
             "None or a finite number"),
            ("utd", self.utd >= 1, ">= 1"),
            ("batch_size", self.batch_size >= 1, ">= 1"),
            ("tau", 0.0 < self.tau <= 1.0, "in (0, 1]"),
            ("gamma", 0.0 <= self.gamma <= 1.0, "in [0, 1]"),
        ]
        nets.check_config(self, checks)

    @property
    def obs_dim(self) -> int:
        return sum(self.token_dims)

    @property
    def flat_act_dim(self) -> int:
        return self.chunk_len * self.act_dim


_dense_init = nn.initializers.xavier_uniform()


class InputTokens(nn.Module):
    """Flat observation (B, sum(token_dims)) -> tokens (B, T, d_model): per-token Dense + type embedding."""

    token_dims: Sequence[int]
    d_model: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        if obs.shape[-1] != sum(self.token_dims):
            raise ValueError(f"obs: found last axis {obs.shape[-1]}, expected sum(token_dims) = {sum(self.token_dims)}")
        parts, start = [], 0
        for i, d in enumerate(self.token_dims):
            parts.append(nn.Dense(self.d_model, kernel_init=_dense_init, name=f"proj_{i}")(obs[..., start:start + d]))
            start += d
        tokens = jnp.stack(parts, axis=-2)
        kind = self.param("type_embedding", nn.initializers.normal(0.02), (len(self.token_dims), self.d_model))
        return tokens + kind


class FeedForward(nn.Module):
    d_model: int
    ff_dim: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.relu(nn.Dense(self.ff_dim, kernel_init=_dense_init, name="in")(x))
        return nn.Dense(self.d_model, kernel_init=_dense_init, name="out")(x)


def _norm(layer_norm: bool, name: str):
    return nn.LayerNorm(name=name) if layer_norm else (lambda x: x)


def _attention(num_heads: int, d_model: int, name: str) -> nn.MultiHeadDotProductAttention:
    return nn.MultiHeadDotProductAttention(num_heads=num_heads, qkv_features=d_model, out_features=d_model,
                                           kernel_init=_dense_init, name=name)


class DecoderLayer(nn.Module):
    """x (B, Q, d) attends to itself, then to memory (B, T, d), then a feed-forward block; residual each."""

    d_model: int
    num_heads: int
    ff_dim: int
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x: jax.Array, memory: jax.Array) -> jax.Array:
        h = _norm(self.layer_norm, "norm_self")(x)
        x = x + _attention(self.num_heads, self.d_model, "self_attn")(h, h)
        h = _norm(self.layer_norm, "norm_cross")(x)
        x = x + _attention(self.num_heads, self.d_model, "cross_attn")(h, memory)
        h = _norm(self.layer_norm, "norm_ff")(x)
        return x + FeedForward(self.d_model, self.ff_dim, name="ff")(h)


class EncoderLayer(nn.Module):
    """Pre-norm transformer encoder layer over x (B, T, d)."""

    d_model: int
    num_heads: int
    ff_dim: int
    layer_norm: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h = _norm(self.layer_norm, "norm_self")(x)
        x = x + _attention(self.num_heads, self.d_model, "self_attn")(h, h)
        h = _norm(self.layer_norm, "norm_ff")(x)
        return x + FeedForward(self.d_model, self.ff_dim, name="ff")(h)


class ChunkedPolicy(nn.Module):
    """obs (B, O) -> (mean, log_std), each (B, H * A) in pre-tanh units; log-std clipped to [-5, 2].

    The deterministic chunk is tanh(mean) reshaped to (B, H, A) (``deterministic_chunks``).
    """

    cfg: ChunkedConfig
    """Its sizes: token_dims, chunk_len, act_dim, d_model, num_heads, ff_dim."""

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        c = self.cfg
        memory = InputTokens(c.token_dims, c.d_model, name="inputs")(obs)
        queries = self.param("queries", nn.initializers.normal(0.02), (c.chunk_len, c.d_model))
        x = jnp.broadcast_to(queries, obs.shape[:-1] + queries.shape)
        x = DecoderLayer(c.d_model, c.num_heads, c.ff_dim, layer_norm=False, name="decoder")(x, memory)
        mean = nn.Dense(c.act_dim, kernel_init=_dense_init, name="mean")(x)
        log_std = nn.Dense(c.act_dim, kernel_init=_dense_init, name="log_std")(x)
        flat = obs.shape[:-1] + (c.flat_act_dim,)
        return mean.reshape(flat), jnp.clip(log_std, nets.LOG_STD_MIN, nets.LOG_STD_MAX).reshape(flat)


class ChunkCritic(nn.Module):
    """Q(s, chunk): obs (B, O), flat chunk (B, H * A) -> (B,). LayerNorm (pre-norm + final)."""

    cfg: ChunkedConfig
    """Its sizes: token_dims, chunk_len, act_dim, d_model, num_heads, ff_dim."""

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        c, batch = self.cfg, obs.shape[:-1]
        inputs = InputTokens(c.token_dims, c.d_model, name="inputs")(obs)
        chunk = action.reshape(batch + (c.chunk_len, c.act_dim))
        steps = nn.Dense(c.d_model, kernel_init=_dense_init, name="action_proj")(chunk)
        steps = steps + self.param("action_position", nn.initializers.normal(0.02), (c.chunk_len, c.d_model))
        readout = self.param("readout", nn.initializers.normal(0.02), (1, c.d_model))
        x = jnp.concatenate([inputs, steps, jnp.broadcast_to(readout, batch + readout.shape)], axis=-2)
        x = EncoderLayer(c.d_model, c.num_heads, c.ff_dim, layer_norm=True, name="encoder")(x)
        x = nn.LayerNorm(name="norm_out")(x[..., -1, :])
        return nn.Dense(1, kernel_init=_dense_init, name="head")(x)[..., 0]


class ChunkCriticEnsemble(nn.Module):
    """``num_members`` ChunkCritics vmapped: obs (B, O), action (B, H * A) -> Q (num_members, B).

    Every parameter leaf has a leading member axis under ``params['members']`` (``subsample_members``).
    """

    cfg: ChunkedConfig
    """Each member's sizes."""
    num_members: int

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        members = nn.vmap(ChunkCritic, variable_axes={"params": 0}, split_rngs={"params": True},
                          in_axes=None, out_axes=0, axis_size=self.num_members)
        return members(self.cfg, name="members")(obs, action)


def policy_module(cfg: ChunkedConfig) -> ChunkedPolicy:
    return ChunkedPolicy(cfg)


def critic_module(cfg: ChunkedConfig, num_members: int) -> ChunkCriticEnsemble:
    return ChunkCriticEnsemble(cfg, num_members)


def count_params(tree) -> int:
    """Number of scalars in a parameter tree (works on ``jax.eval_shape`` outputs)."""
    return sum(int(x.size) for x in jax.tree_util.tree_leaves(tree))


def chunk_log_prob(mean: jax.Array, log_std: jax.Array, chunk: jax.Array) -> jax.Array:
    """log pi(chunk) for chunks (B, H, A) (or flat (B, H * A)) under the flat tanh-Gaussian; (B,) nats."""
    return nets.tanh_gaussian_log_prob(mean, log_std, chunk.reshape(mean.shape))


def deterministic_chunks(cfg: ChunkedConfig, actor_params, obs: jax.Array) -> jax.Array:
    """Rollout chunks (B, H, A) = tanh(mean(obs)): no action sampling at rollout (paper §8)."""
    mean, _ = policy_module(cfg).apply({"params": actor_params}, obs)
    return jnp.tanh(mean).reshape(obs.shape[:-1] + (cfg.chunk_len, cfg.act_dim))


@functools.partial(jax.jit, static_argnums=(0, 4))
def ensembled_actions(cfg: ChunkedConfig, actor_params, ens: chunking.EnsembleState, obs: jax.Array,
                      m: float) -> tuple[chunking.EnsembleState, jax.Array, jax.Array]:
    """One rollout step for N envs: predict chunks for obs (N, O), add them to the temporal ensemble,
    return (new ensemble state, executed actions (N, A), chunks (N, H, A) to store as the transitions'
    actions). m: the task's ensembling rate (0.1 / 0.01)."""
    chunks = deterministic_chunks(cfg, actor_params, obs)
    ens = chunking.ensemble_add(ens, chunks)
    return ens, chunking.ensemble_action(ens, m), chunks
