"""Action chunks: chunk-level transitions (``chunk_transitions``) and temporal ensembling at rollout
(REFERENCE.md §7-§8), the latter following ACT (Zhao et al. 2023).

At every control step the chunked policy predicts the next H actions. The action executed at step t is
the weighted mean of every still-valid prediction for step t, i.e. entry k of the chunk predicted k
steps ago, for k = 0 .. min(steps so far, H) - 1. Weights are w_i = exp(-m * i) where **i = 0 is the
OLDEST prediction** (ACT's convention: ``exp_weights = np.exp(-k * np.arange(n))`` over predictions
ordered oldest first), normalised to sum to 1. Larger m favours older predictions more strongly; the
paper uses m = 0.1 for grasping tasks and 0.01 otherwise. No action sampling: chunks are deterministic
policy outputs (tanh of the mean).

Two forms: ``TemporalEnsembler`` (numpy, one env, for a host-side robot loop) and the pure functional
``ensemble_init`` / ``ensemble_add`` / ``ensemble_action`` / ``ensemble_reset`` over an
``EnsembleState`` with a leading env axis (jittable, for batched envs). Both give the same numbers.

Chunk execution in batched envs (the online loop and its evaluation): ``ChunkRollout`` holds, per env,
the open-loop chunk being executed and the temporal ensemble; ``execute_chunks`` turns the chunks
predicted at a step into the actions executed at it ('open_loop': a new chunk where the last one ran out;
'ensemble': the temporal ensemble), ``reset_chunks`` restarts the envs whose episode restarted.
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

GRASP_M = 0.1
"""Ensembling rate m for grasping tasks (paper §8)."""
DEFAULT_M = 0.01
"""Ensembling rate m for every other task."""


def ensemble_rate(grasping: bool) -> float:
    """The paper's per-task ensembling rate m: 0.1 for grasping tasks, 0.01 otherwise."""
    return GRASP_M if grasping else DEFAULT_M


def _check(chunk_len: int, act_dim: int, m: float) -> None:
    for name, v in (("chunk_len", chunk_len), ("act_dim", act_dim)):
        if int(v) < 1:
            raise ValueError(f"temporal ensembling {name}: found {v}, expected >= 1")
    if not np.isfinite(m) or m < 0:
        raise ValueError(f"temporal ensembling m: found {m}, expected a finite number >= 0")


class TemporalEnsembler:
    """One env's temporal ensembler (numpy). Per control step: ``add(chunk)`` then ``action()``.

    ``add`` takes the chunk (H, A) the policy predicted at the current step and advances to that step;
    ``action()`` returns the (A,) weighted mean over the predictions for the current step (oldest
    prediction has weight exp(0), the next exp(-m), ...; ACT's convention). ``reset()`` at episode start.
    """

    def __init__(self, chunk_len: int, act_dim: int, m: float):
        _check(chunk_len, act_dim, m)
        self.chunk_len, self.act_dim, self.m = int(chunk_len), int(act_dim), float(m)
        self.reset()

    def reset(self) -> None:
        # chunks[k] = chunk predicted k steps ago (k = 0 newest); only the first `count` are valid
        self._chunks = np.zeros((self.chunk_len, self.chunk_len, self.act_dim), np.float64)
        self.count = 0

    def add(self, chunk) -> None:
        chunk = np.asarray(chunk, np.float64)
        if chunk.shape != (self.chunk_len, self.act_dim):
            raise ValueError(f"chunk: found shape {chunk.shape}, expected ({self.chunk_len}, {self.act_dim})")
        self._chunks = np.concatenate([chunk[None], self._chunks[:-1]], axis=0)
        self.count = min(self.count + 1, self.chunk_len)

    def predictions(self) -> np.ndarray:
        """The valid predictions for the current step, OLDEST first: (n, A) with n = min(steps, H)."""
        k = np.arange(self.count)[::-1]  # age, oldest first
        return self._chunks[k, k]

    def action(self) -> np.ndarray:
        if self.count == 0:
            raise RuntimeError("TemporalEnsembler.action(): no chunk added since reset(); call add(chunk) first")
        preds = self.predictions()
        w = np.exp(-self.m * np.arange(len(preds)))
        return (w[:, None] * preds).sum(0) / w.sum()


