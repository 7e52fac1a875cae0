"""Implicit Q-Learning (Kostrikov, Nair & Levine, ICLR 2022) with a critic ensemble, on device.

One update, in the reference order:
1. value: expectile regression of V(s) toward min over k sampled TARGET critics Q'(s, a);
2. actor: advantage-weighted regression, weights exp(temperature * (Q'(s, a) - V_new(s))) clipped at
   ``weight_clip``, maximising the weighted log-likelihood of dataset actions;
3. critics: every member regresses to r + gamma * (1 - done) * V_new(s');
4. Polyak averaging of the target critics.

``update_n`` samples minibatches from a device-resident dataset inside one ``lax.scan`` of n updates.
Datasets are dicts: obs (N, O), actions (N, A) in [-1, 1], rewards (N,), next_obs (N, O), dones (N,)
float32 (1.0 where s' is terminal), and optionally discounts (N,) float32: the per-transition factor
on V(s') in the TD target (gamma^h for an action chunk that covered h env steps; see
rl/chunking.chunk_transitions). Without it the factor is ``gamma``.
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from typing import Any, Literal, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import optax
from flax.training.train_state import TrainState
from jax.sharding import Mesh

from rewind_jax import parallel
from rewind_jax.rl import networks as nets

MergedPasses = Literal["auto", "none", "actor", "actor+targets"]
MERGED_PASSES = typing.get_args(MergedPasses)
AUTO_MERGED_PASSES_GPU = "none"
"""What merged_passes='auto' means on a GPU: "none" until the merged passes have been timed on one
(bench/iql.py --variants fused+unroll4,fused+unroll4+mergedactor,fused+unroll4+merged)."""
DATA_KEYS = ("obs", "actions", "rewards", "next_obs", "dones")
OPTIONAL_KEYS = ("discounts",)


@dataclasses.dataclass(frozen=True)
class IQLConfig:
    """IQL hyper-parameters (defaults: the paper where it says, the release otherwise; REFERENCE.md §6)."""

    expectile: float = 0.7
    """Expectile tau of the value regression (0.5 = mean squared error, -> 1 = max over dataset actions)."""
    temperature: float = 1.0
    """AWR inverse temperature beta: actor weights are exp(beta * (Q - V))."""
    weight_clip: float = 100.0
    """Upper clip of the AWR weights."""
    tau: float = 0.005
    """Polyak rate of the target critics (target <- tau * online + (1 - tau) * target)."""
    gamma: float = 0.99
    """Discount factor."""
    lr: float = 1e-3
    """Adam learning rate of actor, critics and value (paper 1e-3; the release used 1e-4)."""
    actor_cosine_decay_steps: int | None = None
    """If set, the actor's learning rate decays to 0 over this many steps by a cosine, as in Kostrikov's
    code; None keeps it constant (the paper states only the rate)."""
    batch_size: int = 256
    """Minibatch size of ``update_n``."""
    num_critics: int = 10
    """Critic ensemble size N."""
    critics_sampled: int = 2
    """Members k drawn without replacement each step; value and actor targets use their minimum."""
    hidden_dims: Sequence[int] = (768, 512, 256)
    """Hidden widths of every MLP (actor, critics, value)."""
    activation: str = "relu"
    """Hidden activation (see networks.ACTIVATIONS)."""
    actor_layer_norm: bool = True
    """LayerNorm in the actor (on, so the actor warm-starts the paper's SAC, which has LayerNorm)."""
    critic_layer_norm: bool = True
    """LayerNorm in the critics (on, so they warm-start the paper's SAC critics)."""
    value_layer_norm: bool = False
    """LayerNorm in the value network."""
    actor_dropout_rate: float | None = None
    """Dropout rate in the actor trunk (None = off)."""
    critic_dropout_rate: float | None = None
    """Dropout rate in the critic and value trunks (None = off)."""
    compute_dtype: str = "float32"
    """Matmul dtype of all networks ("float32" or "bfloat16"); parameters, optimizer and losses stay float32."""
    action_eps: float = nets.ACTION_EPS
    """Dataset actions are clipped into [-1 + eps, 1 - eps] before their tanh-Gaussian log-prob."""
    fused_optimizer: bool = True
    """Adam over each network's parameters raveled into one vector (same numbers, fewer GPU kernels;
    with scan_unroll 4: 1,422 vs 1,315 updates/s on an H200, bench/results/h200/iql_variants.json)."""
    critic_broadcast_inputs: bool = True
    """Critic ensemble matmuls batched over members (see networks.CriticEnsemble.broadcast_inputs; the
    same function, to float rounding, and parameters either way)."""
    scan_unroll: int = 4
    """Updates per iteration of ``update_n``'s lax.scan (same numbers; > 1 trades compile time for
    less loop overhead on GPU)."""
    merged_passes: MergedPasses = "auto"
    """"actor": the actor and the N critics run as one batched trunk pass (forward before the value step,
    backward after it); "actor+targets": the k sampled target critics join that pass too (their forward only,
    though the batched backward spends FLOPs on them); "none": separate passes. Merging needs the actor and
    critic trunks to be the same MLP without dropout (the default networks); otherwise passes stay separate.
    The same function, to float rounding, in fewer, larger kernels. "auto": "none" on a CPU (where merging
    is slower: 0.71-0.94x the updates/s of separate passes on 2 cores, which are compute-bound and pay for
    the copy of the stacked parameters; bench/results/cpu/iql_merged_passes_cpu.json),
    ``AUTO_MERGED_PASSES_GPU`` on a GPU. Not part of a run's identity."""

    def __post_init__(self):
        object.__setattr__(self, "hidden_dims", tuple(int(h) for h in self.hidden_dims))
        checks = [
            ("expectile", 0.0 < self.expectile < 1.0, "in (0, 1)"),
            ("tau", 0.0 < self.tau <= 1.0, "in (0, 1]"),
            ("gamma", 0.0 <= self.gamma <= 1.0, "in [0, 1]"),
            ("lr", self.lr > 0, "> 0"),
            ("batch_size", self.batch_size >= 1, ">= 1"),
            ("num_critics", self.num_critics >= 1, ">= 1"),
            ("critics_sampled", 1 <= self.critics_sampled <= self.num_critics, "in [1, num_critics]"),
            ("weight_clip", self.weight_clip > 0, "> 0"),
            ("scan_unroll", self.scan_unroll >= 1, ">= 1"),
            ("merged_passes", self.merged_passes in MERGED_PASSES, f"one of {MERGED_PASSES}"),
            ("hidden_dims", len(self.hidden_dims) >= 1 and min(self.hidden_dims) >= 1, "non-empty, positive"),
        ]
        nets.check_config(self, checks)
        nets.activation_fn(self.activation)
        nets.compute_dtype(self.compute_dtype)


class IQLState(flax.struct.PyTreeNode):
    """Everything IQL trains; one TrainState (params + own optimizer state) per network."""

    actor: TrainState
    critic: TrainState
    value: TrainState
    target_critic_params: Any
    step: jax.Array
    config: IQLConfig = flax.struct.field(pytree_node=False)


@functools.lru_cache(maxsize=None)
def actor_module(cfg: IQLConfig, act_dim: int) -> nets.TanhGaussianPolicy:
    return nets.TanhGaussianPolicy(act_dim, cfg.hidden_dims, cfg.activation, cfg.actor_layer_norm, cfg.actor_dropout_rate, cfg.compute_dtype)


@functools.lru_cache(maxsize=None)
def critic_module(cfg: IQLConfig, num_members: int) -> nets.CriticEnsemble:
    return nets.CriticEnsemble(num_members, cfg.hidden_dims, cfg.activation, cfg.critic_layer_norm, cfg.critic_dropout_rate,
                               cfg.compute_dtype, cfg.critic_broadcast_inputs)


@functools.lru_cache(maxsize=None)
def value_module(cfg: IQLConfig) -> nets.ValueNet:
    return nets.ValueNet(cfg.hidden_dims, cfg.activation, cfg.value_layer_norm, cfg.critic_dropout_rate, cfg.compute_dtype)


def create(key: jax.Array, obs_dim: int, act_dim: int, cfg: IQLConfig = IQLConfig()) -> IQLState:
    """Fresh IQL state for observations (O = obs_dim,) and actions (A = act_dim,) in [-1, 1]."""
    for name, v in (("obs_dim", obs_dim), ("act_dim", act_dim)):
        if int(v) < 1:
            raise ValueError(f"{name}: found {v}, expected >= 1")
    k_actor, k_critic, k_value = jax.random.split(key, 3)
    obs = jnp.zeros((1, obs_dim), jnp.float32)
    act = jnp.zeros((1, act_dim), jnp.float32)
    actor = actor_module(cfg, act_dim)
    critic = critic_module(cfg, cfg.num_critics)
    value = value_module(cfg)
    critic_params = critic.init(k_critic, obs, act)["params"]
    return IQLState(
        actor=nets.new_train_state(actor.apply, actor.init(k_actor, obs)["params"],
                                   nets.cached_adam(cfg.lr, cfg.actor_cosine_decay_steps, cfg.fused_optimizer)),
        critic=nets.new_train_state(critic.apply, critic_params, nets.cached_adam(cfg.lr, fused=cfg.fused_optimizer)),
        value=nets.new_train_state(value.apply, value.init(k_value, obs)["params"],
                                   nets.cached_adam(cfg.lr, fused=cfg.fused_optimizer)),
        # a separate buffer: the state is donated, and one buffer may not be donated twice
        target_critic_params=nets.copy_tree(critic_params),
        step=jnp.zeros((), jnp.int32),
        config=cfg,
    )


def expectile_loss(diff: jax.Array, expectile: float) -> jax.Array:
    """Asymmetric squared loss |expectile - 1(diff < 0)| * diff^2 (elementwise), diff = target - prediction."""
    weight = jnp.where(diff > 0, expectile, 1.0 - expectile)
    return weight * diff**2


def merged_passes(cfg: IQLConfig) -> str:
    """Which passes ``_update`` merges: ``cfg.merged_passes`` ('auto' resolved for the default backend), or
    "none" where the networks cannot merge."""
    mode = cfg.merged_passes
    if mode == "auto":
        mode = AUTO_MERGED_PASSES_GPU if jax.default_backend() in ("gpu", "cuda") else "none"
    ok = nets.can_merge_passes(actor_module(cfg, 1), critic_module(cfg, cfg.num_critics))
    return mode if ok else "none"


def _update(state: IQLState, key: jax.Array, batch: dict) -> tuple[IQLState, dict]:
    cfg = state.config
    k_sub, k_value, k_actor, k_critic = jax.random.split(key, 4)
    obs, actions = batch["obs"], batch["actions"]

    # Target Q from k sampled target members; shared by the value and actor steps (the target is fixed).
    sub_params = nets.subsample_members(k_sub, state.target_critic_params, cfg.num_critics, cfg.critics_sampled)
    mode = merged_passes(cfg)
    merged = mode != "none"
    if merged:
        # actor and critics (and sampled targets) forward now in one pass; its backward once the value step
        # has given the AWR weights and TD targets (neither network's forward depends on the value network)
        def forward(actor_params, critic_params):
            trees = (critic_params, sub_params) if mode == "actor+targets" else (critic_params,)
            mean, log_std, qs = nets.policy_and_critics_apply(
                actor_module(cfg, state.actor.params["mean"]["bias"].shape[-1]), critic_module(cfg, cfg.num_critics),
                actor_params, trees, obs, actions)
            return (mean, log_std, qs[0]), qs[1:]

        (mean, log_std, q), pullback, target_qs = jax.vjp(forward, state.actor.params, state.critic.params, has_aux=True)
    if mode == "actor+targets":
        target_q = target_qs[0].min(axis=0)
    else:
        target_q = critic_module(cfg, cfg.critics_sampled).apply({"params": sub_params}, obs, actions).min(axis=0)

    def value_loss_fn(params):
        v = state.value.apply_fn({"params": params}, obs, True, rngs={"dropout": k_value})
        loss = expectile_loss(target_q - v, cfg.expectile).mean()
        return loss, v

    (value_loss, v), g = jax.value_and_grad(value_loss_fn, has_aux=True)(state.value.params)
    value = state.value.apply_gradients(grads=g)

    # V_new at s and s' in one pass (fewer kernels; rows are independent)
    v_new, next_v = jnp.split(value.apply_fn({"params": value.params}, jnp.concatenate([obs, batch["next_obs"]])), 2)
    adv = target_q - v_new
    weights = jnp.minimum(jnp.exp(cfg.temperature * adv), cfg.weight_clip)
    discount = batch["discounts"] if "discounts" in batch else cfg.gamma
    td_target = batch["rewards"] + discount * (1.0 - batch["dones"]) * next_v

    def actor_loss_of(mean, log_std):
        log_prob = nets.tanh_gaussian_log_prob(mean, log_std, actions, cfg.action_eps)
        return -(weights * log_prob).mean(), log_prob

    if merged:
        def head_losses(mean, log_std, q):
            actor_loss, log_prob = actor_loss_of(mean, log_std)
            critic_loss = nets.td_loss(q, td_target, reduce="sum_members")
            return actor_loss + critic_loss, (actor_loss, critic_loss, log_prob)

        (_, (actor_loss, critic_loss, log_prob)), cotangents = jax.value_and_grad(
            head_losses, argnums=(0, 1, 2), has_aux=True)(mean, log_std, q)
        g_actor, g_critic = pullback(cotangents)
        actor = state.actor.apply_gradients(grads=g_actor)
        critic = state.critic.apply_gradients(grads=g_critic)
        target = optax.incremental_update(critic.params, state.target_critic_params, cfg.tau)
    else:
        def actor_loss_fn(params):
            return actor_loss_of(*state.actor.apply_fn({"params": params}, obs, True, rngs={"dropout": k_actor}))

        (actor_loss, log_prob), g = jax.value_and_grad(actor_loss_fn, has_aux=True)(state.actor.params)
        actor = state.actor.apply_gradients(grads=g)
        # sum over members of each member's batch-mean squared TD error (as in the reference)
        critic, target, critic_loss, q = nets.td_regression(state.critic, state.target_critic_params, obs, actions,
                                                            td_target, cfg.tau, reduce="sum_members",
                                                            rngs={"dropout": k_critic})
    metrics = {
        "value_loss": value_loss,
        "actor_loss": actor_loss,
        "critic_loss": critic_loss / cfg.num_critics,
        "q_mean": q.mean(),
        "v_mean": v.mean(),
        "adv_mean": adv.mean(),
        "awr_weight_mean": weights.mean(),
        "log_prob_mean": log_prob.mean(),
    }
    new_state = state.replace(actor=actor, critic=critic, value=value, target_critic_params=target, step=state.step + 1)
    return new_state, metrics


update = jax.jit(_update, donate_argnums=0)
update.__doc__ = """One IQL update: (state, key, batch) -> (state, metrics). batch: dict of DATA_KEYS with a
leading batch axis B. Jitted; ``state`` is donated. Metrics are scalars (losses in squared return units)."""


def validate_dataset(data: dict) -> int:
    """Check the dataset dict's keys, shapes and dtypes; return N."""
    missing = [k for k in DATA_KEYS if k not in data]
    if missing:
        raise ValueError(f"dataset: missing keys {missing}, expected {list(DATA_KEYS)}")
    n = data["obs"].shape[0]
    expected = {
        "obs": (n, None),
        "actions": (n, None),
        "rewards": (n,),
        "next_obs": (n, data["obs"].shape[1] if data["obs"].ndim == 2 else None),
        "dones": (n,),
        **{k: (n,) for k in OPTIONAL_KEYS if k in data},
    }
    for k, shape in expected.items():
        got = tuple(data[k].shape)
        if len(got) != len(shape) or any(s is not None and s != g for s, g in zip(shape, got)):
            raise ValueError(f"dataset[{k!r}]: found shape {got}, expected {shape} (None = any)")
        if data[k].dtype != jnp.float32:
            raise ValueError(f"dataset[{k!r}]: found dtype {data[k].dtype}, expected float32")
    return n


def sample_batch(key: jax.Array, data: dict, batch_size: int) -> dict:
    """Uniform minibatch (with replacement) of ``batch_size`` rows from a dataset dict (with its
    'discounts' when it has them)."""
    n = data["obs"].shape[0]
    idx = jax.random.randint(key, (batch_size,), 0, n)
    return {k: data[k][idx] for k in DATA_KEYS + OPTIONAL_KEYS if k in data}


@functools.partial(jax.jit, static_argnames=("n", "mesh"), donate_argnums=0)
def _update_n(state: IQLState, key: jax.Array, data: dict, n: int, mesh: Mesh | None):
    def body(state, k):
        k_batch, k_update = jax.random.split(k)
        batch = sample_batch(k_batch, data, state.config.batch_size)
        if mesh is not None:
            batch = jax.lax.with_sharding_constraint(batch, parallel.batch_sharding(mesh))
        return _update(state, k_update, batch)

    return jax.lax.scan(body, state, jax.random.split(key, n), unroll=min(state.config.scan_unroll, n))


def update_n(state: IQLState, key: jax.Array, data: dict, n: int, mesh: Mesh | None = None) -> tuple[IQLState, dict]:
    """Run ``n`` IQL updates in one compiled call (a ``lax.scan``); ``state`` is donated.

    Step i uses ``k_batch, k_update = split(split(key, n)[i])``: the minibatch is
    ``sample_batch(k_batch, data, cfg.batch_size)`` and the update ``update(state, k_update, batch)``.
    ``data`` is a device-resident dataset dict (see module docstring). With a ``mesh``, the state and
    the dataset are replicated over it and each minibatch is sharded over its 'data' axis.
    Returns (state, metrics) with every metric stacked over the n steps, shape (n,).
    """
    validate_dataset(data)
    if int(n) < 1:
        raise ValueError(f"n: found {n}, expected >= 1")
    if mesh is not None:
        size = mesh.devices.size
        if state.config.batch_size % size:
            raise ValueError(f"IQLConfig.batch_size: found {state.config.batch_size}, expected a multiple of the mesh size {size}")
        state = parallel.replicate(mesh, state)
        data = parallel.replicate(mesh, data)
        key = parallel.replicate(mesh, key)
    return _update_n(state, key, data, int(n), mesh)


sample_actions = nets.sample_actions
deterministic_actions = nets.deterministic_actions
