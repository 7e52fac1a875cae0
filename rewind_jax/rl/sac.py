"""Soft actor-critic for online fine-tuning (REFERENCE.md §7), warm-startable from IQL.

One ``update`` (the shape of rlpd / wsrl ``update_high_utd``): ``utd`` critic steps as one ``lax.scan``
over minibatches (each followed by Polyak averaging of the targets), then one actor step and one
temperature step on the last minibatch. Critic targets use the min over k sampled target members; the
entropy term is left out of the target unless ``backup_entropy``. With ``kl_alpha`` set, the entropy
bonus is replaced by a KL penalty toward a frozen prior policy (paper §8): the actor maximises
Q - alpha KL(pi || pi_prior), and the critic target subtracts alpha KL at s' (``backup_kl``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Sequence

import flax.struct
import jax
import jax.numpy as jnp
from flax.training.train_state import TrainState

from rewind_jax.rl import networks as nets
from rewind_jax.rl.replay import ROW_KEYS


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """SAC hyper-parameters (defaults: the paper, REFERENCE.md §7)."""

    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the critic ensemble."""
    temperature_lr: float = 3e-4
    """Adam learning rate of log(temperature)."""
    init_temperature: float = 1.0
    """Initial entropy temperature."""
    target_entropy: float | None = None
    """Target entropy of the learned temperature, in nats; None = -act_dim."""
    backup_entropy: bool = False
    """Subtract temperature * log pi(a'|s') in the critic target (the paper removes it)."""
    num_critics: int = 10
    """Critic ensemble size N."""
    critics_sampled: int = 2
    """Target members k drawn without replacement per critic step; the target uses their minimum."""
    hidden_dims: Sequence[int] = (768, 512, 256)
    """Hidden widths of actor and critics (must match the offline networks to warm-start)."""
    activation: str = "relu"
    """Hidden activation (see networks.ACTIVATIONS)."""
    actor_layer_norm: bool = True
    """LayerNorm in the policy."""
    critic_layer_norm: bool = True
    """LayerNorm in the critics."""
    utd: int = 4
    """Critic updates per actor update (= per env step); ``update`` expects batches (utd, B, ...)."""
    batch_size: int = 256
    """Minibatch size B of each critic step."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak rate of the target critics."""
    compute_dtype: str = "float32"
    """Matmul dtype of actor and critics ("float32" or "bfloat16"); parameters and losses stay float32."""
    kl_alpha: float | None = None
    """If set, regularise toward the prior (pre-trained) policy with weight alpha instead of the entropy
    bonus (paper §8: alpha 10 or 20); the temperature is then not used or learned."""
    backup_kl: bool = True
    """With ``kl_alpha``: subtract alpha * KL(pi || pi_prior)(s') in the critic target, as in the paper."""
    prior_log_std_min: float | None = None
    """With ``kl_alpha``: floor on the prior's log-std inside the KL (None = none, the paper); e.g. -2.0
    keeps a near-deterministic AWR prior from making the KL, and the loss, huge."""
    fused_optimizer: bool = True
    """Adam over each network's parameters raveled into one vector (same numbers, fewer GPU kernels:
    403 vs 354 UTD-4 updates/s on an H200, bench/results/h200/sac_update*.json)."""
    critic_broadcast_inputs: bool = True
    """Critic ensemble matmuls batched over members (see networks.CriticEnsemble.broadcast_inputs; the
    same function, to float rounding, and parameters either way)."""

    def __post_init__(self):
        object.__setattr__(self, "hidden_dims", tuple(int(h) for h in self.hidden_dims))
        checks = [
            ("tau", 0.0 < self.tau <= 1.0, "in (0, 1]"),
            ("gamma", 0.0 <= self.gamma <= 1.0, "in [0, 1]"),
            ("utd", self.utd >= 1, ">= 1"),
            ("batch_size", self.batch_size >= 1, ">= 1"),
            ("num_critics", self.num_critics >= 1, ">= 1"),
            ("critics_sampled", 1 <= self.critics_sampled <= self.num_critics, "in [1, num_critics]"),
            ("init_temperature", self.init_temperature > 0, "> 0"),
            ("kl_alpha", self.kl_alpha is None or self.kl_alpha >= 0, "None or >= 0"),
            ("prior_log_std_min", self.prior_log_std_min is None or math.isfinite(self.prior_log_std_min),
             "None or a finite number"),
        ]
        nets.check_config(self, checks)
        nets.activation_fn(self.activation)
        nets.compute_dtype(self.compute_dtype)


