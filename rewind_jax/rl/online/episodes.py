"""The N envs' episodes in progress, on device, and what happens when one ends.

``EpisodeBuffers`` hold each env's frame embeddings, policy observations, executed actions and env
rewards of the episode in progress (row i = env i, steps 0..t_i). ``_record_step`` writes a step of every
env, ``_start_episodes`` step 0 of the envs that (re)started. At an episode's end ``_finish_episodes``
labels all ended episodes in ONE ``prefix_rewards`` call (reward of action t = R(o_0..o_{t+1}, z): it
depends only on frames 0..t+1, so computing it at the end equals computing it after every step) plus the
success bonus on the success step (``episode_rewards``: the offline labels' rule,
reward/labeling.action_rewards), and inserts the episodes into the device replay (chunk-level rows when
action chunks are on). The population (rl/population) vmaps these same functions over runs.
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp

from rewind_jax.reward.labeling import action_rewards
from rewind_jax.reward import model as reward_model
from rewind_jax.rl import replay as rb
from rewind_jax.rl.chunking import chunk_transitions


class EpisodeBuffers(flax.struct.PyTreeNode):
    """The N envs' episodes in progress, on device; row i holds env i's steps 0..t_i."""

    frames: jax.Array  # (N, H+1, D) frame embeddings o_0..o_H
    obs: jax.Array  # (N, H+1, O) policy observations
    actions: jax.Array  # (N, H, A)
    env_rewards: jax.Array  # (N, H)


def empty_episodes(n: int, horizon: int, frame_dim: int, obs_dim: int, act_dim: int) -> EpisodeBuffers:
    z = lambda *s: jnp.zeros(s, jnp.float32)
    return EpisodeBuffers(z(n, horizon + 1, frame_dim), z(n, horizon + 1, obs_dim), z(n, horizon, act_dim),
                          z(n, horizon))


@jax.jit
def policy_obs(text: jax.Array, emb: jax.Array, proprio: jax.Array) -> jax.Array:
    """(B, E + D + P) = [instruction | frame embedding | proprio], the offline phase's layout."""
    b = emb.shape[0]
    return jnp.concatenate([jnp.broadcast_to(text, (b, text.shape[-1])), emb, proprio.astype(jnp.float32)], 1)


@functools.partial(jax.jit, donate_argnums=0)
def _record_step(ep: EpisodeBuffers, t: jax.Array, actions, env_r, next_emb, next_obs) -> EpisodeBuffers:
    """Write action t and observation t+1 of every env (t: (N,) steps taken before this one)."""
    n = jnp.arange(t.shape[0])
    return ep.replace(actions=ep.actions.at[n, t].set(actions), env_rewards=ep.env_rewards.at[n, t].set(env_r),
                      frames=ep.frames.at[n, t + 1].set(next_emb), obs=ep.obs.at[n, t + 1].set(next_obs))


@functools.partial(jax.jit, donate_argnums=0)
def _start_episodes(ep: EpisodeBuffers, started: jax.Array, emb, obs) -> EpisodeBuffers:
    """Step 0 of the envs where ``started`` (N,) bool: their reset embedding / observation (N, ...)."""
    f0 = jnp.where(started[:, None], emb, ep.frames[:, 0])
    o0 = jnp.where(started[:, None], obs, ep.obs[:, 0])
    return ep.replace(frames=ep.frames.at[:, 0].set(f0), obs=ep.obs.at[:, 0].set(o0))


def label_episode(reward_params, model_cfg, frames: jax.Array, length, text: jax.Array, env_rewards: jax.Array,
                  success, *, source: str, bonus: float, reward_frame: str = "next") -> jax.Array:
    """Rewards (H,) of one episode: frames (H+1, D) zero-padded past ``length`` actions, text (E,).

    'rewind': r_t = R(o_0..o_{t+1}, z) for t < length (``reward_frame='current'``: R(o_0..o_t, z)), all
    prefixes in one prefix_rewards call, plus ``bonus`` on the last step when ``success``. 'sparse': the
    bonus alone. 'env': env_rewards. Entries t >= length are 0.
    """
    return label_episodes(reward_params, model_cfg, frames[None], jnp.reshape(length, (1,)), text,
                          env_rewards[None], jnp.reshape(success, (1,)), source=source, bonus=bonus,
                          reward_frame=reward_frame)[0]


def label_episodes(reward_params, model_cfg, frames: jax.Array, lengths: jax.Array, text: jax.Array,
                   env_rewards: jax.Array, success: jax.Array, *, source: str, bonus: float,
                   chunk: int = 256, reward_frame: str = "next") -> jax.Array:
    """label_episode for K episodes at once: frames (K, H+1, D), lengths (K,), env_rewards (K, H),
    success (K,) bool, one instruction text (E,) -> rewards (K, H); the prefixes of all K episodes go
    through one prefix_rewards call (``chunk`` clips per model call; only for source 'rewind')."""
    lengths = jnp.asarray(lengths)
    prefix = None
    if source == "rewind":
        k = env_rewards.shape[0]
        prefix = reward_model.prefix_rewards(reward_params, frames, lengths + 1,
                                             jnp.broadcast_to(text, (k,) + text.shape), cfg=model_cfg, chunk=chunk)
    return episode_rewards(prefix, env_rewards, lengths, success, source=source, bonus=bonus,
                           reward_frame=reward_frame)


