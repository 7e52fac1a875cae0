"""Networks shared by IQL and SAC: MLP trunk, critic ensemble, value net, tanh-Gaussian policy.

The policy is one module for both algorithms, so an IQL actor's parameter tree loads into SAC unchanged.
The critic ensemble is a single critic vmapped over a leading member axis of every parameter (split
params), so `subsample_members` can pick k of N members by indexing that axis.
"""

from __future__ import annotations

import functools
import math
from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax.training.train_state import TrainState

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "relu": nn.relu,
    "gelu": nn.gelu,
    "tanh": jnp.tanh,
    "elu": nn.elu,
    "silu": nn.silu,
    "swish": nn.swish,
    "leaky_relu": nn.leaky_relu,
}

# Policy log-std bounds (state-dependent log-std is clipped into this range).
LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0
# Dataset actions are clipped into [-1 + eps, 1 - eps] before atanh so log-probs of saturated actions stay finite.
ACTION_EPS = 1e-4


def compute_dtype(name: str):
    """Matmul dtype by name: "float32" or "bfloat16"."""
    if name not in ("float32", "bfloat16"):
        raise ValueError(f"compute dtype: found {name!r}, expected 'float32' or 'bfloat16'")
    return jnp.dtype(name)


def activation_fn(name: str) -> Callable[[jax.Array], jax.Array]:
    """Look up an activation by name (one of ``ACTIVATIONS``)."""
    if name not in ACTIVATIONS:
        raise ValueError(f"activation: found {name!r}, expected one of {sorted(ACTIVATIONS)}")
    return ACTIVATIONS[name]


class MLP(nn.Module):
    """Dense -> [Dropout] -> [LayerNorm] -> activation, per hidden layer.

    Input (..., D) -> output (..., hidden_dims[-1]) (activated when ``activate_final``).
    """

    hidden_dims: Sequence[int] = (768, 512, 256)
    activation: str = "relu"
    layer_norm: bool = False
    dropout_rate: float | None = None
    activate_final: bool = True
    dtype: str = "float32"
    """Matmul compute dtype ("float32" or "bfloat16"); parameters and LayerNorm stay float32."""

    @nn.compact
    def __call__(self, x: jax.Array, training: bool = False) -> jax.Array:
        act = activation_fn(self.activation)
        n = len(self.hidden_dims)
        for i, width in enumerate(self.hidden_dims):
            x = nn.Dense(width, kernel_init=nn.initializers.xavier_uniform(), dtype=compute_dtype(self.dtype), name=f"dense_{i}")(x)
            if i + 1 < n or self.activate_final:
                if self.dropout_rate:
                    x = nn.Dropout(self.dropout_rate)(x, deterministic=not training)
                if self.layer_norm:
                    x = nn.LayerNorm(dtype=jnp.float32, name=f"norm_{i}")(x)
                x = act(x)
        return x.astype(jnp.float32)


class Critic(nn.Module):
    """Q(s, a): obs (..., O), action (..., A) -> (...)."""

    hidden_dims: Sequence[int] = (768, 512, 256)
    activation: str = "relu"
    layer_norm: bool = False
    dropout_rate: float | None = None
    dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, training: bool = False) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        x = MLP(self.hidden_dims, self.activation, self.layer_norm, self.dropout_rate, dtype=self.dtype, name="trunk")(x, training)
        return nn.Dense(1, kernel_init=nn.initializers.xavier_uniform(), name="head")(x)[..., 0]


