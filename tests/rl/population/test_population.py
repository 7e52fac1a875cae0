"""A population of online runs equals the same runs made one at a time (issue 31).

Four runs (reach / reach-wall x ReWiND / Sparse, three seeds, two offline policies; tiny networks, the
state encoder, 2 envs per run, 96 env steps each) are made in one child process with 4 forced host
devices (tests/population_scenario.py): four separate ``train_online`` runs, the same four as a
population on 1 device (A), on 4 devices with the runs sharded over the 'runs' mesh axis, stopped
mid-episode and resumed (B), the Sparse runs alone without a reward model (C), and the Pre-train
baseline. The tests compare what they wrote: replay rows, actions, SAC parameters, logged metrics.
"""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from tests import population_scenario as sc
from rewind_jax.rl import online, replay as rb
from rewind_jax.rl.labels import load_transitions, save_transitions
from rewind_jax.rl.population import RunSpec, load_population_state, run_dir, train_population
from rewind_jax.rl.population import steps as ps

from tests.paths import ROOT  # noqa: E402  (the repo root)


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("population"))
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    # 4 host devices for the sharded population; low backend optimisation only shortens the compiles
    # (every run of the comparison is made in this one child, under the same flags)
    env.update(XLA_FLAGS="--xla_force_host_platform_device_count=4 --xla_backend_optimization_level=0",
               JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join([ROOT, os.path.join(ROOT, "tests")]))
    r = subprocess.run([sys.executable, os.path.join(ROOT, "tests", "population_scenario.py"), out],
                       capture_output=True, text=True, env=env, cwd=ROOT, timeout=900)
    assert r.returncode == 0, r.stderr[-4000:]
    with open(os.path.join(out, "scenario.json")) as f:
        res = json.load(f)
    p = sc.paths(out)
    specs = sc.run_specs(out)
    return {"out": out, "paths": p, "res": res, "specs": specs, "cases": dict(np.load(os.path.join(out, "cases.npz"))),
            "pop": {k: load_population_state(p[k])[0] for k in ("A", "B", "C")},
            "single": {s.name: _load_single(os.path.join(p["single"], s.name)) for s in specs}}


def _load_single(d):
    """online.load_online_state(d)[0], restored into an abstract target (no network initialisation)."""
    from rewind_jax.checkpoint import RunCheckpoints
    cfg, sac_cfg = online._online_config(d)
    ckpt = RunCheckpoints(d)
    try:
        return ckpt.restore(jax.eval_shape(lambda: online._full_target(cfg, sac_cfg)), which="last")
    finally:
        ckpt.close()


def _lines(d, key):
    return [json.loads(l) for l in open(os.path.join(d, "metrics.jsonl")) if key in l]


def _run(state, r):
    return {k: ps.unstack(state[k], r) for k in ("sac", "replay", "episodes")}


def _assert_same_run(a, b, atol=1e-5):
    for k in rb._keys(b["replay"]) + ("success", "size", "ptr"):
        np.testing.assert_allclose(np.asarray(getattr(a["replay"], k)), np.asarray(getattr(b["replay"], k)),
                                   rtol=1e-5, atol=atol, err_msg=k)
    _assert_same_params(a["sac"], b["sac"])


def _assert_same_params(a, b, lr=3e-4):
    """The same SAC updates in a different float order (vmap batches the reductions): nearly every entry
    agrees to 1e-4. Adam turns a near-zero gradient's sign flip into a whole step of size lr, so a rare
    entry (a hidden unit active on few samples) may drift by a few lr (seen: 1 entry of a critic's last
    kernel off by 3.8e-4 = 1.3 lr, every other within 1e-7). A wrong key, batch or run order moves
    most entries by far more."""
    xs, ys = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(xs) == len(ys) and all(np.shape(x) == np.shape(y) for x, y in zip(xs, ys))
    d = np.concatenate([np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)).ravel()
                        for x, y in zip(xs, ys)])
    assert (d > 1e-4).mean() <= 1e-3 and d.max() <= 4 * lr, (
        f"SAC states: max |diff| {d.max():.3g}, {int((d > 1e-4).sum())} of {d.size} entries beyond 1e-4")


