"""Device-resident replay: a fixed-capacity ring buffer as a pytree, jit-able insert and sampling.

Rows use the offline dataset layout (see rl/iql.py): obs (C, O), actions (C, A), rewards (C,),
next_obs (C, O), dones (C,) float32, plus ``success`` (C,) float32 = 1.0 for transitions of an episode
that ended in success (for the real-robot offline / online-failure / online-success sampling).
A buffer made with ``discounts=True`` (a ``DiscountedReplayBuffer``) also holds discounts (C,) float32,
the per-row factor on the next-state value (gamma^h for action chunks, rl/chunking.chunk_transitions);
samples then carry it, and offline dicts mixed into them must have it too. The plain ``ReplayBuffer``
keeps its fields (and checkpoint layout) unchanged.
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp

ROW_KEYS = ("obs", "actions", "rewards", "next_obs", "dones")
BUFFER_KEYS = ROW_KEYS + ("success",)


class ReplayBuffer(flax.struct.PyTreeNode):
    """Ring buffer; ``ptr`` is the next write row, ``size`` the number of valid rows (<= capacity)."""

    obs: jax.Array
    actions: jax.Array
    rewards: jax.Array
    next_obs: jax.Array
    dones: jax.Array
    success: jax.Array
    ptr: jax.Array
    size: jax.Array

    @property
    def capacity(self) -> int:
        return self.rewards.shape[0]


class DiscountedReplayBuffer(ReplayBuffer):
    """A ReplayBuffer with a per-row discounts (C,) column (action chunks)."""

    discounts: jax.Array


def create(capacity: int, obs_dim: int, act_dim: int, discounts: bool = False) -> ReplayBuffer:
    """Empty buffer of ``capacity`` rows for observations (obs_dim,) and actions (act_dim,); with
    ``discounts`` a per-row discount column too (inserts must then give 'discounts')."""
    for name, v in (("capacity", capacity), ("obs_dim", obs_dim), ("act_dim", act_dim)):
        if int(v) < 1:
            raise ValueError(f"replay {name}: found {v}, expected >= 1")
    z = lambda *s: jnp.zeros(s, jnp.float32)
    fields = dict(
        obs=z(capacity, obs_dim), actions=z(capacity, act_dim), rewards=z(capacity),
        next_obs=z(capacity, obs_dim), dones=z(capacity), success=z(capacity),
        ptr=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32),
    )
    return DiscountedReplayBuffer(**fields, discounts=z(capacity)) if discounts else ReplayBuffer(**fields)


def _keys(source) -> tuple[str, ...]:
    has = isinstance(source, DiscountedReplayBuffer) if isinstance(source, ReplayBuffer) else "discounts" in source
    return ROW_KEYS + ("discounts",) if has else ROW_KEYS


def _check_transitions(buf: ReplayBuffer, tr: dict) -> int:
    missing = [k for k in ROW_KEYS if k not in tr]
    if missing:
        raise ValueError(f"transitions: missing keys {missing}, expected {list(ROW_KEYS)} (+ optional 'success')")
    if isinstance(buf, DiscountedReplayBuffer) and "discounts" not in tr:
        raise ValueError("transitions: missing key 'discounts' (this buffer was created with discounts=True)")
    length = tr["rewards"].shape[0]
    for k in _keys(buf) + ("success",):
        if k not in tr:
            continue
        want = (length,) + getattr(buf, k).shape[1:]
        if tuple(tr[k].shape) != want:
            raise ValueError(f"transitions[{k!r}]: found shape {tuple(tr[k].shape)}, expected {want}")
    if length > buf.capacity:
        raise ValueError(f"transitions: padded length {length} exceeds the buffer capacity {buf.capacity}")
    return length


@functools.partial(jax.jit, donate_argnums=0)
def _insert(buf: ReplayBuffer, tr: dict, count: jax.Array, success: jax.Array) -> ReplayBuffer:
    length = tr["rewards"].shape[0]
    cap = buf.capacity
    i = jnp.arange(length)
    # padded rows get an out-of-range index and are dropped by the scatter
    rows = jnp.where(i < count, (buf.ptr + i) % cap, cap)
    succ = tr["success"] if "success" in tr else jnp.broadcast_to(success, (length,))
    new = {k: getattr(buf, k).at[rows].set(tr[k].astype(jnp.float32), mode="drop") for k in _keys(buf)}
    new["success"] = buf.success.at[rows].set(succ.astype(jnp.float32), mode="drop")
    return buf.replace(**new, ptr=(buf.ptr + count) % cap, size=jnp.minimum(buf.size + count, cap))


def insert(buf: ReplayBuffer, transitions: dict, count, success=0.0) -> ReplayBuffer:
    """Append the first ``count`` rows of ``transitions`` (padded to a fixed length L <= capacity).

    ``transitions`` holds ROW_KEYS with a leading axis L (one episode padded to the horizon, or a batch
    of parallel env steps); rows >= count are ignored, so one compiled insert serves any episode length.
    ``success`` (scalar, or a per-row 'success' key in ``transitions``) marks the episode's outcome.
    Overwrites the oldest rows when full. Jitted; ``buf`` is donated.
    """
    length = _check_transitions(buf, transitions)
    if isinstance(count, int) and not 0 <= count <= length:
        raise ValueError(f"insert count: found {count}, expected 0 <= count <= padded length {length}")
    return _insert(buf, transitions, jnp.asarray(count, jnp.int32), jnp.asarray(success, jnp.float32))


def _rows(source, idx: jax.Array) -> dict:
    get = (lambda k: getattr(source, k)) if isinstance(source, ReplayBuffer) else (lambda k: source[k])
    return {k: get(k)[idx] for k in _keys(source)}


def _check_offline(buf: ReplayBuffer, offline: dict) -> None:
    if _keys(offline) != _keys(buf):
        raise ValueError(f"offline rows have keys {list(_keys(offline))} but the buffer {list(_keys(buf))}: "
                         "a buffer with discounts (action chunks) mixes only with offline rows that have them")


def sample(buf: ReplayBuffer, key: jax.Array, n: int) -> dict:
    """``n`` rows drawn uniformly (with replacement) from the valid rows; dict of ROW_KEYS, leading axis n.

    The buffer must hold at least one row (an empty buffer returns its zero rows).
    """
    idx = jax.random.randint(key, (n,), 0, jnp.maximum(buf.size, 1))
    return _rows(buf, idx)


def _num_offline(n: int, offline_ratio: float) -> int:
    if not 0.0 <= offline_ratio <= 1.0:
        raise ValueError(f"offline_ratio: found {offline_ratio}, expected in [0, 1]")
    return int(round(n * offline_ratio))


def sample_mixed(buf: ReplayBuffer, offline: dict, key: jax.Array, n: int, offline_ratio: float) -> dict:
    """``n`` rows: round(n * offline_ratio) uniform from the offline dataset dict, the rest from the buffer.

    Offline rows come first. ``offline_ratio`` is static (paper default 0, release 0.5).
    """
    n_off = _num_offline(n, offline_ratio)
    k_on, k_off = jax.random.split(key)
    on = sample(buf, k_on, n - n_off)
    if n_off == 0:
        return on
    _check_offline(buf, offline)
    off = _rows(offline, jax.random.randint(k_off, (n_off,), 0, offline["rewards"].shape[0]))
    return {k: jnp.concatenate([off[k], on[k]]) for k in on}


def _sample_where(key: jax.Array, mask: jax.Array, n: int) -> jax.Array:
    """``n`` indices uniform over rows where ``mask`` is True (mask must have at least one True)."""
    # inverse CDF over the mask's running count: O(capacity), shape-static
    cdf = jnp.cumsum(mask.astype(jnp.int32))
    u = jax.random.randint(key, (n,), 0, jnp.maximum(cdf[-1], 1))
    return jnp.searchsorted(cdf, u, side="right")


def sample_by_outcome(
    buf: ReplayBuffer, offline: dict, key: jax.Array, n: int, fractions: tuple[float, float, float] = (0.5, 0.25, 0.25)
) -> dict:
    """Real-robot sampling: offline / online-failure / online-success rows in ``fractions`` (default 50/25/25).

    Counts are static: n_off = round(n f0), n_succ = round(n f2), the rest failures; rows come in that
    order (offline, failure, success). While the buffer has no success (or no failure) row yet, that
    share is drawn from the other online group; while the buffer is empty, from the offline data.
    """
    if len(fractions) != 3 or min(fractions) < 0 or abs(sum(fractions) - 1.0) > 1e-6:
        raise ValueError(f"fractions: found {fractions}, expected three non-negative numbers summing to 1")
    n_off = int(round(n * fractions[0]))
    n_succ = int(round(n * fractions[2]))
    n_fail = n - n_off - n_succ
    _check_offline(buf, offline)
    k_off, k_fail, k_succ, k_fb_fail, k_fb_succ = jax.random.split(key, 5)
    valid = jnp.arange(buf.capacity) < buf.size
    is_succ = valid & (buf.success > 0.5)
    is_fail = valid & (buf.success <= 0.5)
    has_succ, has_fail = is_succ.any(), is_fail.any()
    fail_mask = jnp.where(has_fail, is_fail, is_succ)
    succ_mask = jnp.where(has_succ, is_succ, is_fail)
    out = []
    n_off_rows = offline["rewards"].shape[0]
    if n_off:
        out.append(_rows(offline, jax.random.randint(k_off, (n_off,), 0, n_off_rows)))
    for k, k_fb, mask, m in ((k_fail, k_fb_fail, fail_mask, n_fail), (k_succ, k_fb_succ, succ_mask, n_succ)):
        if m == 0:
            continue
        online = _rows(buf, _sample_where(k, mask, m))
        fallback = _rows(offline, jax.random.randint(k_fb, (m,), 0, n_off_rows))
        out.append(jax.tree_util.tree_map(lambda a, b: jnp.where(buf.size > 0, a, b), online, fallback))
    return {k: jnp.concatenate([o[k] for o in out]) for k in _keys(buf)}
