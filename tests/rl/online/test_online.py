"""Online phase: episode-end labelling, warm start, IQL -> SAC, resume, end-to-end MetaWorld reach smoke run.

Tiny networks, the `state` frame encoder (state-pad-64) and MetaWorld with render=False; the reward and
offline run folders are written directly (a random-init reward model and IQL state in the on-disk
format the loaders read), so only the online loop itself is compiled here.
"""

import dataclasses
import json
import logging
import os
import re
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.tree_utils import leaves_close

from rewind_jax.checkpoint import RunCheckpoints, config_to_json
from rewind_jax.envs.metaworld import MetaWorldConfig
from rewind_jax.eval.curves import collect_online_evals
from rewind_jax.rl.labels import load_transitions, save_transitions
from rewind_jax.reward.model import RewardModelConfig, prefix_rewards
from rewind_jax.reward.trainer import RewardTrainConfig, create_state, load_reward_checkpoint
from rewind_jax.rl import iql, online, replay as rb, sac
from rewind_jax.rl.offline import load_offline_checkpoint

W, E, P, A = 64, 384, 4, 4
O = E + W + P
H = 24  # short horizon: episodes end inside the few hundred steps
MODEL = RewardModelConfig(frame_dim=W, text_dim=E, d_model=32, num_heads=2, num_layers=1, ff_dim=64, head_dim=16)
ICFG = iql.IQLConfig(hidden_dims=(32, 32), num_critics=4, batch_size=32)
SCFG = sac.SACConfig(hidden_dims=(32, 32), num_critics=4, batch_size=32)
ENV = MetaWorldConfig(render=False, horizon=H)
CFG = online.OnlineConfig(task="reach", env_steps=144, warm_start_steps=48, num_envs=2, num_workers=0,
                          eval_every=72, eval_episodes=2, log_every=48, ckpt_every=72, success_bonus=10.0,
                          replay_capacity=512)


def make_runs(root):
    """A reward run (state-pad-64 / MiniLM metadata) and an offline run (IQL state + transitions.h5)."""
    r_dir, o_dir = os.path.join(root, "r"), os.path.join(root, "o")
    tc = RewardTrainConfig()
    rc = {"model": config_to_json(MODEL), "reward": config_to_json(tc),
          "data_metadata": {"frame_encoder": f"state-pad-{W}", "text_encoder": "minilm-l6-meanpool"}}
    ck = RunCheckpoints(r_dir, rc)
    ck.save_last(0, create_state(MODEL, tc))
    ck.close()
    state = iql.create(jax.random.PRNGKey(7), O, A, ICFG)
    oc = {"iql": config_to_json(ICFG), "reward_ckpt": r_dir,
          "offline_dims": {"obs_dim": O, "act_dim": A, "obs_layout": {"instruction": E, "frame": W, "proprio": P}}}
    ck = RunCheckpoints(o_dir, oc)
    ck.save_last(0, {"iql": state, "rng": jax.random.PRNGKey(0)})
    ck.close()
    rng = np.random.default_rng(0)
    arrays = {"obs": rng.normal(size=(64, O)).astype(np.float32), "actions": rng.uniform(-1, 1, (64, A)).astype(np.float32),
              "rewards": rng.normal(size=64).astype(np.float32), "next_obs": rng.normal(size=(64, O)).astype(np.float32),
              "dones": np.zeros(64, np.float32)}
    save_transitions(os.path.join(o_dir, "transitions.h5"), arrays,
                     {"obs_layout": {"instruction": E, "frame": W, "proprio": P},
                      "store_metadata": {"frame_encoder": f"state-pad-{W}"}, "reward_ckpt": r_dir})
    return r_dir, o_dir


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("online"))
    r_dir, o_dir = make_runs(root)
    full = os.path.join(root, "full")
    summary = online.train_online("reach", r_dir, o_dir, SCFG, CFG, full, progress=False, env_config=ENV)
    return {"root": root, "r": r_dir, "o": o_dir, "full": full, "summary": summary}



