"""Reward phase: learning on a small problem, checkpoints, bit-for-bit resume, multi-device parity, CLI."""

import dataclasses
import math
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from rewind_jax.checkpoint import CheckpointError
from rewind_jax.reward.sampler import ClipSamplerConfig
from rewind_jax.data.synthetic import synthetic_store
from rewind_jax.reward.model import RewardModelConfig, prefix_rewards
from rewind_jax.reward.trainer import (RewardTrainConfig, RewardTrainer, load_reward_checkpoint,
                                       make_optimizer, train_reward)

from tests.paths import ROOT  # noqa: E402  (the repo root)
MODEL = RewardModelConfig(frame_dim=16, text_dim=8, d_model=32, num_heads=2, num_layers=1, ff_dim=64,
                          head_dim=16)
SAMPLER = ClipSamplerConfig(batch_size=32)
# One train config for the checkpoint tests, so they share a compiled step.
CFG = RewardTrainConfig(steps=8, eval_every=4, log_every=2, steps_per_call=2)
DATA = dict(frame_dim=16, text_dim=8, num_tasks=4, demos_per_task=3, min_length=8, max_length=24)


@pytest.fixture(scope="module")
def stores():
    return synthetic_store(**DATA), synthetic_store(**DATA, demo_seed=5)


def _params_equal(a, b):
    return all(np.array_equal(np.asarray(x), np.asarray(y))
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def test_optimizer_is_clip_then_coupled_l2_adam():
    cfg = RewardTrainConfig(steps=10, lr=1e-2, final_lr=1e-3, weight_decay=0.1, grad_clip=1.0)
    tx = make_optimizer(cfg)
    p = {"w": jnp.array([1.0, -2.0])}
    g = {"w": jnp.array([30.0, 40.0])}  # norm 50 -> clipped to norm 1
    upd, _ = tx.update(g, tx.init(p), p)
    gc = np.array([0.6, 0.8]) + 0.1 * np.array([1.0, -2.0])  # clipped grad + coupled L2
    # first Adam step is lr * m_hat / (sqrt(v_hat) + eps) = lr * sign(g)
    np.testing.assert_allclose(upd["w"], -1e-2 * gc / (np.abs(gc) + 1e-8), rtol=1e-5)
    sched = optax.cosine_decay_schedule(1e-2, 10, alpha=0.1)
    assert abs(float(sched(10)) - 1e-3) < 1e-9


def _release_lr(i, max_steps, max_lr=1e-4, min_lr=1e-5):
    """The release's CosineWithMinLRScheduler.get_lr (utils/update_utils.py), stepped once per update."""
    if i <= max_steps:
        return min_lr + (max_lr - min_lr) * 0.5 * (1 + math.cos(math.pi * i / max_steps))
    return min_lr


def test_learning_rate_schedule_own_length_and_the_releases_horizon():
    """Default: cosine 1e-4 -> 1e-5 over the run's own steps; decay_steps=300000: the release's schedule
    (nearly flat over 2k steps); the optimizer's first update uses lr(0) and later ones lr(i)."""
    from rewind_jax.reward.trainer import learning_rate_schedule

    own = learning_rate_schedule(RewardTrainConfig(steps=2000))
    rel = learning_rate_schedule(RewardTrainConfig(steps=2000, decay_steps=300_000))
    for i in (0, 1, 500, 1999, 2000, 2500):
        assert float(own(i)) == pytest.approx(_release_lr(min(i, 2000), 2000), rel=1e-5)
        assert float(rel(i)) == pytest.approx(_release_lr(i, 300_000), rel=1e-5)
    assert float(rel(2000)) > 9.99e-5 and float(own(2000)) == pytest.approx(1e-5, rel=1e-5)
    with pytest.raises(ValueError, match="decay_steps"):
        learning_rate_schedule(RewardTrainConfig(decay_steps=0))
    # in the optimizer: Adam's sign-like steps scale with lr(i)
    tx = make_optimizer(RewardTrainConfig(steps=4, lr=1e-2, final_lr=1e-3, weight_decay=0.0, decay_steps=2))
    p, g = {"w": jnp.array([1.0])}, {"w": jnp.array([0.5])}
    st, steps = tx.init(p), []
    for _ in range(4):
        u, st = tx.update(g, st, p)
        steps.append(-float(u["w"][0]))
    np.testing.assert_allclose(steps, [_release_lr(i, 2, 1e-2, 1e-3) for i in range(4)], rtol=1e-4)


def test_loss_falls_and_alignment_rises(stores, tmp_path):
    train, held = stores
    # 300 steps: from the default (PyTorch) init this toy model starts slower than from flax's (measured after
    # 150 steps: last/first 50-step loss 0.74, Spearman 0.75; after 300: 0.20, 0.96; flax init after 150: 0.32, 0.96)
    cfg = RewardTrainConfig(steps=300, lr=1e-3, final_lr=1e-4, eval_every=300, log_every=50, steps_per_call=50)
    trainer = RewardTrainer(MODEL, SAMPLER, cfg, train)
    state = trainer.init_state()
    before = trainer.evaluate(state.params, held)
    state, m0 = trainer.train(state, 50)
    for _ in range(4):  # n=50 calls reuse one compiled step
        state, _ = trainer.train(state, 50)
    state, m2 = trainer.train(state, 50)
    after = trainer.evaluate(state.params, held)
    assert m2["train/loss"] < 0.6 * m0["train/loss"]
    assert after["eval/loss"] < before["eval/loss"]
    assert after["eval/demo_spearman"] > 0.8  # held-out demos of the training tasks: rewards rise with time


def test_resume_is_bit_for_bit(stores, tmp_path):
    train, held = stores
    cfg = CFG
    straight = train_reward(MODEL, SAMPLER, cfg, train, str(tmp_path / "a"), eval_store=held, progress=False)
    half = train_reward(MODEL, SAMPLER, cfg, train, str(tmp_path / "b"), eval_store=held, progress=False,
                        stop_after=4)
    assert half["step"] == 4
    with pytest.raises(CheckpointError, match="--resume"):
        train_reward(MODEL, SAMPLER, cfg, train, str(tmp_path / "b"), eval_store=held, progress=False)
    resumed = train_reward(MODEL, SAMPLER, cfg, train, str(tmp_path / "b"), eval_store=held, progress=False,
                           resume=True)
    assert straight["step"] == resumed["step"] == 8
    pa, _, _ = load_reward_checkpoint(str(tmp_path / "a"), "last")
    pb, _, _ = load_reward_checkpoint(str(tmp_path / "b"), "last")
    assert _params_equal(pa, pb)
    la = [json.loads(l) for l in open(tmp_path / "a" / "metrics.jsonl")]
    lb = [json.loads(l) for l in open(tmp_path / "b" / "metrics.jsonl")]
    assert [r["step"] for r in la] == [r["step"] for r in lb]  # no duplicated lines after resume
    assert la[-1] == lb[-1]


def test_checkpoint_round_trip_gives_same_rewards(stores, tmp_path):
    train, held = stores
    train_reward(MODEL, SAMPLER, CFG, train, str(tmp_path / "r"), eval_store=held, progress=False)
    best = json.load(open(tmp_path / "r" / "checkpoints" / "best.json"))
    assert best["step"] in (4, 8)
    params, mcfg, run_cfg = load_reward_checkpoint(str(tmp_path / "r"), "best")
    assert mcfg == MODEL
    frames, lengths = held.padded()
    text = held.instructions[held.instr_start[held.traj_task]]
    r1 = prefix_rewards(params, frames, lengths, text, cfg=mcfg)
    params2, _, _ = load_reward_checkpoint(str(tmp_path / "r"), "best")
    np.testing.assert_array_equal(r1, prefix_rewards(params2, frames, lengths, text, cfg=mcfg))
    assert np.all((np.asarray(r1) >= 0) & (np.asarray(r1) <= 1))


def test_other_config_refused(stores, tmp_path):
    train, held = stores
    train_reward(MODEL, SAMPLER, CFG, train, str(tmp_path / "r"), progress=False, stop_after=2)
    with pytest.raises(CheckpointError, match="another config.*model.d_model"):
        train_reward(dataclasses.replace(MODEL, d_model=2 * MODEL.d_model), SAMPLER, CFG, train, str(tmp_path / "r"),
                     progress=False, resume=True)
    with pytest.raises(CheckpointError, match="another config.*reward.lr"):
        train_reward(MODEL, SAMPLER, dataclasses.replace(CFG, lr=CFG.lr / 2), train, str(tmp_path / "r"),
                     progress=False, resume=True)


def test_dims_mismatch_is_clear(stores):
    with pytest.raises(ValueError, match="frame_dim=16.*expects frame_dim=32"):
        RewardTrainer(RewardModelConfig(frame_dim=32, text_dim=8), SAMPLER, RewardTrainConfig(), stores[0])


_MULTI = r"""
import json, sys
import jax, numpy as np
from rewind_jax import parallel
from rewind_jax.reward.sampler import ClipSamplerConfig
from rewind_jax.data.synthetic import synthetic_store
from rewind_jax.reward.model import RewardModelConfig
from rewind_jax.reward.trainer import RewardTrainConfig, RewardTrainer
jax.config.update("jax_default_matmul_precision", "highest")
assert len(jax.devices()) == 4, jax.devices()
m = RewardModelConfig(frame_dim=16, text_dim=8, d_model=32, num_heads=2, num_layers=1, ff_dim=64, head_dim=16)
store = synthetic_store(frame_dim=16, text_dim=8, num_tasks=4, demos_per_task=3, min_length=8, max_length=24)
out = {}
for n in (1, 4):
    # threefry and hash dropout masks do not depend on the sharding (rbg ones may)
    t = RewardTrainer(m, ClipSamplerConfig(batch_size=32), RewardTrainConfig(steps=6, dropout_rng=sys.argv[1]), store,
                      mesh=parallel.make_mesh(n))
    s, met = t.train(t.init_state(), 6)
    out[n] = ([np.asarray(x).ravel().tolist() for x in jax.tree_util.tree_leaves(s.params)], met,
              str(s.params["video_proj"]["kernel"].sharding))
json.dump(out, sys.stdout)
"""


@pytest.mark.parametrize("dropout_rng", ["threefry", "hash"])
def test_four_devices_match_one(dropout_rng):
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    r = subprocess.run([sys.executable, "-c", _MULTI, dropout_rng], capture_output=True, text=True, env=env,
                       cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    one, four = out["1"], out["4"]
    assert abs(one[1]["train/loss"] - four[1]["train/loss"]) < 1e-5
    for a, b in zip(one[0], four[0]):
        np.testing.assert_allclose(a, b, atol=2e-5)


def test_cli_tiny_help_and_run(tmp_path):
    h = subprocess.run([sys.executable, "train.py", "--preset", "tiny", "--help"], capture_output=True,
                       text=True, cwd=ROOT, timeout=300)
    assert h.returncode == 0 and "--reward.steps" in h.stdout and "--data.train" in h.stdout
    assert "Gradient steps" in h.stdout  # field docstrings reach --help
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "train.py", "--preset", "tiny", "--out", str(out), "--reward.steps", "20",
                        "--reward.eval-every", "10", "--no-progress", "--model.num-layers", "1",
                        "--sampler.batch-size", "16"],
                       capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    cfg = json.load(open(out / "config.json"))
    assert cfg["preset"] == "tiny" and cfg["reward"]["steps"] == 20 and cfg["model"]["d_model"] == 64
    assert cfg["model"]["num_layers"] == 1 and cfg["sampler"]["batch_size"] == 16
    assert sorted(os.listdir(out / "checkpoints" / "last")) == ["20"]
    bad = subprocess.run([sys.executable, "train.py", "--preset", "tiny", "--data.train", str(tmp_path / "nope.h5"),
                          "--out", str(tmp_path / "x")], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert bad.returncode != 0 and "nope.h5 does not exist" in bad.stderr


_SAVE_SHARDED = r"""
import json, sys
import jax, numpy as np
jax.config.update("jax_default_matmul_precision", "highest")
from rewind_jax.reward.sampler import ClipSamplerConfig
from rewind_jax.data.synthetic import synthetic_store
from rewind_jax.reward.model import RewardModelConfig, prefix_rewards
from rewind_jax.reward.trainer import RewardTrainConfig, RewardTrainer, load_reward_checkpoint, train_reward
assert len(jax.devices()) == 4
m = RewardModelConfig(frame_dim=16, text_dim=8, d_model=32, num_heads=2, num_layers=1, ff_dim=64, head_dim=16)
store = synthetic_store(frame_dim=16, text_dim=8, num_tasks=4, demos_per_task=3, min_length=8, max_length=24)
train_reward(m, ClipSamplerConfig(batch_size=32), RewardTrainConfig(steps=4, eval_every=4, log_every=2,
             steps_per_call=2), store, sys.argv[1], progress=False)  # state replicated over the 4-device mesh
params, cfg, _ = load_reward_checkpoint(sys.argv[1], "last")
frames, lengths = store.padded()
r = prefix_rewards(params, frames, lengths, store.instructions[store.instr_start[store.traj_task]], cfg=cfg)
json.dump(np.asarray(r).tolist(), sys.stdout)
"""


def test_checkpoint_from_a_4_device_mesh_restores_on_1_device(stores, tmp_path):
    # The same mechanism a GPU -> CPU restore relies on: saved trees carry no device placement.
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    r = subprocess.run([sys.executable, "-c", _SAVE_SHARDED, str(tmp_path / "run")], capture_output=True,
                       text=True, env=env, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    expected = np.array(json.loads(r.stdout))
    assert len(jax.devices()) == 1
    params, cfg, _ = load_reward_checkpoint(str(tmp_path / "run"), "last")
    train = stores[0]
    frames, lengths = train.padded()
    got = prefix_rewards(params, frames, lengths, train.instructions[train.instr_start[train.traj_task]], cfg=cfg)
    np.testing.assert_allclose(np.asarray(got), expected, atol=1e-5)


def test_resume_with_the_other_attention(stores, tmp_path):
    """attention is how, not what: a run made with the einsums resumes with the fused kernels (interpreted
    here) and ends where the einsum run does, same dropout masks included, up to float rounding."""
    train, _ = stores
    cfg = dataclasses.replace(CFG, steps=4, eval_every=4, attention="xla")
    train_reward(MODEL, SAMPLER, cfg, train, str(tmp_path / "a"), progress=False)
    train_reward(MODEL, SAMPLER, cfg, train, str(tmp_path / "b"), progress=False, stop_after=2)
    train_reward(MODEL, SAMPLER, dataclasses.replace(cfg, attention="fused"), train, str(tmp_path / "b"),
                 progress=False, resume=True)
    pa, _, _ = load_reward_checkpoint(str(tmp_path / "a"), "last")
    pb, _, _ = load_reward_checkpoint(str(tmp_path / "b"), "last")
    for x, y in zip(jax.tree_util.tree_leaves(pa), jax.tree_util.tree_leaves(pb)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-5, rtol=0)
    p0 = RewardTrainer(MODEL, SAMPLER, cfg, train).init_state().params  # and training moved them
    assert max(float(np.abs(np.asarray(x) - np.asarray(y)).max())
               for x, y in zip(jax.tree_util.tree_leaves(pa), jax.tree_util.tree_leaves(p0))) > 1e-4


# -- validation split: 'best' is never selected on the data it is scored on ----------------------------

from rewind_jax.data.store import TrajectoryStore  # noqa: E402
from rewind_jax.reward.trainer import (RewardSetupError, check_validation_split,  # noqa: E402
                                       describe_reward_checkpoint, validation_split)


def _marked_store(counts=(3, 1, 2, 4), frame_dim=16, text_dim=8):
    """Trajectory k's frames carry k + 1 in channel 0 (so a sampled frame tells its trajectory); task j has
    counts[j] demos."""
    rng = np.random.default_rng(0)
    trajs, tasks, k = [], [], 0
    for j, n in enumerate(counts):
        for _ in range(n):
            x = rng.normal(size=(int(rng.integers(8, 20)), frame_dim)).astype(np.float32)
            x[:, 0] = k + 1
            trajs.append(x), tasks.append(f"t{j}")
            k += 1
    instr = {f"t{j}": rng.normal(size=(2, text_dim)) for j in range(len(counts))}
    return TrajectoryStore.build(trajs, tasks, instr, metadata={"frame_encoder": "marked", "text_encoder": "x"})


def test_validation_split_holds_out_one_demo_per_task_with_two_or_more():
    store = _marked_store()
    train, val, info = validation_split(store, holdout=1, seed=0)
    assert set(info["held_out"]) == {"t0", "t2", "t3"} and info["tasks_without_validation"] == ["t1"]
    assert all(len(v) == 1 for v in info["held_out"].values())
    assert val.num_trajectories == 3 and val.task_names == ("t0", "t2", "t3")
    assert train.num_trajectories == store.num_trajectories - 3 and train.task_names == store.task_names
    held = sorted(k for v in info["held_out"].values() for k in v)
    assert sorted(int(val.trajectory(i)[0, 0]) - 1 for i in range(3)) == held
    assert not {int(train.trajectory(i)[0, 0]) - 1 for i in range(train.num_trajectories)} & set(held)
    # deterministic per seed; another seed may hold out other demos
    assert validation_split(store, 1, 0)[2] == info
    assert any(validation_split(store, 1, s)[2]["held_out"] != info["held_out"] for s in range(1, 6))
    # one demo per task everywhere: no split at all
    one = _marked_store(counts=(1, 1))
    t, v, i = validation_split(one, 1, 0)
    assert t is one and v is None and i["source"] == "none" and i["tasks_without_validation"] == ["t0", "t1"]
    assert validation_split(store, 0, 0)[1] is None
    with pytest.raises(RewardSetupError, match="val_holdout"):
        validation_split(store, -1, 0)


def test_sampler_never_draws_the_validation_demos():
    from rewind_jax.reward.sampler import sample_batch
    store = _marked_store()
    train, val, info = validation_split(store, holdout=1, seed=0)
    trainer = RewardTrainer(MODEL, SAMPLER, CFG, train)
    drawn = set()
    for i in range(40):
        b = sample_batch(jax.random.PRNGKey(i), trainer.target, None, cfg=SAMPLER)
        drawn |= set(np.unique(np.asarray(b["frames"])[..., 0]).astype(int).tolist())
    held = {k + 1 for v in info["held_out"].values() for k in v}
    assert drawn == {k + 1 for k in range(store.num_trajectories)} - held  # every training demo, no held-out one


def test_best_is_selected_on_validation_and_eval_is_only_logged(stores, tmp_path):
    train, held = stores  # 4 tasks x 3 demos; held = other demos of the same tasks (logged as eval/*)
    s = train_reward(MODEL, SAMPLER, CFG, train, str(tmp_path / "r"), eval_store=held, progress=False)
    cfg = json.load(open(tmp_path / "r" / "config.json"))
    v = cfg["validation"]
    assert v["source"] == "held-out demos of the training tasks" and v["val_trajectories"] == 4
    assert v["train_trajectories"] == 8 and sorted(v["held_out"]) == list(train.task_names)
    assert cfg["reward"]["best_metric"] == "val/demo_spearman" and cfg["reward"]["val_holdout"] == 1
    recs = [json.loads(l) for l in open(tmp_path / "r" / "metrics.jsonl")]
    evals = [r for r in recs if "val/demo_spearman" in r]
    assert [r["step"] for r in evals] == [4, 8] and all("eval/demo_spearman" in r for r in evals)
    best = json.load(open(tmp_path / "r" / "checkpoints" / "best.json"))
    top = max(evals, key=lambda r: r["val/demo_spearman"])
    assert best["step"] == top["step"] and best["value"] == top["val/demo_spearman"]
    assert s["best_step"] == best["step"] and s["best_metric"] == "val/demo_spearman"
    info = describe_reward_checkpoint(str(tmp_path / "r"), "best")
    assert info["which"] == "best" and info["selected_on"] == "validation" and not info["test_set_selected"]
    assert info["step"] == best["step"] and info["short"] == f"best-on-val step {best['step']}"
    assert "best on validation (val/demo_spearman" in info["label"] and f"step {best['step']}" in info["label"]
    last = describe_reward_checkpoint(str(tmp_path / "r"), "last")
    assert last["which"] == "last" and last["step"] == 8 and last["short"] == "last step 8"
    with pytest.raises(RewardSetupError, match="best_metric.*never selected on --data.eval"):
        train_reward(MODEL, SAMPLER, dataclasses.replace(CFG, best_metric="eval/demo_spearman"), train,
                     str(tmp_path / "x"), eval_store=held, progress=False)
    assert not (tmp_path / "x").exists()


def test_run_without_validation_keeps_no_best_and_says_so(tmp_path):
    one = synthetic_store(**{**DATA, "demos_per_task": 1})
    train_reward(MODEL, SAMPLER, dataclasses.replace(CFG, steps=4), one, str(tmp_path / "r"), progress=False)
    info = describe_reward_checkpoint(str(tmp_path / "r"), "best")
    assert info["which"] == "last" and info["step"] == 4 and "had no validation split" in info["label"]
    assert json.load(open(tmp_path / "r" / "config.json"))["validation"]["source"] == "none"


def test_validation_store_must_not_overlap_training_or_eval_tasks(stores):
    train, held = stores
    with pytest.raises(RewardSetupError, match="also training trajectory"):
        check_validation_split(train, train.subset([0, 5]))
    unseen = synthetic_store(**DATA, task_prefix="unseen", demo_seed=9)
    with pytest.raises(RewardSetupError, match="eval tasks.*not training tasks"):
        check_validation_split(train, unseen.subset([0, 3]), eval_store=unseen.subset([1, 4]))
    with pytest.raises(RewardSetupError, match="also trajectory .* of the eval store"):
        check_validation_split(train, held.subset([0]), eval_store=held)
    check_validation_split(train, held, eval_store=unseen)  # other demos of the training tasks: fine


def test_legacy_eval_selected_run_is_labelled_and_not_resumed(stores, tmp_path):
    train, held = stores
    run = tmp_path / "old"
    train_reward(MODEL, SAMPLER, CFG, train, str(run), eval_store=held, progress=False, stop_after=4)
    cfg = json.load(open(run / "config.json"))  # as written before the validation split
    cfg["reward"]["best_metric"] = "eval/demo_spearman"
    del cfg["reward"]["val_holdout"], cfg["validation"]
    json.dump(cfg, open(run / "config.json", "w"))
    info = describe_reward_checkpoint(str(run), "best")
    assert info["test_set_selected"] and info["selected_on"] == "eval" and info["short"] == "best-on-eval step 4"
    assert "optimistic" in info["label"]
    with pytest.raises(CheckpointError, match="selects its best checkpoint on 'eval/demo_spearman'.*new --out"):
        train_reward(MODEL, SAMPLER, CFG, train, str(run), eval_store=held, progress=False, resume=True)
    params, mcfg, _ = load_reward_checkpoint(str(run), "last")  # the old folder still loads
    assert mcfg == MODEL


# -- a run that fails before its first checkpoint does not bind its folder ------------------------------

def test_failure_before_first_checkpoint_does_not_block_a_rerun(stores, tmp_path, monkeypatch):
    train, _ = stores
    out = str(tmp_path / "r")
    wide = dataclasses.replace(MODEL, frame_dim=24)
    with pytest.raises(ValueError, match="frame_dim=16.*expects frame_dim=24.*--model.frame-dim"):
        train_reward(wide, SAMPLER, CFG, train, out, progress=False)
    assert not os.path.exists(os.path.join(out, "config.json"))  # refused before the folder was touched

    def crash(self, state, n):
        raise RuntimeError("killed before the first checkpoint")
    monkeypatch.setattr(RewardTrainer, "train", crash)
    with pytest.raises(RuntimeError, match="killed"):
        train_reward(MODEL, SAMPLER, CFG, train, out, progress=False)
    assert os.path.exists(os.path.join(out, "config.json")) and not os.listdir(os.path.join(out, "checkpoints", "last"))
    monkeypatch.undo()
    # the same command runs again in the same folder, and so does a changed one (nothing was saved to resume)
    other = dataclasses.replace(CFG, steps=4, lr=CFG.lr / 2)
    assert train_reward(MODEL, SAMPLER, other, train, out, progress=False)["step"] == 4
    assert json.load(open(os.path.join(out, "config.json")))["reward"]["lr"] == CFG.lr / 2
    assert not os.path.exists(os.path.join(out, "config.json.attempt"))
    # once a checkpoint exists the folder is bound: a changed config is refused, as before
    with pytest.raises(CheckpointError, match="another config.*reward.steps: 4 != 8"):
        train_reward(MODEL, SAMPLER, dataclasses.replace(other, steps=8), train, out, progress=False, resume=True)


# -- the CLI: frame width from the data, truthful encoder names ----------------------------------------

def _release_state_file(path, width=39, text_dim=384, tasks=("reach", "push"), seed=0):
    import h5py
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        for t in tasks:
            g = f.create_group(t)
            g.create_dataset("minilm_lang_embedding", data=rng.normal(size=(2, text_dim)).astype(np.float32))
            for i in range(3):
                g.create_dataset(f"traj_{i}", data=rng.uniform(-1, 1, (20, width)).astype(np.float32))


def test_cli_takes_frame_width_from_the_data_and_records_the_encoders_truthfully(tmp_path):
    sys.path.insert(0, ROOT)
    import train as train_cli
    from rewind_jax.data.release import UNKNOWN_ENCODER
    path = tmp_path / "state.h5"
    _release_state_file(path)
    out = tmp_path / "run"
    args = ["--preset", "tiny", "--data.train", str(path), "--reward.steps", "4", "--reward.eval-every", "4",
            "--no-progress", "--model.num-layers", "1", "--sampler.batch-size", "16"]
    train_cli.main(args + ["--out", str(out)])  # tiny's frame_dim 32 / text_dim 16 give way to the file's 39 / 384
    cfg = json.load(open(out / "config.json"))
    assert cfg["model"]["frame_dim"] == 39 and cfg["model"]["text_dim"] == 384
    md = cfg["data_metadata"]
    assert md["frame_encoder"] == md["text_encoder"] == UNKNOWN_ENCODER  # not dinov2 / MiniLM-L12 defaults
    assert md["frame_dtype"] == "float32" and md["source"] == "release"
    params, mcfg, _ = load_reward_checkpoint(str(out), "last")
    assert mcfg.frame_dim == 39 and params["video_proj"]["kernel"].shape[0] == 39
    # a width the user set that the data does not have: one line naming the flag, the file and the width
    r = subprocess.run([sys.executable, "train.py", *args, "--model.frame-dim", "32", "--out", str(tmp_path / "y")],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert "train.py: error: --model.frame-dim 32" in r.stderr and str(path) in r.stderr and "39-D frames" in r.stderr
    assert not (tmp_path / "y").exists()
    with pytest.raises(SystemExit, match="--data.val and --data.eval are the same file"):
        train_cli.main(args + ["--out", str(tmp_path / "z"), "--data.val", str(path), "--data.eval", str(path)])
    with pytest.raises(SystemExit, match=r"--data.val: .*nope\.h5 does not exist"):
        train_cli.main(args + ["--out", str(tmp_path / "z"), "--data.val", str(tmp_path / "nope.h5")])
