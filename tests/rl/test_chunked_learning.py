"""Chunked RL still learns: IQL uses the per-row chunk discounts (known answer), and SAC over flattened
3-step action chunks executed open loop learns tests/rl/test_sac.py's point-mass reach."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from rewind_jax.rl import iql, replay, sac


def test_iql_uses_per_row_discounts():
    """Chain s0 -> s1 -> terminal, reward 1 each; the s0 row's discount 0.25 (not gamma 0.9) sets Q(s0)."""
    eye = np.eye(2, dtype=np.float32)
    n = 512
    data = {"obs": np.repeat(eye, n, 0), "actions": np.zeros((2 * n, 1), np.float32),
            "rewards": np.ones(2 * n, np.float32), "next_obs": np.repeat(eye[[1, 1]], n, 0),
            "dones": np.repeat(np.float32([0, 1]), n), "discounts": np.repeat(np.float32([0.25, 0.9]), n)}
    data = {k: jnp.asarray(v) for k, v in data.items()}
    cfg = iql.IQLConfig(hidden_dims=(32, 32), num_critics=2, batch_size=64, gamma=0.9, tau=0.05, lr=3e-3,
                        critic_layer_norm=False, actor_layer_norm=False)
    st = iql.create(jax.random.PRNGKey(0), 2, 1, cfg)
    st, _ = iql.update_n(st, jax.random.PRNGKey(1), data, 300)
    q = st.critic.apply_fn({"params": st.critic.params}, jnp.asarray(eye), jnp.zeros((2, 1))).mean(0)
    np.testing.assert_allclose(np.asarray(q), [1.25, 1.0], atol=0.08)  # with gamma it would be 1.9


# -- chunked SAC learns the point-mass reach of tests/rl/test_sac.py ----------------------------------

T, NE, O_PM, A_PM, CH = 15, 8, 4, 2, 3  # horizon, envs, obs [pos, goal], action (velocity), chunk length
WARM, ITERS = 20, 120  # chunk decisions per env before updates, then decisions with CH SAC updates each
PM_CFG = sac.SACConfig(hidden_dims=(64, 64), num_critics=5, critics_sampled=2, utd=4, batch_size=64, actor_lr=1e-3,
                       critic_lr=1e-3, temperature_lr=1e-3, gamma=0.9, tau=0.01, init_temperature=0.1)
# Reference returns (test_sac.py): zero action -15.6, greedy clipped single-step controller -2.33.
PM_THRESHOLD = -5.0


def _pm_reset(key, n):
    kp, kg = jax.random.split(key)
    return jax.random.uniform(kp, (n, 2), minval=-1, maxval=1), jax.random.uniform(kg, (n, 2), minval=-1, maxval=1)


def _pm_chunk(pos, goal, chunk, gamma):
    """Run a flat chunk (n, CH * 2) open loop: (pos after it, discounted reward sum, undiscounted sum)."""
    disc, ret = jnp.zeros(pos.shape[0]), jnp.zeros(pos.shape[0])
    for k in range(CH):
        pos = jnp.clip(pos + 0.2 * chunk[:, 2 * k:2 * k + 2], -1.5, 1.5)
        r = -jnp.linalg.norm(pos - goal, axis=-1)
        disc, ret = disc + gamma ** k * r, ret + r
    return pos, disc, ret


def _pm_evaluate(actor, key, n=64):
    pos, goal = _pm_reset(key, n)
    ret = jnp.zeros(n)
    for _ in range(T // CH):
        a = sac.deterministic_actions(actor, jnp.concatenate([pos, goal], -1))
        pos, _, r = _pm_chunk(pos, goal, a, PM_CFG.gamma)
        ret = ret + r
    return ret.mean()


def _pm_train(cfg, key):
    k0, k_env, k_warm, k_train, k_eval = jax.random.split(key, 5)
    state = sac.create(k0, O_PM, CH * A_PM, cfg)
    buf = replay.create(NE * (WARM + ITERS), O_PM, CH * A_PM, discounts=True)

    def collect(carry, key):
        state, buf, pos, goal, t = carry
        k_act, k_reset = jax.random.split(key)
        obs = jnp.concatenate([pos, goal], -1)
        a = sac.sample_actions(state.actor, k_act, obs)
        pos2, r, _ = _pm_chunk(pos, goal, a, cfg.gamma)
        tr = dict(obs=obs, actions=a, rewards=r, next_obs=jnp.concatenate([pos2, goal], -1), dones=jnp.zeros(NE),
                  discounts=jnp.full(NE, cfg.gamma ** CH))
        buf = replay.insert(buf, tr, NE)
        t = t + CH
        new_pos, new_goal = _pm_reset(k_reset, NE)
        end = t >= T
        return (state, buf, jnp.where(end, new_pos, pos2), jnp.where(end, new_goal, goal), jnp.where(end, 0, t)), None

    def train_step(carry, key):
        k_collect, k_update = jax.random.split(key)
        carry, _ = collect(carry, k_collect)
        def update(state, k):  # UTD per env step: CH updates per chunk decision
            k_s, k_u = jax.random.split(k)
            rows = replay.sample(carry[1], k_s, cfg.utd * cfg.batch_size)
            return sac._update(state, k_u, sac.as_utd_batches(rows, cfg.utd))

        state, metrics = jax.lax.scan(update, carry[0], jax.random.split(k_update, CH))
        return (state,) + carry[1:], metrics

    carry = (state, buf, *_pm_reset(k_env, NE), jnp.zeros((), jnp.int32))
    carry, _ = jax.lax.scan(collect, carry, jax.random.split(k_warm, WARM))
    before = _pm_evaluate(state.actor, k_eval)
    carry, metrics = jax.lax.scan(train_step, carry, jax.random.split(k_train, ITERS))
    return before, _pm_evaluate(carry[0].actor, k_eval), metrics


def test_chunked_sac_learns_point_mass_reach_over_2_seeds():
    before, after, m = jax.jit(jax.vmap(functools.partial(_pm_train, PM_CFG)))(
        jax.random.split(jax.random.PRNGKey(0), 2))
    before, after = np.asarray(before), np.asarray(after)
    assert (before < -10).all(), before
    assert (after > PM_THRESHOLD).all(), after  # open-loop chunks of 3 steps still reach the goal
    assert np.isfinite(np.asarray(m["critic_loss"])).all()