def episode_rewards(prefix, env_rewards: jax.Array, lengths: jax.Array, success: jax.Array, *, source: str,
                    bonus: float, reward_frame: str = "next") -> jax.Array:
    """The online reward rule (paper eq. 6) of episodes with ``lengths`` actions: rewards (..., H) from
    env_rewards (..., H), success (...) bool and, for 'rewind', the prefix rewards (..., H+1) of frames
    o_0..o_H (None otherwise). 'rewind': r_t = prefix[t + 1] (``reward_frame='current'``: prefix[t]) +
    ``bonus`` on the success step; 'sparse':
    the bonus alone (both reward/labeling.action_rewards, the offline labels' rule); 'env': the env's
    reward. Entries t >= length are 0."""
    h = env_rewards.shape[-1]
    if source == "env":
        return jnp.where(jnp.arange(h) < lengths[..., None], env_rewards, 0.0)
    return action_rewards(prefix if source == "rewind" else None, lengths, success, bonus, horizon=h, xp=jnp,
                          reward_frame=reward_frame)


def _finish_episode(replay: rb.ReplayBuffer, ep: EpisodeBuffers, i, length, success, text, reward_params, *,
                    model_cfg, source: str, bonus: float, chunk: int = 1, gamma: float = 0.99,
                    chunk_return: str = "discounted", reward_frame: str = "next"):
    """Label env i's ended episode and insert its ``length`` transitions -> (replay, rewards (H,)).

    ``chunk`` > 1: the per-step rewards become chunk-level rows (chunking.chunk_transitions, discount
    ``gamma``, rule ``chunk_return``), one per step, with the executed actions of the chunk starting there.
    The one-episode case of _finish_episodes.
    """
    one = lambda x: jnp.reshape(jnp.asarray(x), (1,))  # noqa: E731
    replay, rewards = _finish_episodes(replay, ep, one(i), one(length), one(success), 1, text, reward_params,
                                       model_cfg=model_cfg, source=source, bonus=bonus, chunk=chunk, gamma=gamma,
                                       chunk_return=chunk_return, reward_frame=reward_frame)
    return replay, rewards[0]


def _finish_episodes(replay: rb.ReplayBuffer, ep: EpisodeBuffers, idx, lengths, successes, count, text,
                     reward_params, *, model_cfg, source: str, bonus: float, chunk: int = 1, gamma: float = 0.99,
                     label_chunk: int = 512, chunk_return: str = "discounted", reward_frame: str = "next"):
    """_finish_episode for the first ``count`` of K ended envs ``idx`` (K,) with ``lengths``, ``successes``
    (K,) bool, in one call: one batched labelling pass, then the episodes inserted in the order of ``idx``
    (the replay contents of one call per episode). Entries k >= count are padding and insert nothing.
    -> (replay, rewards (K, H))."""
    rewards = label_episodes(reward_params, model_cfg, ep.frames[idx], lengths, text, ep.env_rewards[idx],
                             successes, source=source, bonus=bonus, chunk=label_chunk, reward_frame=reward_frame)
    h = ep.actions.shape[1]

    def body(k, buf):
        i, length, success = idx[k], lengths[k], successes[k]
        if chunk > 1:
            tr = chunk_transitions(ep.obs[i], ep.actions[i], rewards[k], length, success, chunk, gamma, xp=jnp,
                                   chunk_return=chunk_return, bonus=0.0 if source == "env" else bonus)
        else:
            dones = jnp.where(success & (jnp.arange(h) == length - 1), 1.0, 0.0)
            tr = {"obs": ep.obs[i, :-1], "actions": ep.actions[i], "rewards": rewards[k],
                  "next_obs": ep.obs[i, 1:], "dones": dones}
        return rb.insert(buf, tr, jnp.where(k < count, length, 0), success.astype(jnp.float32))

    return jax.lax.fori_loop(0, idx.shape[0], body, replay), rewards


_finish_episode_jit = jax.jit(_finish_episode, donate_argnums=0,
                              static_argnames=("model_cfg", "source", "bonus", "chunk", "gamma", "chunk_return",
                                               "reward_frame"))
_finish_episodes_jit = jax.jit(_finish_episodes, donate_argnums=0,
                               static_argnames=("model_cfg", "source", "bonus", "chunk", "gamma", "label_chunk",
                                                "chunk_return", "reward_frame"))
