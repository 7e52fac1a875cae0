"""The simulated-Koch preset end to end through train.py: scripted demos -> encode -> reward -> chunked
IQL+AWR offline -> online KL-regularised chunked SAC with the learner thread, then an online resume.

One child process runs every phase (shared compiles) with XLA's backend optimisation off, which makes
the transformer updates compile in seconds on a CPU.
"""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np

from tests.paths import ROOT  # noqa: E402  (the repo root)


def _run_phases(phases, common, after=""):
    """train.main(phase + common) for every phase in one child process (XLA backend optimisation off),
    then the ``after`` code (may append to ``res``); returns (the process, res)."""
    child = textwrap.dedent(f"""
        import json, sys
        sys.path.insert(0, {ROOT!r})
        import train
        res = [train.main(args + {common!r}) for args in {phases!r}]
    """) + textwrap.dedent(after) + 'print("RESULT " + json.dumps(res, default=float))\n'
    env = dict(os.environ, XLA_FLAGS="--xla_backend_optimization_level=0", JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-c", child], env=env, capture_output=True, text=True, timeout=600, cwd=ROOT)
    lines = [l for l in p.stdout.splitlines() if l.startswith("RESULT ")]
    assert p.returncode == 0 and lines, p.stdout[-4000:] + p.stderr[-6000:]
    return p, json.loads(lines[-1][len("RESULT "):])


def test_koch_sim_pipeline_reward_offline_online_and_resume(tmp_path):
    out = str(tmp_path)
    common = ["--preset", "koch-sim-tiny", "--no-progress", f"--robot.data-dir={out}/data", "--robot.num-demos=3",
              "--robot.reward-demos=2", "--robot.eval-demos=0", "--koch-online.replay-capacity=400",
              "--model.num-layers=1"]
    phases = [
        ["--phase", "reward", "--out", f"{out}/reward", "--reward.steps=20", "--reward.eval-every=20",
         "--reward.log-every=10", "--reward.steps-per-call=10"],
        ["--phase", "offline", "--out", f"{out}/offline", "--reward-ckpt", f"{out}/reward",
         "--koch-offline.steps=20", "--koch-offline.updates-per-call=10", "--koch-offline.log-every=10",
         "--koch-offline.ckpt-every=20"],
        ["--phase", "online", "--out", f"{out}/online", "--reward-ckpt", f"{out}/reward", "--offline-ckpt",
         f"{out}/offline", "--koch-online.env-steps=240", "--koch-online.max-episode-steps=80",
         "--koch-online.warm-start-steps=100", "--koch-online.gradient-steps-per-rollout=10"],
    ]
    resume = phases[2][:-4] + ["--koch-online.env-steps=320", "--koch-online.max-episode-steps=80",
                               "--koch-online.warm-start-steps=100", "--koch-online.gradient-steps-per-rollout=10",
                               "--resume"]
    p, (reward, offline, online, resumed) = _run_phases(phases + [resume], common)

    # demos were recorded by scripted teleop and all succeeded; the reward model trained and was evaluated
    assert "recorded 3 scripted demos" in p.stderr
    assert reward["step"] == 20 and np.isfinite(reward["final_train_loss"])
    assert os.listdir(f"{out}/reward/checkpoints/last")
    # offline: labelled transitions of every demo step, chunked IQL ran its steps
    from rewind_jax.rl.labels import load_transitions  # the transitions file of both recipes
    data, info = load_transitions(f"{out}/offline/transitions.h5")
    assert offline["step"] == 20 and offline["num_transitions"] == len(data["rewards"]) > 90
    assert data["chunk_rows"].shape == (len(data["rewards"]), 10) and data["obs"].shape[1] == 384 + 64 + 12
    assert data["rewards"].max() > 100  # the success bonus (125) on each demo's last step
    assert info["success_bonus"] == 125.0  # recorded with them
    assert np.all(np.abs(data["step_actions"]) <= 1.0)
    # online: every rollout went to the learner, every round was timed, the logs show which params acted
    assert online["env_steps"] == 240 and online["rollouts"] == 3 and online["rounds"] >= 3
    recs = [json.loads(l) for l in open(f"{out}/online/metrics.jsonl")]
    rollouts = [r for r in recs if "rollout/return" in r]
    rounds = [r for r in recs if "round/seconds" in r]
    timing = [r for r in recs if r.get("kind") == "rollout"]
    assert len(rollouts) == 4 and all(np.isfinite(r["rollout/return"]) for r in rollouts)  # 3 + 1 resumed
    assert [r["round/warm_start"] for r in rounds][:1] == [1.0] and any(r["round/warm_start"] == 0.0 for r in rounds)
    assert any("train/critic_loss" in r and np.isfinite(r["train/critic_loss"]) for r in rounds)
    assert len(timing) == 4 and all(r["seconds"] > 0 and "learner_version_at_end" in r for r in timing)
    assert "[koch online] rollout 0:" in p.stderr and "[koch online] learner round 1:" in p.stderr
    # resume continued from the checkpoint (240 steps, 3 rollouts of 80) to 320 with one more rollout
    assert resumed["env_steps"] == 320 and resumed["rollouts"] == 1
    # every phase's folder records the sections the Koch recipe reads, none of MetaWorld's
    for phase in ("reward", "offline", "online"):
        saved = json.load(open(f"{out}/{phase}/config.json"))
        assert not {"data", "iql", "offline", "sac", "online", "env"} & set(saved), (phase, sorted(saved))
        assert saved["phase"] == phase and "koch_offline" in saved


def test_koch_sim_dinov2_views_reward_and_offline(tmp_path):
    """The camera path: both simulated views rendered, encoded separately by a (tiny, random) DINOv2 and
    used as separate videos by the reward model, two view tokens in the chunked policy input, and
    online rollouts that render and encode both cameras every step."""
    import torch
    from transformers import Dinov2Config, Dinov2Model
    torch.manual_seed(0)
    dino = str(tmp_path / "dino")
    Dinov2Model(Dinov2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=4, intermediate_size=64,
                             image_size=56, patch_size=14)).eval().save_pretrained(dino)
    out = str(tmp_path)
    common = ["--preset", "koch-sim-tiny", "--no-progress", f"--robot.data-dir={out}/data", "--robot.num-demos=2",
              "--robot.reward-demos=2", "--robot.eval-demos=0", "--robot.encoder=dinov2",
              f"--robot.dinov2-weights={dino}", "--robot.image-size=56", "--model.num-layers=1", "--model.frame-dim=32"]
    phases = [
        ["--phase", "reward", "--out", f"{out}/reward", "--reward.steps=10", "--reward.eval-every=10",
         "--reward.log-every=10", "--reward.steps-per-call=10"],
        ["--phase", "offline", "--out", f"{out}/offline", "--reward-ckpt", f"{out}/reward",
         "--koch-offline.steps=10", "--koch-offline.updates-per-call=10", "--koch-offline.log-every=10",
         "--koch-offline.ckpt-every=10", "--chunked.token-dims", "384", "32", "32", "12"],
        ["--phase", "online", "--out", f"{out}/online", "--reward-ckpt", f"{out}/reward", "--offline-ckpt",
         f"{out}/offline", "--koch-online.env-steps=120", "--koch-online.max-episode-steps=60",
         "--koch-online.warm-start-steps=60", "--koch-online.gradient-steps-per-rollout=5",
         "--koch-online.replay-capacity=200", "--chunked.token-dims", "384", "32", "32", "12"],
    ]
    after = f"""
        from rewind_jax.recipes.koch import encoded_stores
        stores = encoded_stores(train.parse({phases[0] + common!r}).robot)
        res.append({{v: [s.num_trajectories, s.frame_dim, s.metadata.get("frame_encoder")] for v, s in stores.items()}})
    """
    _, (reward, offline, online, stores) = _run_phases(phases, common, after)
    assert set(stores) == {"top", "side"}
    assert all(n == 2 and d == 32 and name.startswith("dinov2") for n, d, name in stores.values()), stores
    assert reward["step"] == 10 and np.isfinite(reward["final_train_loss"])
    from rewind_jax.rl.labels import load_transitions
    data, _ = load_transitions(f"{out}/offline/transitions.h5")
    assert offline["step"] == 10 and data["obs"].shape[1] == 384 + 2 * 32 + 12  # language, two views, proprio
    # online: rendered frames of both cameras encoded every step, the learner trained after the warm start
    assert online["env_steps"] == 120 and online["rollouts"] == 2
    rounds = [json.loads(l) for l in open(f"{out}/online/metrics.jsonl") if "round/seconds" in l]
    assert any("train/critic_loss" in r and np.isfinite(r["train/critic_loss"]) for r in rounds)


