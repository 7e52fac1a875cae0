"""Action chunks (issue #10 option): chunk-level transitions by hand, labelling with action_chunk 1 == today,
chunked offline runs (metadata, mismatch errors), per-row discounts in IQL, chunk execution modes, the
online batch mixes, and chunked SAC learning a point-mass reach."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rewind_jax.checkpoint import config_to_json
from rewind_jax.data.synthetic import synthetic_store
from rewind_jax.rl.labels import LabelConfig, label_store
from rewind_jax.reward.handle import RewardModel
from rewind_jax.reward.model import RewardModelConfig, init_params
from rewind_jax.rl import chunking, iql, online, replay
from rewind_jax.rl.offline import OfflineConfig, load_offline_checkpoint, train_offline

MODEL = RewardModelConfig(frame_dim=16, text_dim=8, d_model=32, num_heads=2, num_layers=1, ff_dim=64, head_dim=16)


def _hand_chunks(obs, actions, rewards, length, terminal, H, gamma):
    """Loops over the definition (REFERENCE §7 release chunks) for the real rows t < length."""
    rows = {k: [] for k in ("obs", "actions", "rewards", "next_obs", "dones", "discounts")}
    for t in range(length):
        h = min(H, length - t)
        chunk = [actions[min(t + k, length - 1)] for k in range(H)]  # pad: repeat the last real action
        rows["obs"].append(obs[t])
        rows["actions"].append(np.concatenate(chunk))
        rows["rewards"].append(sum(gamma ** k * rewards[t + k] for k in range(h)))
        rows["next_obs"].append(obs[t + h])
        rows["dones"].append(float(terminal and t + h == length))
        rows["discounts"].append(gamma ** h)
    return {k: np.asarray(v, np.float64) for k, v in rows.items()}


@pytest.mark.parametrize("terminal", [True, False])
def test_chunk_transitions_equal_hand_computation(terminal):
    rng = np.random.default_rng(0)
    T, L, H, gamma, O, A = 9, 7, 3, 0.9, 5, 2  # padded to T = 9 actions, 7 real
    obs = rng.normal(size=(T + 1, O)).astype(np.float32)
    actions = rng.uniform(-1, 1, (T, A)).astype(np.float32)
    rewards = rng.normal(size=T).astype(np.float32)
    want = _hand_chunks(obs, actions, rewards, L, terminal, H, gamma)
    for xp in (np, jnp):
        got = chunking.chunk_transitions(obs, actions, rewards, L, terminal, H, gamma, xp=xp)
        assert all(np.asarray(v).dtype == np.float32 and len(v) == T for v in got.values())
        for k, v in want.items():
            np.testing.assert_allclose(np.asarray(got[k])[:L], v, rtol=1e-6, atol=1e-6, err_msg=k)
    # spelled out for the last rows: t = 5 covers steps 5, 6 and pads entry 2 with a_6
    np.testing.assert_allclose(want["actions"][5], np.concatenate([actions[5], actions[6], actions[6]]))
    np.testing.assert_allclose(want["rewards"][5], rewards[5] + gamma * rewards[6], rtol=1e-6)
    np.testing.assert_allclose(want["next_obs"][5], obs[7])
    assert want["discounts"][5] == pytest.approx(gamma ** 2) and want["discounts"][0] == pytest.approx(gamma ** 3)
    np.testing.assert_array_equal(want["dones"], [0, 0, 0, 0, 1, 1, 1] if terminal else [0] * 7)  # t >= L - H
    np.testing.assert_allclose(want["next_obs"][:4], obs[3:7])  # next_obs = o_{t+H} inside the episode


def _release_buffer_chunks(rewards, length, terminal, H, bonus):
    """The release's chunked replay buffers, transcribed loop by loop (ActionChunkedReplayBuffer._get_samples,
    offline_replay_buffers.py:835-955, online; H5ReplayBuffer 500-602, offline, the same for a successful
    episode): a chunk's valid length ends at the first episode end inside it, invalid entries repeat the last
    valid reward less the success bonus, the rewards are summed undiscounted and 'dones' is a success inside
    the valid part. ``rewards`` hold the bonus on a successful episode's last step (as the online buffer
    stores them). -> (summed rewards, dones) of the rows t < length."""
    ends = [t == length - 1 for t in range(length)]
    out_r, out_d = [], []
    for t in range(length):
        window = [t + k for k in range(H)]
        end_in = [w < length and ends[w] for w in window]
        valid = (end_in.index(True) + 1) if any(end_in) else H
        success = terminal and any(end_in[:valid])
        last_valid = rewards[window[valid - 1]] - bonus * success
        out_r.append(sum(rewards[w] if k < valid else last_valid for k, w in enumerate(window)))
        out_d.append(float(success))
    return np.asarray(out_r, np.float64), np.asarray(out_d)


@pytest.mark.parametrize("terminal", [True, False])
@pytest.mark.parametrize("L", [2, 4, 9])
def test_release_chunk_return_equals_the_release_buffers(terminal, L):
    """chunk_return='release' (H = 4): the release's undiscounted, padded chunk sums with the bonus once, and
    gamma^H on every row, for episodes shorter than, as long as and longer than a chunk."""
    rng = np.random.default_rng(L)
    T, H, gamma, bonus, O, A = 9, 4, 0.9, 64.0, 3, 2
    obs = rng.normal(size=(T + 1, O)).astype(np.float32)
    actions = rng.uniform(-1, 1, (T, A)).astype(np.float32)
    rewards = rng.uniform(0, 1, T).astype(np.float32)
    if terminal:
        rewards[L - 1] += bonus
    want_r, want_d = _release_buffer_chunks(rewards.astype(np.float64), L, terminal, H, bonus)
    plain = chunking.chunk_transitions(obs, actions, rewards, L, terminal, H, gamma)
    for xp in (np, jnp):
        got = chunking.chunk_transitions(obs, actions, rewards, L, terminal, H, gamma, xp=xp,
                                         chunk_return="release", bonus=bonus)
        assert all(np.asarray(v).dtype == np.float32 and len(v) == T for v in got.values())
        np.testing.assert_allclose(np.asarray(got["rewards"])[:L], want_r, rtol=1e-6, atol=1e-5)
        np.testing.assert_array_equal(np.asarray(got["dones"])[:L], want_d)
        np.testing.assert_allclose(np.asarray(got["discounts"]), gamma ** H, rtol=1e-6)
        for k in ("obs", "actions", "next_obs", "dones"):  # only rewards and discounts follow the rule
            np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(plain[k]), err_msg=k)
    # spelled out: the last row covers one real step, its 3 padded entries repeat that step's reward
    last = rewards[L - 1] - (bonus if terminal else 0.0)
    assert want_r[L - 1] == pytest.approx(H * last + (bonus if terminal else 0.0), rel=1e-6)
    with pytest.raises(ValueError, match="chunk_return='sum'.*discounted.*release"):
        chunking.chunk_transitions(obs, actions, rewards, L, terminal, H, gamma, chunk_return="sum")


@pytest.fixture(scope="module")
def labelled():
    jax.config.update("jax_default_matmul_precision", "highest")
    store = synthetic_store(frame_dim=16, text_dim=8, num_tasks=2, demos_per_task=2, min_length=6, max_length=14)
    params = init_params(jax.random.PRNGKey(0), MODEL)
    success = np.array([True, False, True, False])[:store.num_trajectories]
    base = label_store(RewardModel.from_params(params, MODEL), store, LabelConfig(success_bonus=5.0), success=success)
    return store, params, success, base


def test_action_chunk_1_reproduces_single_step_transitions(labelled):
    store, params, success, (base, base_info) = labelled
    same, info = label_store(RewardModel.from_params(params, MODEL), store, LabelConfig(success_bonus=5.0, action_chunk=1), success=success,
                             gamma=0.5)
    assert sorted(same) == sorted(base) and "discounts" not in same
    for k in base:
        np.testing.assert_array_equal(same[k], base[k], err_msg=k)
    assert info["action_chunk"] == 1 and "chunk_gamma" not in info


def test_chunked_labels_are_discounted_sums_of_the_step_labels(labelled):
    store, params, success, (base, _) = labelled
    H, gamma = 4, 0.8
    ch, info = label_store(RewardModel.from_params(params, MODEL), store, LabelConfig(success_bonus=5.0, action_chunk=H), success=success,
                           gamma=gamma)
    assert info["action_chunk"] == H and info["chunk_gamma"] == gamma
    assert len(ch["rewards"]) == len(base["rewards"]) and ch["actions"].shape[1] == H * base["actions"].shape[1]
    for k in (0, 1):  # a successful and a failed demo
        rows = np.nonzero((base["traj"] == k) & (base["instruction"] == base["instruction"][base["traj"] == k][0]))[0]
        assert np.array_equal(ch["t"][rows], np.arange(len(rows)))
        L = len(rows)
        obs = np.concatenate([base["obs"][rows], base["next_obs"][rows[-1:]]])
        want = _hand_chunks(obs, base["actions"][rows], base["rewards"][rows], L, bool(success[k]), H, gamma)
        for key, v in want.items():
            np.testing.assert_allclose(ch[key][rows], v, rtol=1e-5, atol=1e-5, err_msg=f"traj {k} {key}")
        assert ch["dones"][rows].sum() == (min(H, L) if success[k] else 0)  # the last chunks reach the end
        # the success bonus is inside every chunk that reaches the last step, discounted by its position
        if success[k]:
            assert ch["rewards"][rows[-1]] == pytest.approx(base["rewards"][rows[-1]])


def test_offline_chunked_run_records_and_refuses_mismatches(labelled, tmp_path):
    store, params, success, _ = labelled
    H = 3
    icfg = iql.IQLConfig(hidden_dims=(16, 16), num_critics=2, batch_size=16, gamma=0.9)
    arrays, info = label_store(RewardModel.from_params(params, MODEL), store, LabelConfig(success_bonus=5.0, action_chunk=H), success=success,
                               gamma=0.9)
    off = OfflineConfig(steps=4, updates_per_call=2, log_every=2, ckpt_every=4, label=LabelConfig(action_chunk=H))
    with pytest.raises(ValueError, match="labelled with action_chunk=3, but the config asks for action_chunk=1"):
        train_offline(None, None, icfg, dataclasses.replace(off, label=LabelConfig()), str(tmp_path / "x"),
                      progress=False, transitions=(arrays, info))
    with pytest.raises(ValueError, match="discounted with gamma=0.9, but the RL gamma is 0.99"):
        train_offline(None, None, dataclasses.replace(icfg, gamma=0.99), off, str(tmp_path / "y"), progress=False,
                      transitions=(arrays, info))
    with pytest.raises(ValueError, match="action_chunk"):
        LabelConfig(action_chunk=0)
    out = str(tmp_path / "o")
    s = train_offline(None, None, icfg, off, out, progress=False, transitions=(arrays, info),
                      run_config={"iql": config_to_json(icfg)})
    assert s["step"] == 4 and np.isfinite(s["last/critic_loss"])
    state, _, cfg = load_offline_checkpoint(out)
    assert cfg["offline_dims"]["action_chunk"] == H and cfg["offline_dims"]["act_dim"] == H * 4
    assert iql.deterministic_actions(state.actor, jnp.asarray(arrays["obs"][:2])).shape == (2, H * 4)


def test_execute_chunks_open_loop_and_ensemble():
    N, H, A = 2, 3, 2
    rng = np.random.default_rng(1)
    preds = rng.uniform(-1, 1, (6, N, H * A)).astype(np.float32)
    ro = online.chunk_rollout_init(N, H, A)
    got = []
    for s in range(6):
        if s == 4:  # env 1 restarts its episode after step 3
            ro = online.reset_chunks(ro, jnp.array([False, True]))
        ro, a = online.execute_chunks(ro, jnp.asarray(preds[s]), mode="open_loop", m=0.0)
        got.append(np.asarray(a))
    c = preds.reshape(6, N, H, A)
    want0 = [c[0, 0, 0], c[0, 0, 1], c[0, 0, 2], c[3, 0, 0], c[3, 0, 1], c[3, 0, 2]]
    want1 = [c[0, 1, 0], c[0, 1, 1], c[0, 1, 2], c[3, 1, 0], c[4, 1, 0], c[4, 1, 1]]
    np.testing.assert_allclose([g[0] for g in got], want0)
    np.testing.assert_allclose([g[1] for g in got], want1)
    # ensemble mode == the numpy TemporalEnsembler, env by env
    ro = online.chunk_rollout_init(N, H, A)
    ref = [chunking.TemporalEnsembler(H, A, 0.3) for _ in range(N)]
    for s in range(6):
        ro, a = online.execute_chunks(ro, jnp.asarray(preds[s]), mode="ensemble", m=0.3)
        for i in range(N):
            ref[i].add(c[s, i])
            np.testing.assert_allclose(np.asarray(a[i]), ref[i].action(), rtol=1e-5, atol=1e-6)


def test_batch_mix_draws_the_stated_shares():
    O, A, C = 3, 2, 64
    buf = replay.create(C, O, A, discounts=True)
    for outcome in (0.0, 1.0):  # a failed then a successful episode; rewards mark the source
        tr = {"obs": jnp.zeros((16, O)), "actions": jnp.zeros((16, A)), "rewards": jnp.full(16, 1.0 + outcome),
              "next_obs": jnp.zeros((16, O)), "dones": jnp.zeros(16), "discounts": jnp.full(16, 0.5)}
        buf = replay.insert(buf, tr, 10 + 6 * int(outcome), outcome)
    offline = {"obs": jnp.zeros((40, O)), "actions": jnp.zeros((40, A)), "rewards": jnp.zeros(40),
               "next_obs": jnp.zeros((40, O)), "dones": jnp.zeros(40), "discounts": jnp.full(40, 0.25)}
    n, draws = 200, 50
    mix = jax.jit(functools.partial(online.sample_rows, n=n, batch_mix="offline_failure_success",
                                    fractions=(0.5, 0.25, 0.25)))
    counts = np.zeros(3)
    for d in range(draws):
        rows = mix(buf, offline, jax.random.PRNGKey(d))
        r = np.asarray(rows["rewards"])
        counts += [(r == 0).sum(), (r == 1).sum(), (r == 2).sum()]
        np.testing.assert_array_equal(np.asarray(rows["discounts"]), np.where(r == 0, 0.25, 0.5))
    np.testing.assert_allclose(counts / (n * draws), [0.5, 0.25, 0.25])
    uni = jax.jit(functools.partial(online.sample_rows, n=n, offline_ratio=0.5))
    r = np.concatenate([np.asarray(uni(buf, offline, jax.random.PRNGKey(d))["rewards"]) for d in range(draws)])
    assert (r == 0).mean() == 0.5  # offline share; the online half is uniform over the 26 online rows
    assert abs((r == 2).mean() / 0.5 - 16 / 26) < 0.05
    with pytest.raises(ValueError, match="offline_ratio"):
        online.OnlineConfig(batch_mix="offline_failure_success", offline_ratio=0.5)
    with pytest.raises(ValueError, match="batch_mix_fractions"):
        online.OnlineConfig(batch_mix_fractions=(0.5, 0.5, 0.5))
    with pytest.raises(ValueError, match="discounts"):
        replay.sample_by_outcome(buf, {k: v for k, v in offline.items() if k != "discounts"}, jax.random.PRNGKey(0), 8)


def test_release_chunk_labels_record_their_rule_and_refuse_a_mismatch(labelled, tmp_path):
    """LabelConfig.chunk_return='release': the release's chunk sums of the per-step labels (bonus once),
    discount gamma (its IQL), recorded in the info; an offline run asking for the other rule is refused."""
    store, params, success, (base, _) = labelled
    H, gamma, bonus = 3, 0.9, 5.0
    lab = LabelConfig(success_bonus=bonus, action_chunk=H, chunk_return="release")
    ch, info = label_store(RewardModel.from_params(params, MODEL), store, lab, success=success, gamma=gamma)
    assert info["chunk_return"] == "release" and info["chunk_gamma"] == gamma
    np.testing.assert_allclose(ch["discounts"], gamma, rtol=1e-7)
    for k in (0, 1):  # a successful and a failed demo
        rows = np.nonzero((base["traj"] == k) & (base["instruction"] == base["instruction"][base["traj"] == k][0]))[0]
        want_r, want_d = _release_buffer_chunks(base["rewards"][rows].astype(np.float64), len(rows),
                                                bool(success[k]), H, bonus)
        np.testing.assert_allclose(ch["rewards"][rows], want_r, rtol=1e-5, atol=1e-5, err_msg=f"traj {k}")
        np.testing.assert_array_equal(ch["dones"][rows], want_d)
    _, disc_info = label_store(RewardModel.from_params(params, MODEL), store,
                               dataclasses.replace(lab, chunk_return="discounted"), success=success, gamma=gamma)
    assert disc_info["chunk_return"] == "discounted"
    icfg = iql.IQLConfig(hidden_dims=(16, 16), num_critics=2, batch_size=16, gamma=gamma)
    off = OfflineConfig(steps=2, updates_per_call=2, log_every=2, ckpt_every=2, label=LabelConfig(action_chunk=H))
    with pytest.raises(ValueError, match="chunk_return='release', but --offline.label.chunk-return is 'discounted'"):
        train_offline(None, None, icfg, off, str(tmp_path / "x"), progress=False, transitions=(ch, info))
    with pytest.raises(ValueError, match="chunk_return"):
        LabelConfig(chunk_return="sum")
    s = train_offline(None, None, icfg, dataclasses.replace(off, label=lab), str(tmp_path / "o"), progress=False,
                      transitions=(ch, info))
    assert s["step"] == 2 and np.isfinite(s["last/critic_loss"])
    # mixed into online batches under --online.chunk-return release, the offline rows get gamma^H (the
    # release's RLPD update); the other rule is refused
    from rewind_jax.rl.labels import save_transitions
    from rewind_jax.rl.online.loop import _offline_rows

    (tmp_path / "t").mkdir()
    save_transitions(str(tmp_path / "t" / "transitions.h5"), ch, info)
    ocfg = online.OnlineConfig(action_chunk=H, chunk_return="release", offline_ratio=0.5)
    rows = _offline_rows(str(tmp_path / "t"), ocfg, gamma)
    np.testing.assert_allclose(np.asarray(rows["discounts"]), gamma ** H, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(rows["rewards"]), ch["rewards"])
    with pytest.raises(ValueError, match="chunk_return='release', but --online.chunk-return is 'discounted'"):
        _offline_rows(str(tmp_path / "t"), dataclasses.replace(ocfg, chunk_return="discounted"), gamma)
