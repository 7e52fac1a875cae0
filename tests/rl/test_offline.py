"""Offline phase: labelling is the per-prefix reward (+ bonus), transitions line up, IQL runs, resumes
bit-for-bit and restores the same actor."""

import dataclasses
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rewind_jax.data.synthetic import synthetic_store
from rewind_jax.reward.handle import RewardModel
from rewind_jax.reward.model import ReWiNDTransformer, RewardModelConfig, clip_indices, init_params
from rewind_jax.reward.sampler import ClipSamplerConfig
from rewind_jax.reward.trainer import RewardTrainConfig, train_reward
from rewind_jax.rl.labels import LabelConfig, label_store, load_transitions, read_transitions_info, save_transitions
from rewind_jax.rl import iql
from rewind_jax.rl.offline import OfflineConfig, load_offline_checkpoint, train_offline

from tests.paths import ROOT  # noqa: E402  (the repo root)
MODEL = RewardModelConfig(frame_dim=16, text_dim=8, d_model=32, num_heads=2, num_layers=1, ff_dim=64,
                          head_dim=16)
IQL = iql.IQLConfig(hidden_dims=(32, 32), num_critics=4, batch_size=32)
OFF = OfflineConfig(steps=40, updates_per_call=10, log_every=10, ckpt_every=20, label=LabelConfig(success_bonus=5.0))


@pytest.fixture(scope="module")
def store():
    return synthetic_store(frame_dim=16, text_dim=8, num_tasks=3, demos_per_task=2, min_length=6, max_length=20)


def _direct_reward(params, frames, text):
    """R(o_0..o_t, z) for every t, one model call per prefix."""
    model = ReWiNDTransformer(MODEL)
    out = []
    for t in range(len(frames)):
        L = t + 1
        clip = frames[np.asarray(clip_indices(L, 16))]
        pred = model.apply({"params": params}, clip[None], text[None], deterministic=True)[0]
        out.append(float(pred[min(L, 16) - 1]))
    return np.array(out)


def test_labels_match_direct_prefix_rewards(store):
    jax.config.update("jax_default_matmul_precision", "highest")
    params = init_params(jax.random.PRNGKey(0), MODEL)
    arrays, info = label_store(RewardModel.from_params(params, MODEL), store, LabelConfig(success_bonus=7.0))
    n_instr = store.instr_count[store.traj_task]
    assert len(arrays["rewards"]) == int(np.sum((store.lengths - 1) * n_instr)) == info["num_transitions"]
    E, D = store.text_dim, store.frame_dim
    assert arrays["obs"].shape[1] == E + D + 4
    for k in (0, 3):
        sel = np.nonzero(arrays["traj"] == k)[0]
        instr_rows = np.unique(arrays["instruction"][sel])
        assert len(instr_rows) == n_instr[k]
        i = instr_rows[-1]
        rows = sel[arrays["instruction"][sel] == i]
        rows = rows[np.argsort(arrays["t"][rows])]
        frames = store.trajectory(k)
        direct = _direct_reward(params, frames, store.instructions[i])
        expect = direct[1:].copy()  # action t is rewarded with the progress at frame t + 1
        expect[-1] += 7.0  # bonus on the last action only
        np.testing.assert_allclose(arrays["rewards"][rows], expect, atol=1e-5)
        assert arrays["dones"][rows].tolist() == [0.0] * (len(rows) - 1) + [1.0]
        np.testing.assert_array_equal(arrays["next_obs"][rows[:-1]], arrays["obs"][rows[1:]])
        np.testing.assert_allclose(arrays["obs"][rows, :E], np.broadcast_to(store.instructions[i], (len(rows), E)))
        np.testing.assert_allclose(arrays["obs"][rows, E:E + D], frames[:-1], atol=1e-6)
        o = store.offsets[k]
        np.testing.assert_allclose(arrays["obs"][rows, E + D:], store.proprio[o:o + len(rows)])
        np.testing.assert_allclose(arrays["next_obs"][rows[-1], E:E + D], frames[-1], atol=1e-6)
        np.testing.assert_array_equal(arrays["actions"][rows], store.actions[o:o + len(rows)])