def test_label_demos_layout():
    """Demo transitions: obs = [instruction | every view's frame t | proprio t in [-1, 1]], next_obs the
    same at t + 1, once per (demo, training instruction), rewards the mean over views of label_store's."""
    import jax
    from rewind_jax.data.store import TrajectoryStore
    from rewind_jax.recipes.koch import label_demos, to_unit
    from rewind_jax.rl.labels import LabelConfig, label_store
    from rewind_jax.reward.handle import RewardModel
    from rewind_jax.reward.model import RewardModelConfig, init_params

    rng = np.random.default_rng(0)
    lens = [5, 4, 6]
    mcfg = RewardModelConfig(frame_dim=6, text_dim=3, d_model=16, num_heads=2, num_layers=1, ff_dim=16,
                             head_dim=8, num_frames=4)
    instr = {"a": rng.normal(size=(2, 3)).astype(np.float32), "b": rng.normal(size=(3, 3)).astype(np.float32)}
    proprio = [rng.uniform(0, 100, (t, 12)).astype(np.float32) for t in lens]
    actions = [rng.uniform(0, 100, (t, 12)).astype(np.float32) for t in lens]

    def store(seed):
        r = np.random.default_rng(seed)
        return TrajectoryStore.build([r.normal(size=(t, 6)).astype(np.float32) for t in lens], ["a", "b", "a"],
                                     instr, outcomes=["demo"] * 3, proprio=proprio, actions=actions)
    stores = {"top": store(1), "side": store(2)}
    params = init_params(jax.random.key(0), mcfg)
    lab = label_demos(RewardModel.from_params(params, mcfg), stores, LabelConfig(), n=2)  # the first two demos only
    arr = lab["arrays"]
    n_expected = (lens[0] - 1) * 2 + (lens[1] - 1) * 3  # transitions x training instructions of the task
    assert arr["obs"].shape == (n_expected, 3 + 6 + 6 + 12) and arr["next_obs"].shape == arr["obs"].shape
    assert arr["obs"].dtype == np.float32 and arr["actions"].shape == (n_expected, 12)
    ref = [label_store(RewardModel.from_params(params, mcfg), TrajectoryStore.build(
        [s.trajectory(k) for k in range(2)], ["a", "b"], instr, outcomes=["demo"] * 2, proprio=proprio[:2],
        actions=actions[:2]), LabelConfig())[0] for s in stores.values()]
    np.testing.assert_allclose(arr["rewards"], (ref[0]["rewards"] + ref[1]["rewards"]) / 2, rtol=1e-6)
    s0 = stores["top"]
    for r in range(n_expected):
        k, i, t = int(lab["traj"][r]), int(ref[0]["instruction"][r]), int(lab["t"][r])
        for key, tt in (("obs", t), ("next_obs", t + 1)):
            o = int(s0.offsets[k]) + tt
            want = np.concatenate([s0.instructions[i], stores["top"].frames[o].astype(np.float32),
                                   stores["side"].frames[o].astype(np.float32), to_unit(proprio[k][tt])])
            np.testing.assert_array_equal(arr[key][r], want)
        np.testing.assert_array_equal(arr["actions"][r], to_unit(actions[k][t]))


