"""Online phase with action chunks (action_chunk=5, open loop) on MetaWorld reach: chunk-level replay rows
(executed actions, discounted chunk rewards, gamma^h discounts), open-loop execution of the pre-trained
actor's sampled chunks, the 50/25/25 batch mix, resume == uninterrupted, offline/online mismatch refused.

Same set-up as tests/rl/online/test_online.py: tiny networks, the state encoder (state-pad-64), render=False, and
reward / offline run folders written directly in the on-disk format.
"""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.tree_utils import leaves_close

from rewind_jax.checkpoint import RunCheckpoints, config_to_json
from rewind_jax.envs.metaworld import MetaWorldConfig
from rewind_jax.rl.labels import save_transitions
from rewind_jax.reward.model import RewardModelConfig
from rewind_jax.reward.trainer import RewardTrainConfig, create_state, load_reward_checkpoint
from rewind_jax.rl import chunking, iql, online, replay as rb, sac
from rewind_jax.rl.offline import load_offline_checkpoint

W, E, P, A, CH = 64, 384, 4, 4, 5
O = E + W + P
H = 24  # horizon: 2 episodes per env in the run
MODEL = RewardModelConfig(frame_dim=W, text_dim=E, d_model=32, num_heads=2, num_layers=1, ff_dim=64, head_dim=16)
ICFG = iql.IQLConfig(hidden_dims=(32, 32), num_critics=4, batch_size=32)
SCFG = sac.SACConfig(hidden_dims=(32, 32), num_critics=4, batch_size=32)
ENV = MetaWorldConfig(render=False, horizon=H)
CFG = online.OnlineConfig(task="reach", env_steps=96, warm_start_steps=48, num_envs=2, num_workers=0,
                          eval_every=96, eval_episodes=2, eval_at_start=False, log_every=48, ckpt_every=48,
                          success_bonus=10.0, replay_capacity=256, action_chunk=CH, batch_mix="offline_failure_success")
LAYOUT = {"instruction": E, "frame": W, "proprio": P}


def _offline_run(path, r_dir, chunk):
    state = iql.create(jax.random.PRNGKey(7), O, A * chunk, ICFG)
    dims = {"obs_dim": O, "act_dim": A * chunk, "obs_layout": LAYOUT}
    if chunk > 1:
        dims["action_chunk"] = chunk
    ck = RunCheckpoints(path, {"iql": config_to_json(ICFG), "reward_ckpt": r_dir, "offline_dims": dims})
    ck.save_last(0, {"iql": state, "rng": jax.random.PRNGKey(0)})
    ck.close()
    rng = np.random.default_rng(0)
    arrays = {"obs": rng.normal(size=(64, O)), "actions": rng.uniform(-1, 1, (64, A * chunk)),
              "rewards": np.full(64, -5.0), "next_obs": rng.normal(size=(64, O)), "dones": np.zeros(64),
              "discounts": np.full(64, SCFG.gamma ** chunk)}
    arrays = {k: v.astype(np.float32) for k, v in arrays.items()}
    info = {"obs_layout": LAYOUT, "store_metadata": {"frame_encoder": f"state-pad-{W}"}, "reward_ckpt": r_dir,
            "action_chunk": chunk, "chunk_gamma": SCFG.gamma}
    save_transitions(os.path.join(path, "transitions.h5"), arrays, info)


def make_runs(root, chunk_1_run=True):
    """A reward run (random init) and offline runs with action_chunk CH (and 1): (r, o5, o1 or None)."""
    r_dir = os.path.join(root, "r")
    tc = RewardTrainConfig()
    ck = RunCheckpoints(r_dir, {"model": config_to_json(MODEL), "reward": config_to_json(tc),
                                "data_metadata": {"frame_encoder": f"state-pad-{W}",
                                                  "text_encoder": "minilm-l6-meanpool"}})
    ck.save_last(0, create_state(MODEL, tc))
    ck.close()
    o_dir, o1_dir = os.path.join(root, "o5"), os.path.join(root, "o1")
    _offline_run(o_dir, r_dir, CH)
    if chunk_1_run:
        _offline_run(o1_dir, r_dir, 1)
    return r_dir, o_dir, o1_dir if chunk_1_run else None


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("online_chunks"))
    r_dir, o_dir, o1_dir = make_runs(root)
    full = os.path.join(root, "full")
    summary = online.train_online("reach", r_dir, o_dir, SCFG, CFG, full, progress=False, env_config=ENV)
    return {"root": root, "r": r_dir, "o": o_dir, "o1": o1_dir, "full": full, "summary": summary}



