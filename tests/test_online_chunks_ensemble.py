"""Online phase with action chunks executed by temporal ensembling (chunk_execution='ensemble') on MetaWorld
reach; set-up as in tests/test_online_chunks.py (its helpers)."""

import dataclasses
import os

import jax
import numpy as np

from rewind_jax.rl import online, sac
from rewind_jax.rl.offline import load_offline_checkpoint
from test_online_chunks import A, CFG, CH, ENV, H, SCFG, make_runs


def test_ensemble_execution_in_the_loop(tmp_path):
    """chunk_execution='ensemble': the action executed at step t is the temporal ensemble (m) of the chunks
    the pre-trained actor sampled at steps <= t (warm start, one env)."""
    m = 0.5
    cfg = dataclasses.replace(CFG, env_steps=H, warm_start_steps=H, num_envs=1, eval_episodes=0, ckpt_every=H,
                              log_every=H, chunk_execution="ensemble", chunk_ensemble_m=m)
    r_dir, o_dir, _ = make_runs(str(tmp_path), chunk_1_run=False)
    out = str(tmp_path / "ensemble")
    s = online.train_online("reach", r_dir, o_dir, SCFG, cfg, out, progress=False, env_config=ENV)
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