def _chunked_rows(n=2):
    """A tiny dataset in the chunk-rows form of the Koch transitions."""
    return {"obs": np.zeros((n, 3), np.float32), "step_actions": np.zeros((n, 12), np.float32),
            "chunk_rows": np.zeros((n, 10), np.int32), "rewards": np.arange(n, dtype=np.float32),
            "next_obs": np.zeros((n, 3), np.float32), "dones": np.zeros(n, np.float32)}


def test_success_bonus_travels_with_the_labels_and_is_checked_where_they_are_read(tmp_path):
    """koch_offline.label.success_bonus is the recipe's one bonus: recorded in transitions.h5, checked by the
    offline phase reusing that cache and by the online phase (which adds the same field) before anything runs."""
    from types import SimpleNamespace
    import pytest
    from rewind_jax.recipes.koch import KochOfflineConfig, KochOnlineConfig, RobotConfig, offline_dataset, run_online
    from rewind_jax.recipes.koch.labels import TRANSITIONS
    from rewind_jax.rl.labels import LabelConfig, save_transitions

    data = _chunked_rows()
    off = tmp_path / "offline"
    off.mkdir()
    save_transitions(str(off / TRANSITIONS), data, {"success_bonus": 125.0})

    def cfg(bonus, out):
        return SimpleNamespace(out=str(out), resume=False, reward_ckpt="unused", offline_ckpt=str(off),
                               robot=RobotConfig(), koch_online=KochOnlineConfig(),
                               koch_offline=KochOfflineConfig(label=LabelConfig(success_bonus=bonus)))

    got = offline_dataset(cfg(125.0, off), "unused")  # the cache, made with this bonus: reused as it is
    assert set(got) == set(data) and all(np.array_equal(got[k], data[k]) for k in data)
    msg = (r"success_bonus=125\.0 \(koch_offline\.label\.success_bonus of the offline run\), but "
           r"koch_offline\.label\.success_bonus is 100\.0 \(--koch-offline\.label\.success-bonus\); pass "
           r"--koch-offline\.label\.success-bonus 125\.0")
    with pytest.raises(ValueError, match=msg):
        offline_dataset(cfg(100.0, off), "unused")
    with pytest.raises(ValueError, match=msg):
        run_online(cfg(100.0, tmp_path / "online"))
    assert not (tmp_path / "online").exists()
    # a file from before the bonus was recorded is read unchecked, as before
    save_transitions(str(off / TRANSITIONS), data, {})
    assert set(offline_dataset(cfg(100.0, off), "unused")) == set(data)