def _assert_same_logs(a_dir, b_dir, train_keys=("train/episodes", "train/return_env_mean", "critic_loss", "entropy")):
    ev_a, ev_b = _lines(a_dir, "eval/success"), _lines(b_dir, "eval/success")
    assert [e["env_step"] for e in ev_a] == [e["env_step"] for e in ev_b] == [0, 48, 96]
    for a, b in zip(ev_a, ev_b):
        assert (a["task"], a["seed"]) == (b["task"], b["seed"])
        assert a["eval/success"] == b["eval/success"] and a["eval/length"] == b["eval/length"]
        for k in ("eval/env_return", "eval/reward_return"):
            assert a[k] == pytest.approx(b[k], rel=1e-4), k
    tr_b = _lines(b_dir, "perf/env_steps_per_s")
    # a run stopped early (stop_after) also logged at its stop step
    tr_a = [t for t in _lines(a_dir, "perf/env_steps_per_s") if t["env_step"] in {u["env_step"] for u in tr_b}]
    assert [t["env_step"] for t in tr_a] == [t["env_step"] for t in tr_b] == [32, 64, 96]
    for a, b in zip(tr_a, tr_b):
        for k in train_keys:
            assert (k in a) == (k in b), k
            if k in b:
                assert a[k] == pytest.approx(b[k], rel=1e-4, abs=1e-5), k


def test_population_equals_separate_runs(scenario):
    res, p = scenario["res"], scenario["paths"]
    pop, cfg = scenario["pop"]["A"], json.load(open(os.path.join(p["A"], "config.json")))
    assert [r["name"] for r in cfg["population"]["runs"]] == [s.name for s in scenario["specs"]]
    a = res["A"]
    assert a["num_runs"] == 4 and a["num_devices"] == 1 and a["env_step"] == 96 and a["env_steps"] == 4 * 96
    for r, spec in enumerate(scenario["specs"]):
        d = os.path.join(p["single"], spec.name)
        one = scenario["single"][spec.name]
        mine = _run(pop, r)
        # the first actions (env 0's first episode, rows 0..H-1), sampled with the run's own keys
        first = np.asarray(one["replay"].actions[:sc.H])
        np.testing.assert_allclose(np.asarray(mine["replay"].actions[:sc.H]), first, atol=1e-6)
        assert np.abs(first).max() > 0.01
        _assert_same_run(mine, one)
        assert int(mine["replay"].size) == 96 and int(mine["sac"].step) == 96 - 32
        single = res[f"single/{spec.name}"]
        mine_s = a["runs"][spec.name]
        assert mine_s["updates"] == single["updates"] == 96 - 32 and mine_s["episodes"] == single["episodes"]
        for k in ("critic_loss", "actor_loss", "q_mean", "temperature"):
            assert mine_s[f"last/{k}"] == pytest.approx(single[f"last/{k}"], rel=1e-4, abs=1e-5), k
        rd = run_dir(p["A"], spec)
        _assert_same_logs(rd, d)
        assert {e["method"] for e in _lines(rd, "eval/success")} == {spec.method_name}
        # the run's folder reads like a single run's: its config and best policy
        actor, _, rcfg = online.load_online_checkpoint(rd, "best")
        assert rcfg["online"]["reward_source"] == spec.reward_source and rcfg["online"]["seed"] == spec.seed
        assert rcfg["online_dims"]["task"] == spec.task
        ref, _, _ = online.load_online_checkpoint(d, "best")
        for x, y in zip(jax.tree_util.tree_leaves(actor.params), jax.tree_util.tree_leaves(ref.params)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-4)
    assert a["env_steps_per_s"] > 0 and set(a["timing"]) >= {"act", "update", "env", "label", "eval", "checkpoint"}