def test_chunked_run_fills_replay_with_chunk_rows(runs):
    s = runs["summary"]
    assert s["env_step"] == 96 and s["episodes"] == 4 and s["updates"] == 96 - 48  # UTD per env step
    state, cfg = online.load_online_state(runs["full"])
    assert cfg["online_dims"]["action_chunk"] == CH and cfg["online_dims"]["act_dim"] == CH * A
    buf = state["replay"]
    assert int(buf.size) == 96 and buf.actions.shape == (256, CH * A)
    gamma = SCFG.gamma
    # per episode of H steps: rows 0..H-CH cover CH real steps, the last ones 4, 3, 2, 1
    h = np.minimum(CH, H - np.arange(H))
    for e in range(4):
        rows = slice(e * H, (e + 1) * H)
        np.testing.assert_allclose(np.asarray(buf.discounts[rows]), gamma ** h, rtol=1e-6)
        acts = np.asarray(buf.actions[rows]).reshape(H, CH, A)
        for t in range(H):  # row t's chunk = the actions executed at steps t, t+1, ... (last one repeated)
            for k in range(CH):
                np.testing.assert_array_equal(acts[t, k], acts[min(t + k, H - 1), 0])
        obs, nxt = np.asarray(buf.obs[rows]), np.asarray(buf.next_obs[rows])
        np.testing.assert_allclose(nxt[:H - CH], obs[CH:])  # next_obs = o_{t+5}
        np.testing.assert_allclose(nxt[H - CH:], np.repeat(nxt[-1:], CH, 0))  # ... or the episode's last o
    assert float(jnp.abs(buf.dones[:96]).sum()) == 0.0  # truncated, not terminal

    # open loop: during warm start, the chunk of rows 0, 5, 10, ... of env 0's first episode (rows 0..23) is
    # the pre-trained actor's chunk sampled at that step (batch of both envs; env 1's episode is rows 24..47)
    pre, _, _ = load_offline_checkpoint(runs["o"])
    keys = online.run_keys(CFG.seed)
    for t in range(0, H, CH):
        both = jnp.stack([buf.obs[t], buf.obs[H + t]])
        chunk = np.asarray(sac.sample_actions(pre.actor, jax.random.fold_in(keys["act"], 2 * t), both))
        real = min(CH, H - t) * A
        np.testing.assert_allclose(np.asarray(buf.actions[t, :real]), chunk[0, :real], atol=1e-6)
        np.testing.assert_allclose(np.asarray(buf.actions[H + t, :real]), chunk[1, :real], atol=1e-6)

    # rewards: the discounted sum of the per-step learned rewards of the one batched episode-end call
    params, model_cfg, _ = load_reward_checkpoint(runs["r"], "best")
    text = jnp.asarray(buf.obs[0, :E])
    frames = jnp.concatenate([buf.obs[:H, E:E + W], buf.next_obs[H - 1:H, E:E + W]])
    step_r = np.asarray(online.label_episode(params, model_cfg, frames, H, text, jnp.zeros(H), False,
                                             source="rewind", bonus=10.0))
    want = [sum(gamma ** k * step_r[t + k] for k in range(h[t])) for t in range(H)]
    np.testing.assert_allclose(np.asarray(buf.rewards[:H]), want, rtol=1e-5, atol=1e-5)
    assert float(np.std(step_r)) > 0

    # the eval ran the mean chunks open loop at the end
    evals = [json.loads(l) for l in open(os.path.join(runs["full"], "metrics.jsonl")) if "eval/success" in l]
    assert [e["env_step"] for e in evals] == [96] and np.isfinite(evals[0]["eval/reward_return"])


