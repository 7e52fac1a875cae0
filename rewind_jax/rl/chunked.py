"""KL-regularised SAC for the action-chunked policy (REFERENCE.md §8); the networks are in
``rl/chunked_networks.py`` (their names are re-exported here, the module's old home).

SAC with a KL toward the frozen pre-trained policy instead of the entropy bonus: the actor minimises
alpha KL(pi || pi_prior)(s) - Q(s, a ~ pi); the critic target is
r + gamma (1 - d) (min_k Q_target(s', a' ~ pi) - alpha KL(pi || pi_prior)(s')), with the minimum over 2
sampled target members of the 5. ``update`` runs ``utd`` (5) critic steps as one ``lax.scan`` then one
actor step. Transitions are one env step with the chunk predicted at that step as the action.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax
from flax.training.train_state import TrainState

from rewind_jax.rl import networks as nets
from rewind_jax.rl.chunked_networks import (DEFAULT_KL_ALPHA, GRASP_KL_ALPHA, ChunkCritic,  # noqa: F401
                                            ChunkCriticEnsemble, ChunkedConfig, ChunkedPolicy, DecoderLayer,
                                            EncoderLayer, FeedForward, InputTokens, chunk_log_prob, count_params,
                                            critic_module, deterministic_chunks, ensembled_actions, kl_alpha_for,
                                            policy_module)
from rewind_jax.rl.replay import ROW_KEYS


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