def test_population_on_4_devices_resumed_equals_uninterrupted(scenario):
    res, p = scenario["res"], scenario["paths"]
    assert res["B_first"]["num_devices"] == 4 and res["B_first"]["env_step"] == sc.STOP
    assert res["B"]["env_step"] == 96
    # the resumed population (same mesh) compiled none of the loop's functions again
    first, resumed = res["compiled_first"], res["compiled_resume"]
    assert set(first) >= {"act_all", "train_all", "observe_all", "record_all", "start_all", "finish_all",
                          "label_prefixes", "eval_actions"}
    assert all(first[k] >= 1 for k in ("act_all", "train_all", "finish_all", "label_prefixes")), first
    assert resumed == first
    # the folder is refused for a fresh start, and for a resume under another config
    assert "already holds checkpoints" in res["refused"]["fresh"]
    assert "made with another config" in res["refused"]["config"] and "online.env_steps" in res["refused"]["config"]
    a, b = scenario["pop"]["A"], scenario["pop"]["B"]
    for r, spec in enumerate(scenario["specs"]):
        _assert_same_run(_run(b, r), _run(a, r))
        _assert_same_logs(run_dir(p["B"], spec), run_dir(p["A"], spec))


def test_sparse_runs_never_reach_the_reward_model(scenario):
    res, p = scenario["res"], scenario["paths"]
    specs = scenario["specs"]
    rewind = {r for r, s in enumerate(specs) if s.reward_source == "rewind"}
    labelled = [tuple(x) for x in res["labelled"]]
    assert labelled and {r for r, _ in labelled} == rewind
    # every ReWiND episode was labelled, once: 96 / 2 env steps per env / H = 3 episodes per env
    assert sorted(labelled) == sorted((r, i) for r in rewind for i in range(2) for _ in range(96 // 2 // sc.H))
    pop = scenario["pop"]["A"]
    for r, spec in enumerate(specs):
        buf = _run(pop, r)["replay"]
        rew, size = np.asarray(buf.rewards), int(buf.size)
        if spec.reward_source == "sparse":
            np.testing.assert_array_equal(rew, sc.BONUS * np.asarray(buf.dones))  # bonus on success steps, else 0
        else:
            assert np.std(rew[:size]) > 0
    # C: a Sparse-only population in a process whose reward model raises if called, and with no reward run
    c, c_specs = res["C"], sc.sparse_specs(scenario["out"])
    assert c["env_step"] == 48 and set(c["runs"]) == {s.name for s in c_specs}
    popc, cfg = scenario["pop"]["C"], json.load(open(os.path.join(p["C"], "config.json")))
    assert cfg["online_dims"]["reward_ckpt"] is None
    for r, spec in enumerate(c_specs):
        buf = _run(popc, r)["replay"]
        assert int(buf.size) == 2 * sc.H  # each env finished one episode in its 24 steps
        np.testing.assert_array_equal(np.asarray(buf.rewards), sc.BONUS * np.asarray(buf.dones))
        assert "eval/reward_return" not in _lines(run_dir(p["C"], spec), "eval/success")[0]


def test_finish_all_equals_the_single_runs_finish_for_every_source(scenario):
    c = scenario["cases"]
    sources, ended, lengths, success = (c[f"finish/{k}"] for k in ("sources", "ended", "lengths", "success"))
    for r, src in enumerate(sources):
        idx = np.flatnonzero(ended[r])
        assert int(c[f"finish/pop/{r}/size"]) == lengths[r, idx].sum()
        for key in ("obs", "actions", "rewards", "next_obs", "dones", "success", "size", "ptr"):
            np.testing.assert_allclose(c[f"finish/pop/{r}/{key}"], c[f"finish/one/{r}/{key}"], rtol=1e-5, atol=1e-5,
                                       err_msg=f"run {r} ({src}) {key}")
        np.testing.assert_allclose(c["finish/rewards"][r, idx], c[f"finish/one/{r}/rewards_by_episode"], rtol=1e-5,
                                   atol=1e-5)
    # the sparse run's successful 9-step episode: the bonus on its last step, 0 elsewhere
    np.testing.assert_array_equal(c["finish/pop/1/rewards"][:9], np.eye(9)[-1] * sc.BONUS)
    assert c["finish/pop/1/rewards"][9:].sum() == 0


def test_train_some_leaves_inactive_runs_untouched(scenario):
    c = scenario["cases"]
    for r, active in enumerate(c["mask/active"]):
        leaves = sorted({k.split("/")[-1] for k in c if k.startswith(f"mask/pop/{r}/")}, key=int)
        want = "one" if active else "before"
        for j in leaves:
            np.testing.assert_allclose(c[f"mask/pop/{r}/{j}"], c[f"mask/{want}/{r}/{j}"], rtol=1e-5,
                                       atol=1e-6 if active else 0, err_msg=f"run {r} leaf {j}")
        if active:
            assert c["mask/critic_loss"][r] == pytest.approx(float(c[f"mask/one_critic_loss/{r}"]), rel=1e-5)
            assert any(not np.array_equal(c[f"mask/pop/{r}/{j}"], c[f"mask/before/{r}/{j}"]) for j in leaves)
        else:
            assert c["mask/critic_loss"][r] == 0.0


def test_pretrain_baseline_equals_the_sparse_runs_step_0_evaluation(scenario):
    res, p = scenario["res"], scenario["paths"]
    recs = {(x["task"], x["seed"]): x for x in res["pretrain"]}
    assert list(recs) == [(t, s) for t in sc.TASKS for s in (1, 2)]
    for spec in scenario["specs"]:
        if spec.reward_source != "sparse":
            continue
        step0 = _lines(os.path.join(p["single"], spec.name), "eval/success")[0]
        assert step0["env_step"] == 0
        got = recs[(spec.task, spec.seed)]
        assert got["eval/success"] == step0["eval/success"] and got["eval/length"] == step0["eval/length"]
        for k in ("eval/env_return", "eval/reward_return"):
            assert got[k] == pytest.approx(step0[k], rel=1e-4), k
    for t in sc.TASKS:  # one deterministic policy on fixed variations: the same numbers for every seed
        assert recs[(t, 1)]["eval/env_return"] == pytest.approx(recs[(t, 2)]["eval/env_return"], rel=1e-6)
    lines = _lines(os.path.join(scenario["out"], "pretrain", "pretrain", "reach", "seed1"), "eval/success")
    assert len(lines) == 1 and lines[0]["phase"] == "online" and lines[0]["env_step"] == 0


def test_population_refuses_a_bonus_its_offline_labels_were_not_made_with(tmp_path):
    """As train_online: every run whose rewards add the bonus ('rewind', 'sparse') is checked against the
    bonus recorded in its offline run's transitions.h5, before anything is trained."""
    from tests.rl.online.test_online import CFG, ENV, SCFG, make_runs
    r_dir, o_dir = make_runs(str(tmp_path))
    t_path = os.path.join(o_dir, "transitions.h5")
    arrays, info = load_transitions(t_path)
    save_transitions(t_path, arrays, {**info, "success_bonus": 7.0})
    for source in ("rewind", "sparse"):
        with pytest.raises(ValueError, match=r"success_bonus=7\.0 .*OnlineConfig\.success_bonus is 10\.0"):
            train_population([RunSpec("reach", 0, "env", o_dir), RunSpec("reach", 1, source, o_dir)], r_dir, None,
                             SCFG, CFG, str(tmp_path / source), progress=False, env_config=ENV)
        assert not os.path.exists(tmp_path / source / "config.json")
    with pytest.raises(ValueError, match="--online.no-check-success-bonus"):  # the message names the override
        train_population([RunSpec("reach", 0, "rewind", o_dir)], r_dir, None, SCFG,
                         dataclasses.replace(CFG, success_bonus=8.0), str(tmp_path / "x"), progress=False,
                         env_config=ENV)


@pytest.mark.parametrize("field,value", [("action_chunk", 2), ("offline_ratio", 0.5),
                                         ("batch_mix", "offline_failure_success"), ("reward_frame", "current")])
def test_population_refuses_the_single_run_options_it_does_not_implement(field, value):
    """Options only train_online implements are refused by name, not ignored."""
    from rewind_jax.rl.population.spec import check_online_config

    cfg = dataclasses.replace(online.OnlineConfig(), **{field: value})
    with pytest.raises(ValueError, match=f"population OnlineConfig.{field}: found {value!r}"):
        check_online_config(cfg)
    check_online_config(online.OnlineConfig())  # the defaults pass