class EnsembleState(flax.struct.PyTreeNode):
    """Batched ensembler state: chunks (N, H, H, A), chunks[n, k] predicted k steps ago; count (N,) int32."""

    chunks: jax.Array
    count: jax.Array


def ensemble_init(num_envs: int, chunk_len: int, act_dim: int) -> EnsembleState:
    """Empty state for ``num_envs`` envs (every env starts as if just reset)."""
    _check(chunk_len, act_dim, 0.0)
    return EnsembleState(
        chunks=jnp.zeros((num_envs, chunk_len, chunk_len, act_dim), jnp.float32),
        count=jnp.zeros((num_envs,), jnp.int32),
    )


def ensemble_add(state: EnsembleState, chunks: jax.Array) -> EnsembleState:
    """Record the chunks (N, H, A) predicted at the current step of every env; advances one step."""
    h = state.chunks.shape[1]
    new = jnp.concatenate([chunks.astype(jnp.float32)[:, None], state.chunks[:, :-1]], axis=1)
    return EnsembleState(chunks=new, count=jnp.minimum(state.count + 1, h))


def ensemble_action(state: EnsembleState, m: float) -> jax.Array:
    """Ensembled actions (N, A) for the current step; w_i = exp(-m i), i = 0 the oldest valid prediction.

    An env with no chunk since its reset gets zeros.
    """
    h = state.chunks.shape[1]
    age = jnp.arange(h)
    preds = state.chunks[:, age, age]  # (N, H, A): prediction of age k for the current step
    count = state.count[:, None]
    valid = age[None] < count
    i = count - 1 - age[None]  # rank from the oldest valid prediction
    w = jnp.where(valid, jnp.exp(-m * i.astype(jnp.float32)), 0.0)
    return (w[..., None] * preds).sum(1) / jnp.maximum(w.sum(1), 1e-30)[:, None]


def ensemble_reset(state: EnsembleState, mask: jax.Array) -> EnsembleState:
    """Forget the history of the envs where ``mask`` (N,) is True (their episodes restarted)."""
    return state.replace(count=jnp.where(mask, 0, state.count))


class ChunkRollout(flax.struct.PyTreeNode):
    """Per-env chunk execution state: plan (N, H, A) the open-loop chunk being executed, pos (N,) int32
    steps of it already executed (a new chunk is taken where pos == 0), ens the temporal ensemble."""

    plan: jax.Array
    pos: jax.Array
    ens: EnsembleState


def chunk_rollout_init(n: int, chunk: int, act_dim: int) -> ChunkRollout:
    return ChunkRollout(plan=jnp.zeros((n, chunk, act_dim), jnp.float32), pos=jnp.zeros((n,), jnp.int32),
                        ens=ensemble_init(n, chunk, act_dim))


@functools.partial(jax.jit, static_argnames=("mode", "m"))
def execute_chunks(ro: ChunkRollout, chunks: jax.Array, *, mode: str, m: float) -> tuple[ChunkRollout, jax.Array]:
    """Flat chunks (N, H * A) predicted at this step -> (state, actions (N, A) to execute now)."""
    n, h, a = ro.plan.shape
    c = chunks.reshape(n, h, a)
    if mode == "open_loop":
        plan = jnp.where((ro.pos == 0)[:, None, None], c, ro.plan)
        return ro.replace(plan=plan, pos=(ro.pos + 1) % h), plan[jnp.arange(n), ro.pos]
    ens = ensemble_add(ro.ens, c)
    return ro.replace(ens=ens), ensemble_action(ens, m)


@jax.jit
def reset_chunks(ro: ChunkRollout, mask: jax.Array) -> ChunkRollout:
    """Envs where ``mask`` (N,) restarted their episode: the next step takes a fresh chunk / ensemble."""
    return ro.replace(pos=jnp.where(mask, 0, ro.pos), ens=ensemble_reset(ro.ens, mask))


CHUNK_RETURNS = ("discounted", "release")
"""How a chunk's per-step rewards become its row's reward and discount (``chunk_transitions``)."""