def test_paper_reward_frame_labels_action_t_with_the_progress_at_frame_t(store):
    """--offline.label.reward-frame current (the paper's r_t = R(o_1:t, z)): action t gets the progress of the
    prefix ending at the frame it is taken from; recorded in the info; the default is the release's t + 1."""
    jax.config.update("jax_default_matmul_precision", "highest")
    params = init_params(jax.random.PRNGKey(0), MODEL)
    rm = RewardModel.from_params(params, MODEL)
    cur, info = label_store(rm, store, LabelConfig(success_bonus=7.0, reward_frame="current"))
    nxt, info_n = label_store(rm, store, LabelConfig(success_bonus=7.0))
    assert info["reward_frame"] == "current" and info_n["reward_frame"] == "next"
    for k in (0, 3):
        rows = np.nonzero((cur["traj"] == k) & (cur["instruction"] == cur["instruction"][cur["traj"] == k][0]))[0]
        rows = rows[np.argsort(cur["t"][rows])]
        direct = _direct_reward(params, store.trajectory(k), store.instructions[cur["instruction"][rows[0]]])
        expect = direct[:-1].copy()  # action t: the progress at frame t (the 1-frame prefix for t = 0)
        expect[-1] += 7.0
        np.testing.assert_allclose(cur["rewards"][rows], expect, atol=1e-5)
        np.testing.assert_allclose(cur["rewards"][rows[1:-1]], nxt["rewards"][rows[:-2]], atol=1e-6)  # one frame on
        for key in ("obs", "actions", "next_obs", "dones"):
            np.testing.assert_array_equal(cur[key], nxt[key])
    with pytest.raises(ValueError, match="reward_frame"):
        LabelConfig(reward_frame="previous")


def test_failed_trajectories_get_no_bonus(store):
    params = init_params(jax.random.PRNGKey(0), MODEL)
    succ = np.zeros(store.num_trajectories, bool)
    a, _ = label_store(RewardModel.from_params(params, MODEL), store, LabelConfig(success_bonus=100.0), success=succ)
    assert a["rewards"].max() <= 1.0 and a["dones"].sum() == 0


def test_sparse_labels_are_the_bonus_on_the_last_step_of_successful_demos(store):
    """The Sparse / Pre-train baselines' labels: exactly the bonus on the last action of each successful
    trajectory, 0 elsewhere; everything but the rewards as in the ReWiND labelling; no reward model."""
    from rewind_jax.rl.offline import build_transitions
    params = init_params(jax.random.PRNGKey(0), MODEL)
    succ = np.arange(store.num_trajectories) % 3 != 1  # a mix of successful and failed trajectories
    dense, _ = label_store(RewardModel.from_params(params, MODEL), store, LabelConfig(success_bonus=7.0), success=succ)
    sparse, info = label_store(None, store, LabelConfig(success_bonus=7.0, reward_source="sparse"),
                               success=succ)
    assert info["reward_source"] == "sparse" and info["success_bonus"] == 7.0
    last = np.zeros(len(sparse["rewards"]), bool)
    starts = np.flatnonzero(np.diff(np.concatenate([[-1], sparse["traj"] * 1000 + sparse["instruction"]])))
    last[np.concatenate([starts[1:], [len(last)]]) - 1] = True  # the last action of every (trajectory, text)
    want = np.where(last & succ[sparse["traj"]], 7.0, 0.0).astype(np.float32)
    np.testing.assert_array_equal(sparse["rewards"], want)
    assert (sparse["rewards"] == 7.0).sum() == sum(int(store.instr_count[store.traj_task[k]]) for k in np.flatnonzero(succ))
    for k in dense:
        if k != "rewards":
            np.testing.assert_array_equal(sparse[k], dense[k], err_msg=k)
    np.testing.assert_array_equal(sparse["dones"], want / 7.0)  # terminal exactly where the bonus is
    # the offline phase labels sparse without a reward run
    cfg = dataclasses.replace(OFF, label=LabelConfig(success_bonus=7.0, reward_source="sparse"))
    arrays, info = build_transitions(None, store, cfg)
    assert info["reward_source"] == "sparse" and info["reward_ckpt"] is None
    np.testing.assert_array_equal(np.unique(arrays["rewards"]), [0.0, 7.0])
    with pytest.raises(ValueError, match="needs reward_ckpt"):
        build_transitions(None, store, OFF)
    with pytest.raises(ValueError, match="needs the reward model"):
        label_store(None, store, LabelConfig())
    with pytest.raises(ValueError, match="reward_source"):
        LabelConfig(reward_source="dense")


def test_transitions_round_trip(store, tmp_path):
    params = init_params(jax.random.PRNGKey(0), MODEL)
    arrays, info = label_store(RewardModel.from_params(params, MODEL), store)
    save_transitions(str(tmp_path / "t.h5"), arrays, {**info, "reward_ckpt": "x"})
    b, info2 = load_transitions(str(tmp_path / "t.h5"))
    for k in arrays:
        np.testing.assert_array_equal(arrays[k], b[k])
    assert info2["reward_ckpt"] == "x"