def test_end_to_end_reach_smoke(runs):
    s = runs["summary"]
    assert s["env_step"] == 144 and s["episodes"] == 144 // H  # no success with a random policy: all truncate
    assert s["updates"] == (144 - 48) // 1  # one SAC update (4 critic steps) per env step after warm start
    assert set(s["timing"]) >= {"env", "encode", "act", "label", "update", "eval"}
    evals = collect_online_evals([runs["full"]])
    assert list(evals) == [("reach", 0)] and [e[0] for e in evals[("reach", 0)]] == [0, 72, 144]
    lines = [json.loads(l) for l in open(os.path.join(runs["full"], "metrics.jsonl"))]
    train = [l for l in lines if "perf/env_steps_per_s" in l]
    assert [l["env_step"] for l in train] == [48, 96, 144]
    assert all(np.isfinite(l["critic_loss"]) for l in train[1:]) and "time/update_frac" in train[-1]
    assert all("eval/reward_return" in l for l in lines if "eval/success" in l)
    state, cfg = online.load_online_state(runs["full"])
    assert int(state["replay"].size) == 144 and int(state["sac"].step) == 96
    assert cfg["online_dims"]["frame_encoder"] == f"state-pad-{W}"


def test_episode_end_labels_equal_per_step_rewards(runs):
    state, cfg = online.load_online_state(runs["full"])
    params, model_cfg, _ = load_reward_checkpoint(runs["r"], "best")
    buf = state["replay"]
    text = np.asarray(buf.obs[0, :E])
    # the first inserted episode: rows 0..H-1; frames o_0..o_H are in obs / next_obs
    frames = np.concatenate([np.asarray(buf.obs[:H, E:E + W]), np.asarray(buf.next_obs[H - 1:H, E:E + W])])
    np.testing.assert_allclose(buf.next_obs[:H - 1], buf.obs[1:H])  # contiguous transitions
    step_fn = jax.jit(lambda f, n: prefix_rewards(params, f, n, jnp.asarray(text[None]), cfg=model_cfg))
    per_step = []
    for t in range(H):  # what the reward model says right after step t, seeing only o_0..o_{t+1}
        seen = np.zeros_like(frames)
        seen[:t + 2] = frames[:t + 2]  # future frames zeroed (one compiled shape for all t)
        per_step.append(float(step_fn(jnp.asarray(seen[None]), jnp.array([t + 2]))[0, t + 1]))
    np.testing.assert_allclose(np.asarray(buf.rewards[:H]), per_step, rtol=1e-5, atol=1e-6)
    assert float(jnp.abs(buf.dones[:144]).sum()) == 0.0  # truncated episodes are not terminal
    assert float(np.std(per_step)) > 0  # a real signal, not a constant

    # success: bonus once, on the success step, which is also the only terminal transition
    L = 10
    ep = online.empty_episodes(1, H, W, O, A)
    ep = ep.replace(frames=ep.frames.at[0, :H + 1].set(jnp.asarray(frames)),
                    obs=ep.obs.at[0, :H].set(buf.obs[:H]).at[0, H].set(buf.next_obs[H - 1]),
                    actions=ep.actions.at[0].set(buf.actions[:H]))
    for source, expect in (("rewind", np.array(per_step[:L])), ("sparse", np.zeros(L))):
        empty = rb.create(64, O, A)
        new, r = online._finish_episode_jit(empty, ep, 0, L, True, jnp.asarray(text), params, model_cfg=model_cfg,
                                            source=source, bonus=10.0)
        expect = expect.copy()
        expect[-1] += 10.0
        np.testing.assert_allclose(np.asarray(new.rewards[:L]), expect, rtol=1e-5, atol=1e-5)
        assert int(new.size) == L and float(jnp.abs(new.rewards[L:]).sum()) == 0.0
        np.testing.assert_array_equal(np.asarray(new.dones[:L]), np.eye(L)[-1])
        assert np.all(np.asarray(new.success[:L]) == 1.0)
        assert int((np.asarray(r) >= 10.0 - 1e-6).sum()) == 1
    # --online.reward-frame current (the paper's R(o_1:t, z_new)): action t gets the progress at frame t,
    # i.e. action t + 1 of the default gets action t's reward, and action 0 the 1-frame prefix's
    one = float(step_fn(jnp.asarray(np.where(np.arange(H + 1)[:, None] < 1, frames, 0)[None]), jnp.array([1]))[0, 0])
    cur, _ = online._finish_episode_jit(rb.create(64, O, A), ep, 0, L, True, jnp.asarray(text), params,
                                        model_cfg=model_cfg, source="rewind", bonus=10.0, reward_frame="current")
    expect = np.array([one] + per_step[:L - 1])
    expect[-1] += 10.0
    np.testing.assert_allclose(np.asarray(cur.rewards[:L]), expect, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="reward_frame"):
        online.OnlineConfig(reward_frame="previous")