class CriticEnsemble(nn.Module):
    """``num_members`` independent critics as one vmapped member.

    obs (B, O), action (B, A) -> Q (num_members, B). Every parameter leaf has a leading
    ``num_members`` axis under ``params['members']``.
    """

    num_members: int = 10
    hidden_dims: Sequence[int] = (768, 512, 256)
    activation: str = "relu"
    layer_norm: bool = False
    dropout_rate: float | None = None
    dtype: str = "float32"
    broadcast_inputs: bool = True
    """Give every member its own (broadcast) copy of the inputs, so the first layer is a batched matmul
    against the stored (members, in, out) kernels. False maps the shared inputs with ``in_axes=None``,
    which XLA turns into one matmul against a transposed copy of all members' first-layer kernels (and
    the transpose back for their gradient). The same function (equal to float rounding) and parameters;
    on a 2-core CPU the paper critics' loss and gradient take 0.85x the time with True."""

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, training: bool = False) -> jax.Array:
        in_axes = None  # obs and action shared by every member
        if self.broadcast_inputs:
            obs = jnp.broadcast_to(obs, (self.num_members,) + obs.shape)
            action = jnp.broadcast_to(action, (self.num_members,) + action.shape)
            in_axes = (0, 0, None)  # a copy per member; ``training`` shared
        members = nn.vmap(
            Critic,
            variable_axes={"params": 0},
            split_rngs={"params": True, "dropout": True},
            in_axes=in_axes,
            out_axes=0,
            axis_size=self.num_members,
        )
        return members(self.hidden_dims, self.activation, self.layer_norm, self.dropout_rate, self.dtype, name="members")(
            obs, action, training
        )


def can_merge_passes(policy: "TanhGaussianPolicy", critic: CriticEnsemble) -> bool:
    """Whether ``policy_and_critics_apply`` computes this policy and critic: their trunks must be the same
    MLP (widths, activation, LayerNorm, dtype) with no dropout (the merged pass has no per-network RNG)."""
    return (tuple(policy.hidden_dims) == tuple(critic.hidden_dims) and policy.activation == critic.activation
            and policy.layer_norm == critic.layer_norm and policy.dtype == critic.dtype
            and not policy.dropout_rate and not critic.dropout_rate)


def policy_and_critics_apply(policy: "TanhGaussianPolicy", critic: CriticEnsemble, actor_params, critic_trees,
                             obs: jax.Array, action: jax.Array):
    """``policy.apply`` at obs and ``CriticEnsemble.apply`` of every tree in ``critic_trees`` at (obs, action),
    as ONE batched trunk pass over all their members (the policy is one more member): the same function, to
    float rounding, in fewer (larger) kernels than separate passes. The policy's first kernel gets zero
    rows for the action columns of the critics' input, so it still sees obs only.

    ``critic_trees``: CriticEnsemble parameter trees (any member counts); requires ``can_merge_passes``.
    Returns (mean (B, A), log_std (B, A), [Q (members, B) per tree]).
    """
    if not can_merge_passes(policy, critic):
        raise ValueError("policy_and_critics_apply: the policy and critic trunks differ (or use dropout); "
                         "apply them separately")
    x = jnp.concatenate([obs, action], axis=-1)
    actor_trunk = dict(actor_params["trunk"])
    first = dict(actor_trunk["dense_0"])
    first["kernel"] = jnp.pad(first["kernel"], ((0, action.shape[-1]), (0, 0)))
    actor_trunk["dense_0"] = first
    trunks = [t["members"]["trunk"] for t in critic_trees] + [jax.tree_util.tree_map(lambda p: p[None], actor_trunk)]
    sizes = [jax.tree_util.tree_leaves(t)[0].shape[0] for t in trunks]
    stacked = jax.tree_util.tree_map(lambda *ps: jnp.concatenate(ps), *trunks)
    mlp = MLP(critic.hidden_dims, critic.activation, critic.layer_norm, None, dtype=critic.dtype)
    trunk = lambda p, xx: mlp.apply({"params": p}, xx)
    if critic.broadcast_inputs:  # the same layout choice as CriticEnsemble
        feats = jax.vmap(trunk)(stacked, jnp.broadcast_to(x, (sum(sizes),) + x.shape))
    else:
        feats = jax.vmap(trunk, in_axes=(0, None))(stacked, x)
    head = lambda p, f: nn.Dense(1).apply({"params": p}, f)[..., 0]
    qs, start = [], 0
    for tree, size in zip(critic_trees, sizes):
        qs.append(jax.vmap(head)(tree["members"]["head"], feats[start:start + size]))
        start += size
    dense = nn.Dense(policy.act_dim)
    mean = dense.apply({"params": actor_params["mean"]}, feats[-1])
    log_std = dense.apply({"params": actor_params["log_std"]}, feats[-1])
    return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX), qs