@pytest.fixture(scope="module")
def reward_run(store, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("reward"))
    train_reward(MODEL, ClipSamplerConfig(batch_size=16), RewardTrainConfig(steps=4, eval_every=4, steps_per_call=2,
                 log_every=2), store, out, progress=False)
    return out


def test_offline_resume_and_restore(store, reward_run, tmp_path):
    a = train_offline(reward_run, store, IQL, OFF, str(tmp_path / "a"), progress=False,
                      run_config={"iql": {"hidden_dims": [32, 32], "num_critics": 4, "batch_size": 32}})
    assert a["step"] == 40 and np.isfinite(a["last/critic_loss"])
    assert os.path.exists(tmp_path / "a" / "transitions.h5")
    # the labels carry the bonus they were made with (the online phase checks its own against it)
    assert read_transitions_info(str(tmp_path / "a" / "transitions.h5"))["success_bonus"] == OFF.label.success_bonus
    rc = {"iql": {"hidden_dims": [32, 32], "num_critics": 4, "batch_size": 32}}
    train_offline(reward_run, store, IQL, OFF, str(tmp_path / "b"), progress=False, stop_after=20, run_config=rc)
    b = train_offline(reward_run, store, IQL, OFF, str(tmp_path / "b"), progress=False, resume=True, run_config=rc)
    assert b["step"] == 40
    sa, cfg_a, _ = load_offline_checkpoint(str(tmp_path / "a"))
    sb, _, _ = load_offline_checkpoint(str(tmp_path / "b"))
    assert cfg_a == IQL
    for x, y in zip(jax.tree_util.tree_leaves(sa.actor.params), jax.tree_util.tree_leaves(sb.actor.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # a run resumes under another merged_passes (a speed setting: the same function to float rounding)
    train_offline(reward_run, store, IQL, OFF, str(tmp_path / "c"), progress=False, stop_after=20, run_config=rc)
    merged = dataclasses.replace(IQL, merged_passes="actor+targets")
    c = train_offline(reward_run, store, merged, OFF, str(tmp_path / "c"), progress=False, resume=True, run_config=rc)
    assert c["step"] == 40
    sc, _, _ = load_offline_checkpoint(str(tmp_path / "c"))
    for x, y in zip(jax.tree_util.tree_leaves(sa.critic.params), jax.tree_util.tree_leaves(sc.critic.params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-5)
    obs, _ = load_transitions(str(tmp_path / "a" / "transitions.h5"))
    acts = iql.deterministic_actions(sa.actor, jnp.asarray(obs["obs"][:8]))
    assert acts.shape == (8, 4) and np.all(np.abs(np.asarray(acts)) < 1)


def test_offline_learns_to_imitate_better_than_init(store, reward_run, tmp_path):
    cfg = OfflineConfig(steps=600, updates_per_call=300, log_every=300, ckpt_every=600)
    rc = {"iql": {"hidden_dims": [32, 32], "num_critics": 4, "batch_size": 32}}
    train_offline(reward_run, store, IQL, cfg, str(tmp_path / "o"), progress=False, run_config=rc)
    st, _, _ = load_offline_checkpoint(str(tmp_path / "o"))
    data, _ = load_transitions(str(tmp_path / "o" / "transitions.h5"))
    init = iql.create(jax.random.PRNGKey(0), data["obs"].shape[1], 4, IQL)
    err = lambda s: float(np.mean((np.asarray(iql.deterministic_actions(s.actor, data["obs"])) - data["actions"]) ** 2))
    assert err(st) < 0.5 * err(init)  # AWR with near-uniform weights is close to behaviour cloning here


def test_cli_offline_needs_reward_ckpt(tmp_path):
    r = subprocess.run([sys.executable, "train.py", "--preset", "tiny", "--phase", "offline", "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode != 0 and "--reward-ckpt" in r.stderr


def test_offline_refuses_a_folder_with_checkpoints_before_labelling(store, tmp_path):
    from rewind_jax.checkpoint import CheckpointError
    out = tmp_path / "o"
    (out / "checkpoints" / "last" / "20").mkdir(parents=True)
    sparse = dataclasses.replace(OFF, label=LabelConfig(success_bonus=5.0, reward_source="sparse"))
    with pytest.raises(CheckpointError, match="already holds checkpoints; pass --resume or choose another --out"):
        train_offline(None, store, IQL, sparse, str(out), progress=False)
    assert not (out / "transitions.h5").exists() and not (out / "config.json").exists()
