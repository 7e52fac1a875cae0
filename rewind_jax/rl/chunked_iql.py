"""IQL + AWR pre-training of the action-chunked transformer policy (REFERENCE.md §8: 20k steps, batch 256).

The same update order as rl/iql.py, on chunk actions:
1. value V(s): expectile regression toward min over k sampled TARGET chunk critics Q'(s, chunk);
2. actor: advantage-weighted regression on the dataset chunks, weights exp(beta (Q'(s, chunk) - V(s)))
   clipped at ``weight_clip``, maximising the tanh-Gaussian log-likelihood of the flat chunk;
3. critics: every member regresses to r + gamma (1 - done) V(s') (one env step per transition; the
   action is the chunk of the next H dataset actions starting at that step, as in the online phase);
4. Polyak averaging of the target critics.

Networks are rl/chunked_networks.py's (``ChunkedPolicy``, ``ChunkCriticEnsemble``) plus ``ChunkValue``, a
1-layer transformer encoder over the input tokens with a readout token (LayerNorm, like the critics),
so the trained actor and critics start ``chunked.create`` (KL-regularised online SAC) unchanged.

Datasets are dicts: obs (N, O), rewards (N,), next_obs (N, O), dones (N,) float32 and either
``actions`` (N, H * A) (flat chunks, step-major) or, to avoid storing every chunk, ``step_actions``
(M, A) plus ``chunk_rows`` (N, H) int32 rows into it (``chunk_dataset`` builds that form from per-step
transitions). ``update_n`` runs K updates (minibatch sampling included) in one ``lax.scan``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from flax.training.train_state import TrainState

from rewind_jax.rl import chunked_networks as cnets
from rewind_jax.rl import networks as nets
from rewind_jax.rl.iql import expectile_loss

BASE_KEYS = ("obs", "rewards", "next_obs", "dones")


@dataclasses.dataclass(frozen=True)
class ChunkedIQLConfig:
    """IQL + AWR hyper-parameters of the chunked policy (network sizes live in ChunkedConfig)."""

    expectile: float = 0.7
    """Expectile tau of the value regression."""
    temperature: float = 1.0
    """AWR inverse temperature beta: weights exp(beta (Q - V))."""
    weight_clip: float = 100.0
    """Upper clip of the AWR weights."""
    tau: float = 0.005
    """Polyak rate of the target critics."""
    gamma: float = 0.99
    """Discount factor."""
    lr: float = 3e-4
    """Adam learning rate of actor, critics and value (transformers; the MLP IQL uses 1e-3)."""
    batch_size: int = 256
    """Minibatch size of ``update_n`` (paper §8: 256)."""
    action_eps: float = nets.ACTION_EPS
    """Dataset actions are clipped into [-1 + eps, 1 - eps] before their tanh-Gaussian log-prob."""

    def __post_init__(self):
        nets.check_config(self, [
            ("expectile", 0.0 < self.expectile < 1.0, "in (0, 1)"),
            ("temperature", self.temperature >= 0, ">= 0"),
            ("weight_clip", self.weight_clip > 0, "> 0"),
            ("tau", 0.0 < self.tau <= 1.0, "in (0, 1]"),
            ("gamma", 0.0 <= self.gamma <= 1.0, "in [0, 1]"),
            ("lr", self.lr > 0, "> 0"),
            ("batch_size", self.batch_size >= 1, ">= 1"),
        ])


class ChunkValue(nn.Module):
    """V(s): obs (B, O) -> (B,); pre-LayerNorm transformer encoder over [input tokens, readout]."""

    cfg: cnets.ChunkedConfig
    """Its sizes: token_dims, d_model, num_heads, ff_dim (as the critics')."""

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        c, batch = self.cfg, obs.shape[:-1]
        x = cnets.InputTokens(c.token_dims, c.d_model, name="inputs")(obs)
        readout = self.param("readout", nn.initializers.normal(0.02), (1, c.d_model))
        x = jnp.concatenate([x, jnp.broadcast_to(readout, batch + readout.shape)], axis=-2)
        x = cnets.EncoderLayer(c.d_model, c.num_heads, c.ff_dim, layer_norm=True, name="encoder")(x)
        x = nn.LayerNorm(name="norm_out")(x[..., -1, :])
        return nn.Dense(1, name="head")(x)[..., 0]


class ChunkedIQLState(flax.struct.PyTreeNode):
    """Everything chunked IQL trains; one TrainState per network."""

    actor: TrainState
    critic: TrainState
    value: TrainState
    target_critic_params: Any
    step: jax.Array
    config: cnets.ChunkedConfig = flax.struct.field(pytree_node=False)
    iql: ChunkedIQLConfig = flax.struct.field(pytree_node=False)


@functools.lru_cache(maxsize=16)
def _modules(cfg: cnets.ChunkedConfig, lr: float):
    # same objects for equal configs, so update_n compiles once per architecture (TrainState metadata)
    return (cnets.policy_module(cfg), cnets.critic_module(cfg, cfg.num_critics),
            ChunkValue(cfg), nets.cached_adam(lr))


@functools.lru_cache(maxsize=8)
def _init_fn(cfg: cnets.ChunkedConfig, lr: float):
    actor, critic, value, _ = _modules(cfg, lr)

    def init(key):
        ka, kc, kv = jax.random.split(key, 3)
        obs = jnp.zeros((1, cfg.obs_dim), jnp.float32)
        act = jnp.zeros((1, cfg.flat_act_dim), jnp.float32)
        return actor.init(ka, obs)["params"], critic.init(kc, obs, act)["params"], value.init(kv, obs)["params"]

    return jax.jit(init)


def create(key: jax.Array, cfg: cnets.ChunkedConfig = cnets.ChunkedConfig(),
           iql_cfg: ChunkedIQLConfig = ChunkedIQLConfig()) -> ChunkedIQLState:
    """Fresh state: actor / critic ensemble (cfg.num_critics) / value for obs (cfg.obs_dim,)."""
    actor, critic, value, tx = _modules(cfg, iql_cfg.lr)
    a, c, v = _init_fn(cfg, iql_cfg.lr)(key)
    return ChunkedIQLState(
        actor=nets.new_train_state(actor.apply, a, tx),
        critic=nets.new_train_state(critic.apply, c, tx),
        value=nets.new_train_state(value.apply, v, tx),
        target_critic_params=nets.copy_tree(c),
        step=jnp.zeros((), jnp.int32), config=cfg, iql=iql_cfg)


def _update(state: ChunkedIQLState, key: jax.Array, batch: dict) -> tuple[ChunkedIQLState, dict]:
    cfg, h = state.config, state.iql
    k_sub = key
    obs, actions = batch["obs"], batch["actions"]
    sub = nets.subsample_members(k_sub, state.target_critic_params, cfg.num_critics, cfg.critics_sampled)
    target_q = cnets.critic_module(cfg, cfg.critics_sampled).apply({"params": sub}, obs, actions).min(axis=0)

    def value_loss_fn(params):
        v = state.value.apply_fn({"params": params}, obs)
        return expectile_loss(target_q - v, h.expectile).mean(), v

    (value_loss, v), g = jax.value_and_grad(value_loss_fn, has_aux=True)(state.value.params)
    value = state.value.apply_gradients(grads=g)
    v_new, next_v = jnp.split(value.apply_fn({"params": value.params}, jnp.concatenate([obs, batch["next_obs"]])), 2)
    adv = target_q - v_new
    weights = jnp.minimum(jnp.exp(h.temperature * adv), h.weight_clip)

    def actor_loss_fn(params):
        mean, log_std = state.actor.apply_fn({"params": params}, obs)
        log_prob = nets.tanh_gaussian_log_prob(mean, log_std, actions, h.action_eps)
        return -(weights * log_prob).mean(), log_prob

    (actor_loss, log_prob), g = jax.value_and_grad(actor_loss_fn, has_aux=True)(state.actor.params)
    actor = state.actor.apply_gradients(grads=g)
    td_target = batch["rewards"] + h.gamma * (1.0 - batch["dones"]) * next_v

    critic, target, critic_loss, q = nets.td_regression(state.critic, state.target_critic_params, obs, actions,
                                                        td_target, h.tau, reduce="sum_members")
    metrics = {"value_loss": value_loss, "actor_loss": actor_loss, "critic_loss": critic_loss / cfg.num_critics,
               "q_mean": q.mean(), "v_mean": v.mean(), "adv_mean": adv.mean(), "awr_weight_mean": weights.mean(),
               "log_prob_mean": log_prob.mean() / cfg.chunk_len}
    return state.replace(actor=actor, critic=critic, value=value, target_critic_params=target,
                         step=state.step + 1), metrics


update = jax.jit(_update, donate_argnums=0)
update.__doc__ = """One chunked IQL update (state, key, batch) -> (state, metrics); batch: obs (B, O),
actions (B, H * A), rewards, dones (B,), next_obs (B, O). Jitted; ``state`` is donated. log_prob_mean
is per chunk step (nats / H)."""


def validate_dataset(data: dict, cfg: cnets.ChunkedConfig) -> int:
    """Check keys, shapes and dtypes of a chunked dataset dict against ``cfg``; return N."""
    missing = [k for k in BASE_KEYS if k not in data]
    if "actions" not in data and not ("step_actions" in data and "chunk_rows" in data):
        missing.append("actions (or step_actions + chunk_rows)")
    if missing:
        raise ValueError(f"chunked dataset: missing keys {missing}")
    n = int(data["obs"].shape[0])
    want = {"obs": (n, cfg.obs_dim), "next_obs": (n, cfg.obs_dim), "rewards": (n,), "dones": (n,)}
    if "actions" in data:
        want["actions"] = (n, cfg.flat_act_dim)
    else:
        want["step_actions"] = (None, cfg.act_dim)
        want["chunk_rows"] = (n, cfg.chunk_len)
    for k, shape in want.items():
        got = tuple(data[k].shape)
        if len(got) != len(shape) or any(s is not None and s != g for s, g in zip(shape, got)):
            raise ValueError(f"chunked dataset[{k!r}]: found shape {got}, expected {shape} (None = any; "
                             "obs_dim = sum(token_dims), H = chunk_len, A = act_dim)")
        dt = jnp.int32 if k == "chunk_rows" else jnp.float32
        if data[k].dtype != dt:
            raise ValueError(f"chunked dataset[{k!r}]: found dtype {data[k].dtype}, expected {jnp.dtype(dt).name}")
    return n


def gather_batch(data: dict, idx: jax.Array) -> dict:
    """Rows ``idx`` (B,) of a chunked dataset as a batch with flat chunk actions (B, H * A)."""
    out = {k: data[k][idx] for k in BASE_KEYS}
    if "actions" in data:
        out["actions"] = data["actions"][idx]
    else:
        rows = data["chunk_rows"][idx]  # (B, H)
        out["actions"] = data["step_actions"][rows].reshape(rows.shape[0], -1)
    return out


def sample_batch(key: jax.Array, data: dict, batch_size: int) -> dict:
    """Uniform minibatch (with replacement) of ``batch_size`` transitions."""
    return gather_batch(data, jax.random.randint(key, (batch_size,), 0, data["obs"].shape[0]))


@functools.partial(jax.jit, static_argnames=("n",), donate_argnums=0)
def _update_n(state: ChunkedIQLState, key: jax.Array, data: dict, n: int):
    def body(state, k):
        k_batch, k_update = jax.random.split(k)
        return _update(state, k_update, sample_batch(k_batch, data, state.iql.batch_size))

    return jax.lax.scan(body, state, jax.random.split(key, n))


def update_n(state: ChunkedIQLState, key: jax.Array, data: dict, n: int) -> tuple[ChunkedIQLState, dict]:
    """``n`` updates in one compiled ``lax.scan``; step i uses ``k_batch, k_update = split(split(key, n)[i])``
    (minibatch ``sample_batch(k_batch, ...)``, then ``update(state, k_update, batch)``). ``state`` is
    donated. Returns (state, metrics stacked over the n steps, each (n,))."""
    validate_dataset(data, state.config)
    if int(n) < 1:
        raise ValueError(f"n: found {n}, expected >= 1")
    return _update_n(state, key, data, int(n))


def chunk_dataset(transitions: dict, traj: np.ndarray, t: np.ndarray, chunk_len: int) -> dict:
    """Per-step transitions -> the chunked dataset form (numpy).

    transitions: obs, actions (N, A), rewards, next_obs, dones (e.g. ``labeling.label_store`` output);
    traj (N,) / t (N,): each row's trajectory id and step index (rows of one trajectory in t order, as
    labelling writes them; a trajectory labelled once per instruction appears as separate runs).
    The chunk of row i is the actions of steps t .. t + H - 1 of its run, the last action repeated past
    the run's end (the arm holds its final target). Returns obs, rewards, next_obs, dones, step_actions
    (N, A) float32 and chunk_rows (N, H) int32.
    """
    traj, t = np.asarray(traj), np.asarray(t)
    n = len(t)
    if traj.shape != (n,) or transitions["actions"].shape[0] != n:
        raise ValueError(f"chunk_dataset: traj {traj.shape}, t {t.shape} and actions {transitions['actions'].shape} "
                         "must have the same number of rows")
    # a run = consecutive rows of one trajectory with t increasing by 1
    new_run = np.ones(n, bool)
    new_run[1:] = (traj[1:] != traj[:-1]) | (t[1:] != t[:-1] + 1)
    starts = np.flatnonzero(new_run)
    ends = np.append(starts[1:], n) - 1  # last row of each run
    run_end = np.repeat(ends, np.diff(np.append(starts, n)))
    rows = np.minimum(np.arange(n)[:, None] + np.arange(chunk_len)[None], run_end[:, None]).astype(np.int32)
    out = {k: np.asarray(transitions[k], np.float32) for k in BASE_KEYS}
    out["step_actions"] = np.asarray(transitions["actions"], np.float32)
    out["chunk_rows"] = rows
    return out


def materialize_chunks(data: dict) -> np.ndarray:
    """Flat chunks (N, H * A) of a ``chunk_dataset`` dict (for replay.sample_by_outcome's offline rows)."""
    rows = np.asarray(data["chunk_rows"])
    return np.asarray(data["step_actions"])[rows].reshape(rows.shape[0], -1)


def deterministic_chunks(state: ChunkedIQLState, obs: jax.Array) -> jax.Array:
    """tanh(mean) chunks (B, H, A) of the current actor."""
    return cnets.deterministic_chunks(state.config, state.actor.params, obs)
