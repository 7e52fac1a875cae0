"""Online phase with action chunks executed by temporal ensembling (chunk_execution='ensemble') on MetaWorld
reach; set-up as in tests/rl/online/test_online_chunks.py (its helpers)."""

import dataclasses
import os

import jax
import numpy as np
import pytest

from rewind_jax.rl import online, sac
from rewind_jax.rl.offline import load_offline_checkpoint
from tests.rl.online.test_online_chunks import A, CFG, CH, ENV, H, SCFG, W, make_runs


M = 0.5


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("online_chunks_ensemble")
    cfg = dataclasses.replace(CFG, env_steps=H, warm_start_steps=H, num_envs=1, eval_episodes=0, ckpt_every=H,
                              log_every=H, chunk_execution="ensemble", chunk_ensemble_m=M)
    r_dir, o_dir, _ = make_runs(str(root), chunk_1_run=False)
    out = str(root / "ensemble")
    s = online.train_online("reach", r_dir, o_dir, SCFG, cfg, out, progress=False, env_config=ENV)
    return {"cfg": cfg, "o": o_dir, "out": out, "summary": s}


def test_ensemble_execution_in_the_loop(run):
    """chunk_execution='ensemble': the action executed at step t is the temporal ensemble (m) of the chunks
    the pre-trained actor sampled at steps <= t (warm start, one env)."""
    cfg, o_dir, out, s, m = run["cfg"], run["o"], run["out"], run["summary"], M
    assert s["updates"] == 0
    buf = online.load_online_state(out)[0]["replay"]
    pre, _, _ = load_offline_checkpoint(o_dir)
    keys = online.run_keys(cfg.seed)
    chunks = np.stack([np.asarray(sac.sample_actions(pre.actor, jax.random.fold_in(keys["act"], t),
                                                     buf.obs[t:t + 1]))[0].reshape(CH, A) for t in range(8)])
    for t in range(8):
        preds = np.stack([chunks[t - k, k] for k in range(min(t + 1, CH))][::-1])  # oldest first
        w = np.exp(-m * np.arange(len(preds)))
        np.testing.assert_allclose(np.asarray(buf.actions[t, :A]), (w[:, None] * preds).sum(0) / w.sum(), atol=1e-5)
    assert not np.allclose(np.asarray(buf.actions[1, :A]), chunks[0, 1])  # not the open-loop action


def test_policy_eval_executes_chunks_like_training(run):
    """eval.py policy on a chunked run: the run's chunk length and execution mode, deterministic chunks."""
    from rewind_jax.envs.vector import VectorEnv
    from rewind_jax.eval.policy_eval import evaluate_policy
    res = evaluate_policy(run["out"], "reach", 2, which="last", num_workers=0, env_config=ENV)
    actor, _, _ = online.load_online_checkpoint(run["out"], "last")
    fe = online.frame_encoder_for("state", f"state-pad-{W}", W)
    _, text = online.instruction_embedding("reach")
    seeds = [ENV.eval_seeds[0] + j for j in range(2)]
    out = {}
    for mode in ("ensemble", "open_loop"):
        with VectorEnv(["reach"] * 2, seeds, ENV, num_workers=0) as venv:
            out[mode] = online.deterministic_episodes(venv, fe, actor, text, H, action_chunk=CH, chunk_execution=mode,
                                                      chunk_ensemble_m=M)
    np.testing.assert_allclose(res["env_returns"], out["ensemble"]["env_return"], rtol=1e-5)
    assert not np.allclose(out["ensemble"]["env_return"], out["open_loop"]["env_return"], rtol=1e-4)
    # the offline run (open loop by default) has the same actor: the online run made no updates
    off = evaluate_policy(run["o"], "reach", 2, num_workers=0, env_config=ENV)
    np.testing.assert_allclose(off["env_returns"], out["open_loop"]["env_return"], rtol=1e-5)