def test_warm_start_acts_with_pretrained_actor_and_does_not_update(runs):
    out = os.path.join(runs["root"], "warm")
    cfg = dataclasses.replace(CFG, env_steps=40, warm_start_steps=40, num_envs=1, eval_episodes=0,
                              ckpt_every=40, log_every=40)
    s = online.train_online("reach", runs["r"], runs["o"], SCFG, cfg, out, progress=False, env_config=ENV)
    assert s["updates"] == 0
    state, _ = online.load_online_state(out)
    pre, _, _ = load_offline_checkpoint(runs["o"])
    assert int(state["sac"].step) == 0
    assert leaves_close(state["sac"].actor.params, pre.actor.params, atol=0)
    assert leaves_close(state["sac"].critic.params, pre.critic.params, atol=0)
    buf = state["replay"]
    assert int(buf.size) == H  # one finished episode (the second is in progress)
    keys = online.run_keys(cfg.seed)
    for t in range(H):  # row t = env step t of the single env: the pre-trained actor's sampled action
        a = sac.sample_actions(pre.actor, jax.random.fold_in(keys["act"], t), buf.obs[t:t + 1])
        np.testing.assert_allclose(np.asarray(buf.actions[t]), np.asarray(a[0]), atol=1e-6)


def test_iql_to_sac_restores_actor_outputs(runs):
    pre, _, _ = load_offline_checkpoint(runs["o"])
    obs = jax.random.normal(jax.random.PRNGKey(3), (16, O))
    st = sac.create(jax.random.PRNGKey(0), O, A, SCFG, actor_params=pre.actor.params,
                    critic_params=pre.critic.params, target_critic_params=pre.target_critic_params)
    ref = sac.deterministic_actions(pre.actor, obs)
    np.testing.assert_allclose(sac.deterministic_actions(st.actor, obs), ref, atol=1e-6)
    q_pre = pre.critic.apply_fn({"params": pre.critic.params}, obs, ref)
    np.testing.assert_allclose(st.critic.apply_fn({"params": st.critic.params}, obs, ref), q_pre, atol=1e-6)
    # and through the online run folder, before any update (the step-0 'best' policy)
    actor, _, _ = online.load_online_checkpoint(runs["full"], "best")
    np.testing.assert_allclose(sac.deterministic_actions(actor, obs), ref, atol=1e-6)