def chunk_transitions(obs, actions, rewards, length, terminal, chunk_len: int, gamma: float, xp=np, *,
                      chunk_return: str = "discounted", bonus: float = 0.0) -> dict:
    """Chunk-level transitions of one episode, one per start step t = 0 .. T-1 (stride 1).

    obs (T+1, O) = o_0..o_T, actions (T, A), rewards (T,) per-step rewards (reward of action t), all
    possibly padded: only the first ``length`` actions (and ``length + 1`` observations) are real, and
    rows t >= length of the result are padding to drop. ``terminal``: o_length is terminal (success).
    With H = chunk_len and h_t = min(H, length - t) the real steps the chunk at t covers, row t is

    - obs o_t; actions a_t .. a_{t+H-1} flattened step-major to (H * A,) (index k * A + a). Steps past
      the episode end are PADDED BY REPEATING THE LAST REAL ACTION a_{length-1}: they were never executed
      and do not change the reward, next_obs or discount; the padding only keeps the shape fixed;
    - rewards sum_{k < h_t} gamma^k r_{t+k} (the discounted per-step rewards the chunk earned);
    - next_obs o_{t+h_t} (o_{t+H}, or the last observation when the episode ended inside the chunk);
    - dones 1.0 where ``terminal`` and the episode ended inside the chunk (t + h_t == length);
    - discounts gamma^{h_t}: the TD target is rewards + discounts * (1 - dones) * V(next_obs).

    ``chunk_return='release'`` makes rewards and discounts as the release's chunked replay buffers do
    (metaworld_policy_training/offline_rl_algorithms/offline_replay_buffers.py, ``H5ReplayBuffer`` and
    ``ActionChunkedReplayBuffer``): the UNDISCOUNTED sum of all H entries, where entries past the episode
    end repeat the last real step's reward without its success bonus, plus ``bonus`` once when the chunk
    reaches a successful end (``rewards`` hold the bonus on the terminal step, as ``action_rewards`` adds
    it; ``bonus`` is that amount), and discounts gamma^H on every row (its online RLPD's
    ``gamma ** valid_length`` with ``valid_length`` = H; its offline IQL bootstraps with gamma instead,
    which the offline labeller writes). Obs, actions, next_obs and dones are the same in both.

    ``xp`` is numpy (offline labelling) or jax.numpy (inside the jitted online episode end; ``length``
    and ``terminal`` may then be traced). Returns float32 arrays of leading axis T.
    """
    H = int(chunk_len)
    T, A = actions.shape
    t = xp.arange(T)
    step = t[:, None] + xp.arange(H)[None]  # (T, H) env step of chunk entry k
    real = step < length
    a_idx = xp.clip(xp.minimum(step, length - 1), 0, T - 1)
    chunk = actions[a_idx].reshape(T, H * A)
    h = xp.clip(length - t, 1, H)
    done = xp.logical_and(terminal, t + h >= length)
    if chunk_return == "release":
        last = xp.clip(length - 1, 0, T - 1)
        base = rewards - xp.where(xp.logical_and(terminal, t == last), np.float32(bonus), 0.0)  # bonus off
        r = base[xp.minimum(step, last)].sum(axis=1) + xp.where(done, np.float32(bonus), 0.0)
        disc = xp.full((T,), np.float32(gamma) ** H, np.float32)
    elif chunk_return == "discounted":
        w = np.power(np.float32(gamma), np.arange(H)).astype(np.float32)  # gamma^k
        r = xp.where(real, w[None] * rewards[xp.minimum(step, T - 1)], 0.0).sum(axis=1)
        disc = xp.asarray(np.float32(gamma)) ** h
    else:
        raise ValueError(f"chunk_transitions: chunk_return={chunk_return!r}, expected one of {CHUNK_RETURNS}")
    next_obs = obs[xp.minimum(t + h, obs.shape[0] - 1)]
    f32 = lambda x: x.astype(xp.float32)
    return {"obs": f32(obs[:T]), "actions": f32(chunk), "rewards": f32(r), "next_obs": f32(next_obs),
            "dones": f32(done), "discounts": f32(disc)}
