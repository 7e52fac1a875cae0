"""Action-chunked transformer policy, transformer critic ensemble and KL-regularised SAC (REFERENCE.md §8).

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
  a readout token]; Q is read from the readout token. ``ChunkCriticEnsemble`` vmaps 5 members; targets
  use the minimum of 2 sampled target members.
- SAC with a KL toward the frozen pre-trained policy instead of the entropy bonus: the actor minimises
  alpha KL(pi || pi_prior)(s) - Q(s, a ~ pi); the critic target is
  r + gamma (1 - d) (min_k Q_target(s', a' ~ pi) - alpha KL(pi || pi_prior)(s')). ``update`` runs
  ``utd`` (5) critic steps as one ``lax.scan`` then one actor step. Transitions are one env step with
  the chunk predicted at that step as the action.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Sequence

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import optax
from flax.training.train_state import TrainState

from rewind_jax.rl import chunking
from rewind_jax.rl import networks as nets
from rewind_jax.rl.replay import ROW_KEYS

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

    token_dims: Sequence[int] = (384, 768, 768, 12)
    chunk_len: int = 60
    act_dim: int = 12
    d_model: int = 256
    num_heads: int = 8
    ff_dim: int = 1024

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        memory = InputTokens(self.token_dims, self.d_model, name="inputs")(obs)
        queries = self.param("queries", nn.initializers.normal(0.02), (self.chunk_len, self.d_model))
        x = jnp.broadcast_to(queries, obs.shape[:-1] + queries.shape)
        x = DecoderLayer(self.d_model, self.num_heads, self.ff_dim, layer_norm=False, name="decoder")(x, memory)
        mean = nn.Dense(self.act_dim, kernel_init=_dense_init, name="mean")(x)
        log_std = nn.Dense(self.act_dim, kernel_init=_dense_init, name="log_std")(x)
        flat = obs.shape[:-1] + (self.chunk_len * self.act_dim,)
        return mean.reshape(flat), jnp.clip(log_std, nets.LOG_STD_MIN, nets.LOG_STD_MAX).reshape(flat)


class ChunkCritic(nn.Module):
    """Q(s, chunk): obs (B, O), flat chunk (B, H * A) -> (B,). LayerNorm (pre-norm + final)."""

    token_dims: Sequence[int] = (384, 768, 768, 12)
    chunk_len: int = 60
    act_dim: int = 12
    d_model: int = 256
    num_heads: int = 8
    ff_dim: int = 1024

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        batch = obs.shape[:-1]
        inputs = InputTokens(self.token_dims, self.d_model, name="inputs")(obs)
        chunk = action.reshape(batch + (self.chunk_len, self.act_dim))
        steps = nn.Dense(self.d_model, kernel_init=_dense_init, name="action_proj")(chunk)
        steps = steps + self.param("action_position", nn.initializers.normal(0.02), (self.chunk_len, self.d_model))
        readout = self.param("readout", nn.initializers.normal(0.02), (1, self.d_model))
        x = jnp.concatenate([inputs, steps, jnp.broadcast_to(readout, batch + readout.shape)], axis=-2)
        x = EncoderLayer(self.d_model, self.num_heads, self.ff_dim, layer_norm=True, name="encoder")(x)
        x = nn.LayerNorm(name="norm_out")(x[..., -1, :])
        return nn.Dense(1, kernel_init=_dense_init, name="head")(x)[..., 0]


class ChunkCriticEnsemble(nn.Module):
    """``num_members`` ChunkCritics vmapped: obs (B, O), action (B, H * A) -> Q (num_members, B).

    Every parameter leaf has a leading member axis under ``params['members']`` (``subsample_members``).
    """

    num_members: int = 5
    token_dims: Sequence[int] = (384, 768, 768, 12)
    chunk_len: int = 60
    act_dim: int = 12
    d_model: int = 256
    num_heads: int = 8
    ff_dim: int = 1024

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        members = nn.vmap(ChunkCritic, variable_axes={"params": 0}, split_rngs={"params": True},
                          in_axes=None, out_axes=0, axis_size=self.num_members)
        return members(self.token_dims, self.chunk_len, self.act_dim, self.d_model, self.num_heads, self.ff_dim,
                       name="members")(obs, action)


def policy_module(cfg: ChunkedConfig) -> ChunkedPolicy:
    return ChunkedPolicy(cfg.token_dims, cfg.chunk_len, cfg.act_dim, cfg.d_model, cfg.num_heads, cfg.ff_dim)


def critic_module(cfg: ChunkedConfig, num_members: int) -> ChunkCriticEnsemble:
    return ChunkCriticEnsemble(num_members, cfg.token_dims, cfg.chunk_len, cfg.act_dim, cfg.d_model,
                               cfg.num_heads, cfg.ff_dim)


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


class ChunkedSACState(flax.struct.PyTreeNode):
    """Everything the KL-regularised SAC trains, plus the frozen pre-trained prior policy."""

    actor: TrainState
    critic: TrainState
    target_critic_params: Any
    prior_actor_params: Any
    kl_alpha: jax.Array  # () float32; the per-task KL weight, traced so alpha 10 and 20 share one compile
    step: jax.Array
    config: ChunkedConfig = flax.struct.field(pytree_node=False)


@functools.lru_cache(maxsize=16)
def _static_parts(cfg: ChunkedConfig):
    # the same module / optimizer objects for equal configs: they are TrainState metadata, so fresh ones
    # for every ``create`` would recompile ``update`` for every new state
    return policy_module(cfg), critic_module(cfg, cfg.num_critics), optax.adam(cfg.actor_lr), optax.adam(cfg.critic_lr)


@functools.lru_cache(maxsize=8)
def _init_params(token_dims, chunk_len, act_dim, d_model, num_heads, ff_dim, num_critics):
    # one compiled init per architecture (eager init of the vmapped transformer is slow op by op)
    cfg = ChunkedConfig(token_dims=token_dims, chunk_len=chunk_len, act_dim=act_dim, d_model=d_model,
                        num_heads=num_heads, ff_dim=ff_dim, num_critics=num_critics,
                        critics_sampled=min(2, num_critics))

    def init(k_actor, k_critic, obs, act):
        return (policy_module(cfg).init(k_actor, obs)["params"],
                critic_module(cfg, num_critics).init(k_critic, obs, act)["params"])

    return jax.jit(init)


def create(key: jax.Array, cfg: ChunkedConfig = ChunkedConfig(), actor_params=None, critic_params=None,
           target_critic_params=None) -> ChunkedSACState:
    """State for online fine-tuning. The prior is a frozen copy of the initial actor (the pre-trained one
    when ``actor_params`` is given, e.g. from IQL+AWR); target critics default to a copy of the critics."""
    k_actor, k_critic = jax.random.split(key)
    obs = jnp.zeros((1, cfg.obs_dim), jnp.float32)
    act = jnp.zeros((1, cfg.flat_act_dim), jnp.float32)
    actor, critic, actor_tx, critic_tx = _static_parts(cfg)
    a_params, c_params = _init_params(cfg.token_dims, cfg.chunk_len, cfg.act_dim, cfg.d_model, cfg.num_heads,
                                      cfg.ff_dim, cfg.num_critics)(k_actor, k_critic, obs, act)
    a_params, c_params, target = nets.warm_start(
        a_params, c_params, actor_params, critic_params, target_critic_params,
        hint="(token_dims, chunk_len, act_dim, d_model, ff_dim and num_critics must match)")
    return ChunkedSACState(
        # int32 steps from the start: a Python-int step would compile ``update`` a second time
        actor=nets.new_train_state(actor.apply, a_params, actor_tx),
        critic=nets.new_train_state(critic.apply, c_params, critic_tx),
        target_critic_params=target,
        prior_actor_params=nets.copy_tree(a_params),
        kl_alpha=jnp.asarray(cfg.kl_alpha, jnp.float32),
        step=jnp.zeros((), jnp.int32),
        config=cfg,
    )


def kl_to_prior(state: ChunkedSACState, actor_params, obs: jax.Array) -> jax.Array:
    """KL(pi || pi_prior)(obs), (B,) nats, over the whole flattened chunk."""
    mean, log_std = state.actor.apply_fn({"params": actor_params}, obs)
    p_mean, p_log_std = state.actor.apply_fn({"params": state.prior_actor_params}, obs)
    return nets.prior_kl(mean, log_std, p_mean, p_log_std, state.config.prior_log_std_min)


def critic_target(state: ChunkedSACState, key: jax.Array, batch: dict) -> tuple[jax.Array, jax.Array]:
    """(target (B,), KL(s') (B,)): r + gamma (1 - d) (min of k sampled target Qs at a' ~ pi - alpha KL(s'))."""
    cfg = state.config
    next_obs = batch["next_obs"]
    next_q, mean, log_std, _ = nets.sampled_target_q(
        key, state.actor, state.target_critic_params, critic_module(cfg, cfg.critics_sampled), cfg.num_critics,
        cfg.critics_sampled, next_obs)
    p_mean, p_log_std = state.actor.apply_fn({"params": state.prior_actor_params}, next_obs)
    kl = nets.prior_kl(mean, log_std, p_mean, p_log_std, cfg.prior_log_std_min)
    if cfg.backup_kl:
        next_q = next_q - state.kl_alpha * kl
    target = batch["rewards"] + cfg.gamma * (1.0 - batch["dones"]) * next_q
    return jax.lax.stop_gradient(target), kl


def _critic_step(state: ChunkedSACState, key: jax.Array, batch: dict) -> tuple[ChunkedSACState, dict]:
    target, kl_next = critic_target(state, key, batch)

    critic, new_target, loss, q = nets.td_regression(state.critic, state.target_critic_params, batch["obs"],
                                                     batch["actions"], target, state.config.tau)
    metrics = {"critic_loss": loss, "q_mean": q.mean(), "target_kl": kl_next.mean()}
    return state.replace(critic=critic, target_critic_params=new_target), metrics


def _actor_step(state: ChunkedSACState, key: jax.Array, batch: dict) -> tuple[ChunkedSACState, dict]:
    cfg = state.config
    obs = batch["obs"]
    prior = state.actor.apply_fn({"params": state.prior_actor_params}, obs)

    def loss_fn(params):
        mean, log_std = state.actor.apply_fn({"params": params}, obs)
        a, _ = nets.sample_tanh_gaussian(key, mean, log_std)
        q = state.critic.apply_fn({"params": state.critic.params}, obs, a).mean(axis=0)
        kl = nets.prior_kl(mean, log_std, *prior, cfg.prior_log_std_min)
        return (state.kl_alpha * kl - q).mean(), (q, kl)

    (loss, (q, kl)), g = jax.value_and_grad(loss_fn, has_aux=True)(state.actor.params)
    metrics = {"actor_loss": loss, "actor_q": q.mean(), "kl_to_prior": kl.mean()}
    return state.replace(actor=state.actor.apply_gradients(grads=g)), metrics


def _update(state: ChunkedSACState, key: jax.Array, batches: dict) -> tuple[ChunkedSACState, dict]:
    k_critic, k_actor = jax.random.split(key)
    state, cm = jax.lax.scan(lambda s, xs: _critic_step(s, *xs), state,
                             (jax.random.split(k_critic, state.config.utd), batches))
    state, am = _actor_step(state, k_actor, jax.tree_util.tree_map(lambda x: x[-1], batches))
    return state.replace(step=state.step + 1), {k: v.mean() for k, v in cm.items()} | am


_update_jit = jax.jit(_update, donate_argnums=0)


def update(state: ChunkedSACState, key: jax.Array, batches: dict) -> tuple[ChunkedSACState, dict]:
    """``utd`` critic steps (one lax.scan; Polyak after each), then one actor step on the last minibatch.

    batches: ROW_KEYS with leading axes (utd, B): obs (utd, B, O), actions (utd, B, H * A), rewards,
    dones (utd, B), next_obs (utd, B, O) (e.g. ``replay.sample_by_outcome`` of utd * B rows, reshaped with
    ``sac.as_utd_batches``). Jitted; ``state`` is donated. Metrics are scalars.
    """
    cfg = state.config
    missing = [k for k in ROW_KEYS if k not in batches]
    if missing:
        raise ValueError(f"batches: missing keys {missing}, expected {list(ROW_KEYS)}")
    want = {"obs": (cfg.utd, None, cfg.obs_dim), "actions": (cfg.utd, None, cfg.flat_act_dim),
            "next_obs": (cfg.utd, None, cfg.obs_dim), "rewards": (cfg.utd, None), "dones": (cfg.utd, None)}
    for k, shape in want.items():
        got = tuple(batches[k].shape)
        if len(got) != len(shape) or any(s is not None and s != g for s, g in zip(shape, got)):
            raise ValueError(f"batches[{k!r}]: found shape {got}, expected {tuple('B' if s is None else s for s in shape)}")
    return _update_jit(state, key, {k: batches[k] for k in ROW_KEYS})
