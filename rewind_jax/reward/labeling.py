"""The ReWiND reward of an episode's actions (REFERENCE §6-§7, paper eq. 6): ``action_rewards``.

Action t of an episode of T+1 frames o_0..o_T (T actions) is rewarded with the progress after it,
R(o_0..o_{t+1}, z) (the release's choice; ``reward_frame='current'`` gives the paper's R(o_0..o_t, z)),
plus the success bonus on the last action of a successful episode. This is the one implementation of that
rule: the offline labels (rl/labels.py, numpy), the online episode ends (rl/online, jax.numpy, inside the
compiled loop), the population (rl/population) and the Koch recipe (its demos through rl/labels, its
rollouts in recipes/koch/online.rollout_rewards) all call it. The prefix rewards themselves come from the
reward model (reward/model.prefix_rewards, reward/handle.RewardModel.prefix_rewards).

The offline transitions built from labelled demos moved to rewind_jax/rl/labels.py (they are RL data:
chunk-level rows, the transitions file); their old names here still work, read lazily so that this
module imports nothing from rl/.
"""

from __future__ import annotations

import numpy as np


REWARD_FRAMES = ("next", "current")
"""Which prefix rewards action t: 'next' = R(o_0..o_{t+1}), the progress after it (the release's labelling,
the default); 'current' = R(o_0..o_t), the progress at the frame it is taken from (the paper's
r_t = R_psi(o_{1:t}, z) for the tuple (o_t, a_t, r_t, o_{t+1}), section 4.2 and eq. 6)."""


def action_rewards(prefix, lengths, success, bonus: float, *, horizon: int | None = None, xp=np,
                   reward_frame: str = "next"):
    """Per-action rewards of episodes with ``lengths`` actions (paper eq. 6, the release's labelling).

    prefix (..., T+1): the prefix rewards R(o_0..o_t, z) of frames o_0..o_T (0 past the episode), or None
    for the Sparse rule (the bonus alone; then ``horizon`` = T). lengths (...) int actions per episode,
    success (...) bool. Returns (..., T) float32: r_t = prefix[t + 1] (``reward_frame='next'``, the
    release) or prefix[t] ('current', the paper) for t < length, 0 past it, plus ``bonus`` on action
    length - 1 where success. ``xp``: numpy, or jax.numpy inside compiled code.
    """
    if reward_frame not in REWARD_FRAMES:
        raise ValueError(f"action_rewards: reward_frame={reward_frame!r}, expected one of {REWARD_FRAMES}")
    h = int(horizon) if prefix is None else prefix.shape[-1] - 1
    t = xp.arange(h)
    lengths = xp.asarray(lengths)[..., None]
    valid = t < lengths
    last = xp.asarray(success)[..., None] & (t == lengths - 1)
    zero = xp.float32(0.0)
    if prefix is None:
        r = xp.zeros(lengths.shape[:-1] + (h,), xp.float32)
    else:
        r = xp.where(valid, prefix[..., 1:] if reward_frame == "next" else prefix[..., :-1], zero)
    return r + xp.where(last, xp.float32(bonus), zero)


# names that moved to rewind_jax.rl.labels (old imports keep working; new code imports rl.labels)
_MOVED = ("LabelConfig", "LABEL_SOURCES", "FORMAT", "VERSION", "KEYS", "policy_observation", "label_store",
          "save_transitions", "load_transitions")


def __getattr__(name: str):
    if name in _MOVED:
        from rewind_jax.rl import labels  # lazy: rl/ sits above reward/ (and imports this module)
        return getattr(labels, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