class SACState(flax.struct.PyTreeNode):
    """Everything SAC trains; one TrainState (params + own optimizer state) per network."""

    actor: TrainState
    critic: TrainState
    temperature: TrainState
    target_critic_params: Any
    prior_actor_params: Any  # frozen pre-trained actor for the KL option; None without it
    step: jax.Array
    config: SACConfig = flax.struct.field(pytree_node=False)


def _temperature_apply(variables) -> jax.Array:
    return jnp.exp(variables["params"]["log_temperature"])


@functools.lru_cache(maxsize=None)
def actor_module(cfg: SACConfig, act_dim: int) -> nets.TanhGaussianPolicy:
    return nets.TanhGaussianPolicy(act_dim, cfg.hidden_dims, cfg.activation, cfg.actor_layer_norm, dtype=cfg.compute_dtype)


@functools.lru_cache(maxsize=None)
def critic_module(cfg: SACConfig, num_members: int) -> nets.CriticEnsemble:
    return nets.CriticEnsemble(num_members, cfg.hidden_dims, cfg.activation, cfg.critic_layer_norm, dtype=cfg.compute_dtype,
                               broadcast_inputs=cfg.critic_broadcast_inputs)


def create(
    key: jax.Array,
    obs_dim: int,
    act_dim: int,
    cfg: SACConfig = SACConfig(),
    actor_params=None,
    critic_params=None,
    target_critic_params=None,
) -> SACState:
    """SAC state; optionally warm-started from pre-trained (IQL) actor / critic / target-critic params.

    The trees must match this config's networks exactly (an IQL state's ``actor.params`` and
    ``critic.params`` do when hidden dims, LayerNorm flags and num_critics agree). The target critics
    default to a copy of the critics. With ``kl_alpha``, the prior is a frozen copy of the initial actor.
    """
    for name, v in (("obs_dim", obs_dim), ("act_dim", act_dim)):
        if int(v) < 1:
            raise ValueError(f"{name}: found {v}, expected >= 1")
    k_actor, k_critic = jax.random.split(key)
    obs = jnp.zeros((1, obs_dim), jnp.float32)
    act = jnp.zeros((1, act_dim), jnp.float32)
    actor, critic = actor_module(cfg, act_dim), critic_module(cfg, cfg.num_critics)
    fresh_actor, fresh_critic, target = nets.warm_start(
        actor.init(k_actor, obs)["params"], critic.init(k_critic, obs, act)["params"], actor_params, critic_params,
        target_critic_params, hint="(hidden_dims, layer_norm, num_critics, obs_dim and act_dim must match the "
                                   "offline networks)")
    temp = {"log_temperature": jnp.log(jnp.asarray(cfg.init_temperature, jnp.float32))}
    return SACState(
        actor=nets.new_train_state(actor.apply, fresh_actor, nets.cached_adam(cfg.actor_lr, fused=cfg.fused_optimizer)),
        critic=nets.new_train_state(critic.apply, fresh_critic, nets.cached_adam(cfg.critic_lr, fused=cfg.fused_optimizer)),
        temperature=nets.new_train_state(_temperature_apply, temp, nets.cached_adam(cfg.temperature_lr)),
        target_critic_params=target,
        prior_actor_params=nets.copy_tree(fresh_actor) if cfg.kl_alpha is not None else None,
        step=jnp.zeros((), jnp.int32),
        config=cfg,
    )


def _critic_step(state: SACState, key: jax.Array, batch: dict) -> tuple[SACState, dict]:
    cfg = state.config
    next_obs = batch["next_obs"]
    next_q, mean, log_std, next_logp = nets.sampled_target_q(
        key, state.actor, state.target_critic_params, critic_module(cfg, cfg.critics_sampled), cfg.num_critics,
        cfg.critics_sampled, next_obs)
    if cfg.kl_alpha is not None:
        if cfg.backup_kl:
            p_mean, p_log_std = state.actor.apply_fn({"params": state.prior_actor_params}, next_obs)
            next_q = next_q - cfg.kl_alpha * nets.prior_kl(mean, log_std, p_mean, p_log_std, cfg.prior_log_std_min)
    elif cfg.backup_entropy:
        next_q = next_q - state.temperature.apply_fn({"params": state.temperature.params}) * next_logp
    discount = batch["discounts"] if "discounts" in batch else cfg.gamma  # gamma^h for h-step action chunks
    target = jax.lax.stop_gradient(batch["rewards"] + discount * (1.0 - batch["dones"]) * next_q)

    critic, new_target, loss, q = nets.td_regression(state.critic, state.target_critic_params, batch["obs"],
                                                     batch["actions"], target, cfg.tau)
    return state.replace(critic=critic, target_critic_params=new_target), {"critic_loss": loss, "q_mean": q.mean()}