def test_chunked_episode_end_with_success_is_terminal_and_padded(runs):
    state, _ = online.load_online_state(runs["full"])
    buf = state["replay"]
    params, model_cfg, _ = load_reward_checkpoint(runs["r"], "best")
    L = 7
    ep = online.empty_episodes(1, H, W, O, A)
    ep = ep.replace(frames=ep.frames.at[0, :H].set(buf.obs[:H, E:E + W]),
                    obs=ep.obs.at[0, :H].set(buf.obs[:H]).at[0, H].set(buf.next_obs[H - 1]),
                    actions=ep.actions.at[0].set(buf.actions[:H, :A]))
    text = jnp.asarray(buf.obs[0, :E])
    kw = dict(model_cfg=model_cfg, source="rewind", bonus=10.0)
    one, r1 = online._finish_episode_jit(rb.create(64, O, A), ep, 0, L, True, text, params, **kw)
    ch, _ = online._finish_episode_jit(rb.create(64, O, CH * A, discounts=True), ep, 0, L, True, text, params,
                                       chunk=CH, gamma=0.9, **kw)
    assert int(ch.size) == L
    r1 = np.asarray(r1)
    for t in range(L):
        h = min(CH, L - t)
        np.testing.assert_allclose(float(ch.rewards[t]), sum(0.9 ** k * r1[t + k] for k in range(h)), rtol=1e-5)
        assert float(ch.dones[t]) == float(t + h == L) and float(ch.discounts[t]) == pytest.approx(0.9 ** h)
        np.testing.assert_allclose(np.asarray(ch.next_obs[t]), np.asarray(ep.obs[0, t + h]))
        want = np.concatenate([np.asarray(ep.actions[0, min(t + k, L - 1)]) for k in range(CH)])
        np.testing.assert_array_equal(np.asarray(ch.actions[t]), want)  # padded with a_{L-1}
    np.testing.assert_array_equal(np.asarray(ch.dones[:L]), [0, 0, 1, 1, 1, 1, 1])
    assert float(ch.rewards[L - 1]) == pytest.approx(float(one.rewards[L - 1]))  # holds the success bonus
    assert float(jnp.abs(ch.rewards[L:]).sum()) == 0.0
    # --online.chunk-return release: the rows chunk_transitions makes by the release's rule, inside the jit
    rel, _ = online._finish_episode_jit(rb.create(64, O, CH * A, discounts=True), ep, 0, L, True, text, params,
                                        chunk=CH, gamma=0.9, chunk_return="release", **kw)
    want = chunking.chunk_transitions(np.asarray(ep.obs[0]), np.asarray(ep.actions[0]), r1, L,
                                      True, CH, 0.9, chunk_return="release", bonus=10.0)
    assert int(rel.size) == L
    np.testing.assert_allclose(np.asarray(rel.rewards[:L]), want["rewards"][:L], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(rel.discounts[:L]), 0.9 ** CH, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(rel.dones[:L]), np.asarray(ch.dones[:L]))
    np.testing.assert_allclose(float(rel.rewards[L - 1]), CH * (r1[L - 1] - 10.0) + 10.0, rtol=1e-5)


def test_chunked_resume_after_stop_matches_uninterrupted(runs):
    out = os.path.join(runs["root"], "resumed")
    first = online.train_online("reach", runs["r"], runs["o"], SCFG, CFG, out, progress=False, env_config=ENV,
                                stop_after=62)  # each env 7 steps into its 2nd episode: mid-chunk (pos 2)
    assert first["env_step"] == 62
    part, _ = online.load_online_state(out)
    assert list(np.asarray(part["chunk"].pos)) == [2, 2]
    done = online.train_online("reach", runs["r"], runs["o"], SCFG, CFG, out, progress=False, env_config=ENV,
                               resume=True)
    assert done["env_step"] == 96 and done["updates"] == runs["summary"]["updates"]
    a, _ = online.load_online_state(runs["full"])
    b, _ = online.load_online_state(out)
    assert leaves_close(a["replay"], b["replay"], atol=1e-5)
    assert leaves_close(a["chunk"], b["chunk"], atol=1e-5)  # the open-loop plans in progress
    assert leaves_close(a["sac"].actor.params, b["sac"].actor.params, atol=1e-4)
    assert leaves_close(a["sac"].critic.params, b["sac"].critic.params, atol=1e-4)
    ra = [json.loads(l) for l in open(os.path.join(runs["full"], "metrics.jsonl")) if "eval/env_return" in l]
    rb_ = [json.loads(l) for l in open(os.path.join(out, "metrics.jsonl")) if "eval/env_return" in l]
    np.testing.assert_allclose([r["eval/env_return"] for r in ra], [r["eval/env_return"] for r in rb_], rtol=1e-4)


def test_offline_online_chunk_mismatch_is_refused(runs):
    x = os.path.join(runs["root"], "x")
    with pytest.raises(ValueError, match="predicts action chunks of 5.*action_chunk is 1"):
        online.train_online("reach", runs["r"], runs["o"], SCFG, dataclasses.replace(CFG, action_chunk=1), x,
                            progress=False, env_config=ENV)
    with pytest.raises(ValueError, match="predicts action chunks of 1.*action_chunk is 5"):
        online.train_online("reach", runs["r"], runs["o1"], SCFG, CFG, x, progress=False, env_config=ENV)
    with pytest.raises(ValueError, match="chunk_execution"):
        online.OnlineConfig(chunk_execution="closed_loop")