def subsample_members(key: jax.Array, params, num_members: int, k: int):
    """Pick ``k`` of ``num_members`` ensemble members uniformly WITHOUT replacement.

    ``params`` is a CriticEnsemble parameter tree (leading member axis on every leaf); the result is
    the same tree with a leading axis of ``k``, to apply with ``CriticEnsemble(num_members=k)``.
    """
    if not 1 <= k <= num_members:
        raise ValueError(f"critics_sampled: found {k}, expected 1 <= k <= num_critics ({num_members})")
    idx = jax.random.choice(key, num_members, (k,), replace=False)
    return jax.tree_util.tree_map(lambda p: p[idx], params)


class ValueNet(nn.Module):
    """V(s): obs (..., O) -> (...)."""

    hidden_dims: Sequence[int] = (768, 512, 256)
    activation: str = "relu"
    layer_norm: bool = False
    dropout_rate: float | None = None
    dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array, training: bool = False) -> jax.Array:
        x = MLP(self.hidden_dims, self.activation, self.layer_norm, self.dropout_rate, dtype=self.dtype, name="trunk")(obs, training)
        return nn.Dense(1, kernel_init=nn.initializers.xavier_uniform(), name="head")(x)[..., 0]


class TanhGaussianPolicy(nn.Module):
    """pi(a | s) = tanh(u), u ~ N(mean(s), exp(log_std(s))^2), independent per action dimension.

    The log-std is STATE-DEPENDENT (its own linear head on the trunk) and clipped into
    [LOG_STD_MIN, LOG_STD_MAX] = [-5, 2]. obs (..., O) -> (mean, log_std), each (..., act_dim), in
    pre-tanh units. The deterministic action is tanh(mean). Actions live in [-1, 1].
    """

    act_dim: int
    hidden_dims: Sequence[int] = (768, 512, 256)
    activation: str = "relu"
    layer_norm: bool = False
    dropout_rate: float | None = None
    dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array, training: bool = False) -> tuple[jax.Array, jax.Array]:
        x = MLP(self.hidden_dims, self.activation, self.layer_norm, self.dropout_rate, dtype=self.dtype, name="trunk")(obs, training)
        mean = nn.Dense(self.act_dim, kernel_init=nn.initializers.xavier_uniform(), name="mean")(x)
        log_std = nn.Dense(self.act_dim, kernel_init=nn.initializers.xavier_uniform(), name="log_std")(x)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