def test_old_npz_transitions_of_an_offline_run_are_still_read_and_checked(tmp_path, capfd):
    """Offline runs made before the shared transitions file hold transitions.npz: read as it is (a log line says
    so), its recorded bonus checked as before; never written again (a fresh label writes transitions.h5)."""
    from types import SimpleNamespace
    import pytest
    from rewind_jax.recipes.koch import KochOfflineConfig, RobotConfig, offline_dataset
    from rewind_jax.recipes.koch.labels import LEGACY_TRANSITIONS, TRANSITIONS, transitions_path
    from rewind_jax.rl.labels import LabelConfig

    data = _chunked_rows(3)
    off = tmp_path / "offline"
    off.mkdir()
    np.savez(off / LEGACY_TRANSITIONS, **data, info=np.array(json.dumps({"success_bonus": 125.0})))
    assert transitions_path(str(off)) == str(off / LEGACY_TRANSITIONS)

    def cfg(bonus):
        return SimpleNamespace(out=str(off), robot=RobotConfig(),
                               koch_offline=KochOfflineConfig(label=LabelConfig(success_bonus=bonus)))

    got = offline_dataset(cfg(125.0), "unused")
    assert set(got) == set(data) and all(np.array_equal(got[k], data[k]) for k in data)
    assert "transitions.npz: labelled transitions in the format of older runs" in capfd.readouterr().err
    with pytest.raises(ValueError, match=r"success_bonus=125\.0"):
        offline_dataset(cfg(100.0), "unused")
    assert not (off / TRANSITIONS).exists()
    assert transitions_path(str(tmp_path / "new")) == str(tmp_path / "new" / TRANSITIONS)


def test_online_rollout_rewards_are_the_offline_rule_bit_for_bit():
    """The online rollout's rewards (rollout_rewards: reward/labeling.action_rewards on the mean over views)
    equal, bit for bit, the mean over views of the progress after each action plus the bonus added to the last
    one on success (the hand-written rule it replaced)."""
    from rewind_jax.recipes.koch.online import rollout_rewards

    rng = np.random.default_rng(0)
    for views, n, success, bonus in ((1, 80, True, 125.0), (2, 37, True, 125.0), (2, 60, False, 125.0),
                                     (3, 1, True, 0.3)):
        prefix = rng.normal(size=(views, 81)).astype(np.float32) * 3
        prefix[:, n + 1:] = 0.0
        want = prefix[:, 1:n + 1].mean(0).astype(np.float32)
        if success:
            want[-1] += bonus
        got = rollout_rewards(prefix, n, success, bonus)
        assert got.dtype == np.float32 and got.shape == (n,)
        np.testing.assert_array_equal(got.view(np.int32), want.view(np.int32))