def test_resume_after_stop_matches_uninterrupted(runs, caplog):
    out = os.path.join(runs["root"], "resumed")
    first = online.train_online("reach", runs["r"], runs["o"], SCFG, CFG, out, progress=False, env_config=ENV,
                                stop_after=100)  # 50 iterations: both envs 2 steps into their 3rd episode
    assert first["env_step"] == 100
    part, _ = online.load_online_state(out)
    assert list(np.asarray(part["loop"]["t"])) == [100 // 2 - 2 * H] * 2
    with pytest.raises(Exception, match="--resume"):
        online.train_online("reach", runs["r"], runs["o"], SCFG, CFG, out, progress=False, env_config=ENV)
    with jax.log_compiles(True), caplog.at_level(logging.WARNING):
        done = online.train_online("reach", runs["r"], runs["o"], SCFG, CFG, out, progress=False, env_config=ENV,
                                   resume=True)
    assert done["env_step"] == 144 and done["updates"] == runs["summary"]["updates"]
    # the restored state is placed like a fresh run's, and the frame encoder is reused, so the resumed
    # run compiles none of the loop's functions again (only the small ops that restore partial episodes)
    compiled = set(re.findall(r"Compiling jit\(([^)]*)\)", caplog.text))
    assert compiled, "jax.log_compiles gave no records: the check below would pass vacuously"
    assert not compiled & {"_act", "_record_step", "_start_episodes", "_finish_episodes", "_train_n", "<lambda>"}, compiled
    a, _ = online.load_online_state(runs["full"])
    b, _ = online.load_online_state(out)
    assert leaves_close(a["replay"], b["replay"], atol=1e-5)
    assert leaves_close(a["sac"].actor.params, b["sac"].actor.params, atol=1e-4)
    assert leaves_close(a["sac"].critic.params, b["sac"].critic.params, atol=1e-4)
    ea, eb = collect_online_evals([runs["full"]]), collect_online_evals([out])
    assert [s for s, _ in ea[("reach", 0)]] == [s for s, _ in eb[("reach", 0)]]
    ra = [json.loads(l) for l in open(os.path.join(runs["full"], "metrics.jsonl")) if "eval/env_return" in l]
    rb_ = [json.loads(l) for l in open(os.path.join(out, "metrics.jsonl")) if "eval/env_return" in l]
    np.testing.assert_allclose([r["eval/env_return"] for r in ra], [r["eval/env_return"] for r in rb_], rtol=1e-4)


def test_config_and_encoder_errors(runs):
    with pytest.raises(ValueError, match="reward_source"):
        online.OnlineConfig(reward_source="dense")
    with pytest.raises(ValueError, match="was trained on 'state-pad-64'"):
        online.frame_encoder_for("dinov2", f"state-pad-{W}", W)
    with pytest.raises(ValueError, match="768-D embeddings"):
        online.frame_encoder_for("state", "state-pad-768", W)
    with pytest.raises(ValueError, match="needs reward_ckpt"):
        online.train_online("reach", None, runs["o"], SCFG, CFG, os.path.join(runs["root"], "x"), progress=False,
                            env_config=ENV)


def test_online_bonus_must_be_the_offline_labels_bonus(runs, tmp_path):
    """The offline labels record their success bonus (transitions.h5 info); the online phase refuses another
    bonus, naming both fields and values, unless told to (check_success_bonus=False); 'env' rewards add none."""
    o_dir = str(tmp_path / "o7")
    shutil.copytree(runs["o"], o_dir)
    t_path = os.path.join(o_dir, "transitions.h5")
    arrays, info = load_transitions(t_path)
    save_transitions(t_path, arrays, {**info, "success_bonus": 7.0})
    refused = str(tmp_path / "refused")
    with pytest.raises(ValueError, match=r"success_bonus=7\.0 \(offline\.label\.success_bonus\), but "
                                         r"OnlineConfig\.success_bonus is 10\.0 \(--online\.success-bonus\)"):
        online.train_online("reach", runs["r"], o_dir, SCFG, CFG, refused, progress=False, env_config=ENV)
    assert not os.path.exists(os.path.join(refused, "config.json"))  # refused before the run folder is made
    one_step = dataclasses.replace(CFG, env_steps=2, warm_start_steps=2, eval_episodes=0, log_every=2, ckpt_every=2)
    for i, cfg in enumerate([dataclasses.replace(one_step, success_bonus=7.0),
                             dataclasses.replace(one_step, check_success_bonus=False),
                             dataclasses.replace(one_step, reward_source="env")]):
        s = online.train_online("reach", runs["r"], o_dir, SCFG, cfg, str(tmp_path / f"ok{i}"), progress=False,
                                env_config=ENV)
        assert s["env_step"] == 2


def test_instruction_store_gives_the_text_encoders_embedding(tmp_path):
    from rewind_jax.data.metaworld import load_instructions
    from rewind_jax.data.store import TrajectoryStore
    from rewind_jax.encoders import load_text_encoder
    te = load_text_encoder()
    canon = load_instructions()["tasks"]["reach-wall"]["canonical"]
    texts = ["push the puck to the goal", canon]
    emb = np.asarray(te(texts), np.float32)
    path = str(tmp_path / "eval.emb.h5")
    TrajectoryStore.build([np.zeros((4, W), np.float32)] * 2, ["push", "reach-wall"],
                          {"push": emb[:1], "reach-wall": emb[1:]}, {"push": texts[:1], "reach-wall": texts[1:]},
                          metadata={"frame_encoder": f"state-pad-{W}", "text_encoder": te.name}).save(path)
    got_text, got = online.instruction_embedding("reach-wall", store=path, trained_on=te.name)
    want_text, want = online.instruction_embedding("reach-wall", trained_on=te.name)
    assert got_text == want_text == canon
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert np.abs(got - emb[0]).max() > 1e-2  # the row of this instruction, not the first row
    with pytest.raises(ValueError, match="has no 'open the window'"):
        online.instruction_embedding("reach-wall", "open the window", store=path)
    with pytest.raises(ValueError, match="made by text encoder"):
        online.instruction_embedding("reach-wall", store=path, trained_on="minilm-l12-meanpool")


@pytest.mark.parametrize("chunk", [1, 3])
def test_batched_episode_finish_equals_sequential_finishes(runs, chunk):
    """The loop labels all envs that ended at one step in one call (_finish_episodes, K padded to a power of
    2): same replay rows, in the same order, as one _finish_episode per env, for mixed lengths/successes."""
    params, model_cfg, _ = load_reward_checkpoint(runs["r"], "best")
    rng = np.random.default_rng(3)
    n = 5
    ep = online.empty_episodes(n, H, W, O, A)
    ep = ep.replace(frames=jnp.asarray(rng.normal(size=ep.frames.shape), jnp.float32),
                    obs=jnp.asarray(rng.normal(size=ep.obs.shape), jnp.float32),
                    actions=jnp.asarray(rng.uniform(-1, 1, ep.actions.shape), jnp.float32),
                    env_rewards=jnp.asarray(rng.normal(size=ep.env_rewards.shape), jnp.float32))
    text = jnp.asarray(rng.normal(size=E), jnp.float32)
    idx, lengths, succ = np.array([4, 0, 2]), np.array([H, 7, 13]), np.array([False, True, True])
    act_w = chunk * A
    kw = dict(model_cfg=model_cfg, source="rewind", bonus=10.0, chunk=chunk, gamma=0.9)
    seq = rb.create(256, O, act_w, discounts=chunk > 1)
    seq_r = []
    for i, L, s in zip(idx, lengths, succ):
        seq, r = online._finish_episode_jit(seq, ep, int(i), int(L), bool(s), text, params, **kw)
        seq_r.append(np.asarray(r))
    pad = lambda a, v=0: np.concatenate([a, np.full(1, v, a.dtype)])  # noqa: E731  (K = 4: one padding entry)
    bat, bat_r = online._finish_episodes_jit(rb.create(256, O, act_w, discounts=chunk > 1), ep,
                                             jnp.asarray(pad(idx)), jnp.asarray(pad(lengths, H)),
                                             jnp.asarray(pad(succ, True)), jnp.int32(3), text, params, **kw)
    assert int(bat.size) == int(seq.size) == lengths.sum() and int(bat.ptr) == int(seq.ptr)
    np.testing.assert_allclose(np.asarray(bat_r)[:3], np.stack(seq_r), rtol=1e-5, atol=1e-6)
    for k in rb._keys(seq) + ("success",):
        np.testing.assert_allclose(np.asarray(getattr(bat, k)), np.asarray(getattr(seq, k)), rtol=1e-5, atol=1e-6,
                                   err_msg=k)
    assert float(np.abs(np.asarray(bat.rewards)[lengths.sum():]).sum()) == 0.0  # the padding inserted nothing