def _gaussian_log_prob(u: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    z = (u - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * math.log(2.0 * math.pi), axis=-1)


def _tanh_log_det(u: jax.Array) -> jax.Array:
    # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|
    return jnp.sum(2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)


def tanh_gaussian_log_prob(
    mean: jax.Array, log_std: jax.Array, action: jax.Array, eps: float = ACTION_EPS
) -> jax.Array:
    """log pi(action) for actions (..., A) in [-1, 1]; returns (...), in nats.

    Includes the tanh Jacobian: log pi(a) = log N(atanh a; mean, std) - sum log(1 - a^2).
    Actions are clipped into [-1 + eps, 1 - eps] first so saturated dataset actions stay finite.
    """
    u = jnp.arctanh(jnp.clip(action, -1.0 + eps, 1.0 - eps))
    return _gaussian_log_prob(u, mean, log_std) - _tanh_log_det(u)


def sample_tanh_gaussian(key: jax.Array, mean: jax.Array, log_std: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Reparameterised sample: returns (action (..., A) in (-1, 1), log_prob (...)).

    The log-prob is computed from the pre-tanh sample, so it is exact even where tanh saturates.
    """
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    return jnp.tanh(u), _gaussian_log_prob(u, mean, log_std) - _tanh_log_det(u)


def gaussian_kl(mean_p: jax.Array, log_std_p: jax.Array, mean_q: jax.Array, log_std_q: jax.Array) -> jax.Array:
    """KL(p || q) of diagonal Gaussians, summed over the last axis; (..., A) -> (...), in nats.

    tanh is a bijection, so this is also the exact KL between the two tanh-squashed policies.
    """
    var_ratio = jnp.exp(2.0 * (log_std_p - log_std_q))
    mahal = ((mean_p - mean_q) * jnp.exp(-log_std_q)) ** 2
    return jnp.sum(0.5 * (var_ratio + mahal - 1.0) - (log_std_p - log_std_q), axis=-1)


def prior_kl(mean: jax.Array, log_std: jax.Array, prior_mean: jax.Array, prior_log_std: jax.Array,
             prior_log_std_min: float | None = None) -> jax.Array:
    """KL(pi || prior) (see ``gaussian_kl``) with the prior's log-std raised to at least
    ``prior_log_std_min`` (None: as it is). An AWR-trained prior is often near-deterministic, which makes
    the KL, and so the regularised actor loss and critic target, very large; the floor bounds that."""
    if prior_log_std_min is not None:
        prior_log_std = jnp.maximum(prior_log_std, prior_log_std_min)
    return gaussian_kl(mean, log_std, prior_mean, prior_log_std)


@jax.jit
def sample_actions(actor, key: jax.Array, obs: jax.Array) -> jax.Array:
    """Stochastic actions (B, A) in (-1, 1) from an actor TrainState (IQL or SAC ``state.actor``)."""
    mean, log_std = actor.apply_fn({"params": actor.params}, obs)
    return sample_tanh_gaussian(key, mean, log_std)[0]


@jax.jit
def deterministic_actions(actor, obs: jax.Array) -> jax.Array:
    """Deterministic actions tanh(mean(obs)), (B, A), from an actor TrainState."""
    mean, _ = actor.apply_fn({"params": actor.params}, obs)
    return jnp.tanh(mean)


# jit caches key on a TrainState's static fields (apply_fn, tx) by equality: a fresh optax.adam or a
# bound method of a fresh module never compares equal, so every new state would recompile the update.
@functools.lru_cache(maxsize=None)
def cached_adam(lr: float, cosine_decay_steps: int | None = None, fused: bool = False) -> optax.GradientTransformation:
    """optax.adam(lr) (optionally with a cosine decay to 0), one object per setting.

    ``fused``: run Adam on all parameters raveled into one vector (``optax.flatten``): the same numbers
    in a few large kernels instead of a few small ones per parameter leaf (launch-bound small updates)."""
    tx = optax.adam(optax.cosine_decay_schedule(lr, cosine_decay_steps) if cosine_decay_steps else lr)
    return optax.flatten(tx) if fused else tx


def sampled_target_q(key: jax.Array, actor: TrainState, target_params, sub_critic, num_members: int, k: int,
                     next_obs: jax.Array):
    """The bootstrap value of a SAC-style target: a' ~ pi(s') from ``actor``, then the minimum over ``k`` of
    ``num_members`` target members (drawn without replacement) of Q'(s', a'), with ``sub_critic`` the
    k-member ensemble module. Returns (next_q (B,), mean, log_std, log pi(a'|s'))."""
    k_act, k_sub = jax.random.split(key)
    mean, log_std = actor.apply_fn({"params": actor.params}, next_obs)
    next_a, next_logp = sample_tanh_gaussian(k_act, mean, log_std)
    sub = subsample_members(k_sub, target_params, num_members, k)
    next_q = sub_critic.apply({"params": sub}, next_obs, next_a).min(axis=0)
    return next_q, mean, log_std, next_logp


def td_loss(q: jax.Array, td_target: jax.Array, reduce: str = "mean") -> jax.Array:
    """Squared TD error of Q (members, B) against ``td_target`` (B,); ``reduce`` as in ``td_regression``."""
    se = (q - td_target[None]) ** 2
    return se.mean(axis=1).sum() if reduce == "sum_members" else se.mean()


def td_regression(critic: TrainState, target_params, obs, actions, td_target, tau: float, *,
                  reduce: str = "mean", rngs=None):
    """One gradient step of a critic ensemble towards ``td_target`` (B,), then the Polyak target update.

    ``reduce`` "mean": mean squared error over members and rows (SAC); "sum_members": the sum over members of
    each member's batch mean (IQL, as in its reference). ``rngs``: passed to the critic (dropout), which is
    then called in training mode. Returns (critic, new target params, loss, q (members, B)).
    """
    extra = (True,) if rngs is not None else ()

    def loss_fn(params):
        q = critic.apply_fn({"params": params}, obs, actions, *extra, **({"rngs": rngs} if rngs else {}))
        return td_loss(q, td_target, reduce), q

    (loss, q), g = jax.value_and_grad(loss_fn, has_aux=True)(critic.params)
    critic = critic.apply_gradients(grads=g)
    return critic, optax.incremental_update(critic.params, target_params, tau), loss, q


def new_train_state(apply_fn, params, tx) -> TrainState:
    """TrainState whose step is an int32 array from the start (a Python int would compile twice)."""
    return TrainState(step=jnp.zeros((), jnp.int32), apply_fn=apply_fn, params=params, tx=tx,
                      opt_state=tx.init(params))


def copy_tree(tree):
    """The same arrays in fresh buffers (a donated state may not hold one buffer twice)."""
    return jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), tree)


def check_like(name: str, given, expected, hint: str) -> None:
    """Raise ValueError unless ``given`` has exactly the structure and leaf shapes of ``expected``."""
    gs = {jax.tree_util.keystr(p): tuple(jnp.shape(x)) for p, x in jax.tree_util.tree_flatten_with_path(given)[0]}
    es = {jax.tree_util.keystr(p): tuple(jnp.shape(x)) for p, x in jax.tree_util.tree_flatten_with_path(expected)[0]}
    if gs.keys() != es.keys():
        extra, missing = sorted(gs.keys() - es.keys()), sorted(es.keys() - gs.keys())
        raise ValueError(f"{name}: parameter tree differs: unexpected {extra[:4]}, missing {missing[:4]} {hint}")
    for p, shape in es.items():
        if gs[p] != shape:
            raise ValueError(f"{name}{p}: found shape {gs[p]}, expected {shape} {hint}")


def warm_start(fresh_actor, fresh_critic, actor_params=None, critic_params=None, target_critic_params=None, *,
               hint: str = ""):
    """(actor, critic, target critic) params for a new state: the given pre-trained trees (checked
    against the freshly initialised ones, copied into fresh buffers) or the fresh ones; the target
    defaults to a copy of the critic."""
    for name, given, fresh in (("actor_params", actor_params, fresh_actor), ("critic_params", critic_params, fresh_critic),
                               ("target_critic_params", target_critic_params, fresh_critic)):
        if given is not None:
            check_like(name, given, fresh, hint)
    actor = copy_tree(actor_params) if actor_params is not None else fresh_actor
    critic = copy_tree(critic_params) if critic_params is not None else fresh_critic
    target = copy_tree(target_critic_params if target_critic_params is not None else critic)
    return actor, critic, target


def check_config(config, checks) -> None:
    """Raise ValueError "<Config>.<field>: found ..., expected ..." for the first (field, ok, expected)
    in ``checks`` whose ok is False."""
    for name, ok, expected in checks:
        if not ok:
            raise ValueError(f"{type(config).__name__}.{name}: found {getattr(config, name)!r}, expected {expected}")