def _actor_step(state: SACState, key: jax.Array, batch: dict) -> tuple[SACState, dict]:
    cfg = state.config
    obs = batch["obs"]
    act_dim = batch["actions"].shape[-1]
    temp = state.temperature.apply_fn({"params": state.temperature.params})
    prior = (
        state.actor.apply_fn({"params": state.prior_actor_params}, obs) if cfg.kl_alpha is not None else None
    )

    def loss_fn(params):
        mean, log_std = state.actor.apply_fn({"params": params}, obs)
        a, logp = nets.sample_tanh_gaussian(key, mean, log_std)
        q = state.critic.apply_fn({"params": state.critic.params}, obs, a).mean(axis=0)
        if cfg.kl_alpha is not None:
            kl = nets.prior_kl(mean, log_std, *prior, cfg.prior_log_std_min)
            return (cfg.kl_alpha * kl - q).mean(), (logp, kl)
        return (temp * logp - q).mean(), (logp, jnp.zeros_like(logp))

    (actor_loss, (logp, kl)), g = jax.value_and_grad(loss_fn, has_aux=True)(state.actor.params)
    actor = state.actor.apply_gradients(grads=g)
    entropy = -logp.mean()
    metrics = {"actor_loss": actor_loss, "entropy": entropy, "temperature": temp, "kl_to_prior": kl.mean()}
    if cfg.kl_alpha is not None:
        return state.replace(actor=actor), metrics

    target_entropy = -float(act_dim) if cfg.target_entropy is None else cfg.target_entropy

    def temp_loss_fn(params):
        t = state.temperature.apply_fn({"params": params})
        return t * jax.lax.stop_gradient(entropy - target_entropy)

    temp_loss, g = jax.value_and_grad(temp_loss_fn)(state.temperature.params)
    metrics["temperature_loss"] = temp_loss
    return state.replace(actor=actor, temperature=state.temperature.apply_gradients(grads=g)), metrics


def _update(state: SACState, key: jax.Array, batches: dict) -> tuple[SACState, dict]:
    cfg = state.config
    k_critic, k_actor = jax.random.split(key)
    state, cm = jax.lax.scan(
        lambda s, xs: _critic_step(s, xs[0], xs[1]), state, (jax.random.split(k_critic, cfg.utd), batches)
    )
    last = jax.tree_util.tree_map(lambda x: x[-1], batches)
    state, am = _actor_step(state, k_actor, last)
    metrics = {k: v.mean() for k, v in cm.items()} | am
    return state.replace(step=state.step + 1), metrics


_update_jit = jax.jit(_update, donate_argnums=0)


def update(state: SACState, key: jax.Array, batches: dict) -> tuple[SACState, dict]:
    """One high-UTD update: ``utd`` critic steps (lax.scan), then one actor and temperature step.

    batches: dict of ROW_KEYS with leading axes (utd, B) (e.g. a replay sample of utd * B rows reshaped),
    optionally 'discounts' (utd, B): the factor on the next-state value per row (gamma^h for an action
    chunk that covered h env steps); without it the factor is ``gamma``. Jitted; ``state`` is donated.
    Metrics are scalars (critic ones averaged over the utd steps).
    """
    cfg = state.config
    missing = [k for k in ROW_KEYS if k not in batches]
    if missing:
        raise ValueError(f"batches: missing keys {missing}, expected {list(ROW_KEYS)}")
    if batches["rewards"].ndim != 2 or batches["rewards"].shape[0] != cfg.utd:
        raise ValueError(
            f"batches['rewards']: found shape {tuple(batches['rewards'].shape)}, expected (utd={cfg.utd}, B)"
        )
    if "discounts" in batches and tuple(batches["discounts"].shape) != tuple(batches["rewards"].shape):
        raise ValueError(f"batches['discounts']: found shape {tuple(batches['discounts'].shape)}, expected "
                         f"{tuple(batches['rewards'].shape)} (as 'rewards')")
    return _update_jit(state, key, {k: batches[k] for k in ROW_KEYS + ("discounts",) if k in batches})


def as_utd_batches(rows: dict, utd: int) -> dict:
    """Reshape a flat sample of utd * B rows (e.g. ``replay.sample(buf, key, utd * B)``) to (utd, B, ...)."""
    return {k: v.reshape((utd, -1) + v.shape[1:]) for k, v in rows.items()}


sample_actions = nets.sample_actions
deterministic_actions = nets.deterministic_actions
