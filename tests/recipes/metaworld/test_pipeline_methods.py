"""The pipeline's Fig. 5 slices (--methods x --online-tasks x --online-seeds): which runs, which folders, which
calls, finished runs skipped, and the result read back by method by eval/curves.py. The training calls are
replaced by fakes that write what the real ones write (metrics.jsonl, config.json, a population's folder), so
these run in seconds; the last test runs the real population path on tiny runs, and test_pipeline.py the
real chain for ReWiND."""

import dataclasses
import json
import os
import shutil

import pytest

from tests import population_scenario as sc
from rewind_jax.eval import curves as C
from rewind_jax.recipes.metaworld import fig5 as F
from rewind_jax.recipes.metaworld import pipeline as PL
from rewind_jax.rl.labels import LabelConfig
from rewind_jax.rl.offline import OfflineConfig
from rewind_jax.rl.online import OnlineConfig


def test_fig5_preset_and_slices_from_the_command_line(tmp_path):
    cfg, out, stop = PL.parse_args(["--preset", "paper-state-fig5", "--out", str(tmp_path)])
    assert cfg.methods == ("rewind", "sparse", "pretrain") and len(cfg.online_tasks) == 8
    assert cfg.online_seeds == (0, 1, 2) and out == str(tmp_path) and stop is None
    runs = PL.method_runs(cfg, str(tmp_path))
    by = {m: [r for r in runs if r.method == m] for m in cfg.methods}
    assert len(by["rewind"]) == len(by["sparse"]) == 24 and len(by["pretrain"]) == 8  # pretrain: once per task
    assert {r.seed for r in by["pretrain"]} == {cfg.seed}
    assert PL.offline_dirs(cfg, str(tmp_path)) == {"rewind": str(tmp_path / "offline"),
                                                   "sparse": str(tmp_path / "offline-sparse")}
    r = by["sparse"][4]
    assert (r.task, r.seed, r.reward_source) == (cfg.online_tasks[1], 1, "sparse")
    assert r.run_dir == str(tmp_path / "online" / "sparse" / cfg.online_tasks[1] / "seed1")
    assert r.offline_dir == str(tmp_path / "offline-sparse")
    assert all(x.offline_dir == str(tmp_path / "offline") and x.reward_source == "rewind" for x in by["rewind"])
    assert all(x.reward_source is None and x.offline_dir.endswith("offline-sparse") for x in by["pretrain"])
    assert len({x.run_dir for x in runs}) == len(runs) == 56

    # a slice: one method, two tasks, one seed; only the offline run it needs
    cfg, _, _ = PL.parse_args(["--preset", "paper-state-fig5", "--methods", "sparse", "--online-tasks", "reach-wall",
                               "door-lock", "--online-seeds", "2"])
    assert PL.online_run_dirs(cfg, "o") == {
        ("sparse", "reach-wall", 2): os.path.join("o", "online", "sparse", "reach-wall", "seed2"),
        ("sparse", "door-lock", 2): os.path.join("o", "online", "sparse", "door-lock", "seed2")}
    assert list(PL.offline_dirs(cfg, "o")) == ["sparse"]
    cfg, _, _ = PL.parse_args(["--preset", "paper-state-fig5", "--methods", "pretrain", "--online-seeds", "1"])
    assert {r.seed for r in PL.method_runs(cfg, "o")} == {0} and list(PL.offline_dirs(cfg, "o")) == ["sparse"]
    cfg, _, _ = PL.parse_args(["--methods", "rewind"])  # the CPU main job: ReWiND only, as before
    assert PL.PipelineConfig().methods == ("rewind",) and list(PL.offline_dirs(cfg, "o")) == ["rewind"]
    for bad in ((), ("rewind", "rewind"), ("vlc",)):
        with pytest.raises(ValueError, match="methods: found"):
            PL.method_runs(dataclasses.replace(cfg, methods=bad), "o")
    with pytest.raises(SystemExit):
        PL.parse_args(["--methods", "vlc"])


def test_sparse_offline_config_labels_with_the_bonus_alone():
    off = OfflineConfig(steps=7, label=LabelConfig(success_bonus=200.0))
    if "reward_source" in {f.name for f in dataclasses.fields(LabelConfig)}:  # issue 31 part 1 merged
        sp = PL.sparse_offline_config(off)
        assert sp.label.reward_source == "sparse" and off.label.reward_source == "rewind"
        assert dataclasses.replace(sp, label=off.label) == off  # nothing else changes
    else:  # before it: the sparse methods refuse to run, naming what is missing
        with pytest.raises(ValueError, match="LabelConfig.reward_source"):
            PL.sparse_offline_config(off)


def _eval_lines(env_steps, task, seed, source, **extra):
    for s in (0, env_steps):
        v = (0.5 if source == "rewind" else 0.1) * (s > 0) + 0.01 * seed
        yield json.dumps({"step": s, "phase": "online", "env_step": s, "eval/success": v, "task": task,
                          "seed": seed, **extra}) + "\n"


class Fakes:
    """train_offline / train_online / train_population / pretrain_baseline stand-ins recording their calls
    (one ("online", run folder, task, seed, reward source, offline run, method) entry per SAC run, either
    learner) and writing the files the real ones write."""

    def __init__(self, env_steps):
        self.calls = []
        self.env_steps = env_steps
        self.stop_at = None  # train_population: stop there, as if killed (checkpoint, no final lines)
        self.kill_in_final_eval = False  # train_online: every line written, killed before the last checkpoint

    def train_offline(self, reward_ckpt, demos, iql_cfg, cfg, out_dir, *, resume, run_config, progress):
        self.calls.append(("offline", out_dir, cfg))
        os.makedirs(out_dir, exist_ok=True)
        with open(os.path.join(out_dir, "metrics.jsonl"), "w") as f:
            f.write(json.dumps({"step": cfg.steps, "phase": "offline", "loss": 0.1}) + "\n")
        os.makedirs(os.path.join(out_dir, "checkpoints", "last", str(cfg.steps)), exist_ok=True)  # after the line
        return {"step": cfg.steps}

    def train_online(self, task, reward_ckpt, offline_ckpt, sac_cfg, cfg, out_dir, *, resume, run_config, progress,
                     env_config):
        self.calls.append(("online", out_dir, task, cfg.seed, cfg.reward_source, offline_ckpt, run_config["method"]))
        os.makedirs(out_dir, exist_ok=True)
        with open(os.path.join(out_dir, "config.json"), "w") as f:  # as RunCheckpoints: run_config + online
            json.dump({**run_config, "online": {"reward_source": cfg.reward_source, "task": task, "seed": cfg.seed}}, f)
        with open(os.path.join(out_dir, "metrics.jsonl"), "w") as f:  # as train_online: no method field
            f.writelines(_eval_lines(self.env_steps, task, cfg.seed, cfg.reward_source))
        if not self.kill_in_final_eval:  # the last checkpoint comes after the final evaluation
            os.makedirs(os.path.join(out_dir, "checkpoints", "last", str(self.env_steps)), exist_ok=True)
        return {"env_step": self.env_steps}

    def train_population(self, runs, reward_ckpt, offline_ckpt, sac_cfg, cfg, out_dir, *, resume, progress,
                         env_config, run_dirs):
        assert offline_ckpt is None and cfg.env_steps == self.env_steps
        self.calls.append(("population", out_dir, tuple(r.name for r in runs), resume, cfg.instruction_store))
        end = self.env_steps if self.stop_at is None else self.stop_at
        # as rewind_jax.rl.population.train_population: the population's folder ...
        os.makedirs(os.path.join(out_dir, "checkpoints", "last", str(end)), exist_ok=True)
        with open(os.path.join(out_dir, "config.json"), "w") as f:
            json.dump({"online": {"env_steps": cfg.env_steps}, "population": {"runs": [
                {"name": r.name, "dir": os.path.abspath(d)} for r, d in zip(runs, run_dirs)]}}, f)
        for r, d in zip(runs, run_dirs):  # ... and each run's, as a single run's with "method" on every line
            self.calls.append(("online", d, r.task, r.seed, r.reward_source, r.offline_ckpt, r.method))
            os.makedirs(d, exist_ok=True)
            with open(os.path.join(d, "config.json"), "w") as f:
                json.dump({"method": r.method, "online": {"reward_source": r.reward_source, "task": r.task,
                                                          "seed": r.seed},
                           "population": {"dir": os.path.abspath(out_dir), "name": r.name}}, f)
            with open(os.path.join(d, "metrics.jsonl"), "w") as f:
                f.writelines(list(_eval_lines(self.env_steps, r.task, r.seed, r.reward_source,
                                              method=r.method))[:1 if self.stop_at else 2])
        return {"env_step": end, "num_runs": len(runs), "seconds": 1.0, "env_steps_per_s": 2.0,
                "runs": {r.name: {"updates": 7} for r in runs}}

    def pretrain_baseline(self, offline_ckpt, tasks, seeds, *, episodes, env_config, frame_encoder,
                          frame_encoder_path, frame_encoder_dtype, instruction_store, reward_ckpt, num_workers,
                          out_dir, method):
        self.calls.append(("pretrain", offline_ckpt, tuple(tasks), tuple(seeds), episodes, instruction_store))
        recs = []
        for t in tasks:  # as rewind_jax.rl.population.evaluation.pretrain_baseline
            for s in seeds:
                rec = {"task": t, "seed": s, "method": method, "env_step": 0, "eval/success": 0.2}
                d = os.path.join(out_dir, method, t, f"seed{s}")
                os.makedirs(d, exist_ok=True)
                with open(os.path.join(d, "metrics.jsonl"), "w") as f:
                    f.write(json.dumps({"step": 0, "phase": "online", **rec}) + "\n")
                recs.append(rec)
        return recs


def patch(monkeypatch, env_steps=300):
    """The training calls replaced where the online stage calls them (rewind_jax.recipes.metaworld.fig5)."""
    fk = Fakes(env_steps)
    for name in ("train_offline", "train_online", "train_population", "pretrain_baseline"):
        monkeypatch.setattr(F, name, getattr(fk, name))
    return fk


def base_config(**kw):
    kw = {"eval_tasks": ("reach-wall", "door-lock"), "online_tasks": ("reach-wall", "door-lock"),
          "online": dataclasses.replace(PL.PipelineConfig().online, env_steps=300, eval_episodes=3), **kw}
    return dataclasses.replace(PL.PipelineConfig(), **kw)


def sac_calls(fk):
    return [c for c in fk.calls if c[0] == "online"]


@pytest.mark.parametrize("population_size", [16, 1])
def test_slices_run_skip_finished_and_merge_by_method(tmp_path, monkeypatch, population_size):
    """Either learner (populations of at most 16 runs, or one train_online per run): the same runs in the
    same folders, the same skipping and the same curves."""
    fk = patch(monkeypatch)
    sparse_off = OfflineConfig(steps=11)  # what sparse_offline_config gives, whichever LabelConfig this is
    monkeypatch.setattr(F, "sparse_offline_config", lambda off: sparse_off)
    base = base_config(population_size=population_size)
    out, r_dir = str(tmp_path / "fig5"), str(tmp_path / "fig5" / "reward")
    store = os.path.join(out, "data", "eval_demos.emb.h5")

    # GPU call 1: ReWiND, seed 0
    s1 = dataclasses.replace(base, methods=("rewind",), online_seeds=(0,))
    assert list(PL.train_offline_methods(s1, out, r_dir, "demos", progress=False)) == ["rewind"]
    got = PL.run_online_methods(s1, out, r_dir, env_cfg=None, progress=False)
    assert sorted(got) == ["rewind/door-lock/seed0", "rewind/reach-wall/seed0"]
    assert ("online", os.path.join(out, "online", "rewind", "reach-wall", "seed0"), "reach-wall", 0, "rewind",
            os.path.join(out, "offline"), "rewind") in fk.calls
    # GPU call 2: every method, seeds 0-1, into the same folder: the finished runs are skipped
    fk.calls.clear()
    s2 = dataclasses.replace(base, methods=("rewind", "sparse", "pretrain"), online_seeds=(0, 1))
    assert list(PL.train_offline_methods(s2, out, r_dir, "demos", progress=False)) == ["sparse"]
    assert fk.calls == [("offline", os.path.join(out, "offline-sparse"), sparse_off)]
    got = PL.run_online_methods(s2, out, r_dir, env_cfg=None, progress=False)
    assert sorted(got) == ["pretrain/door-lock/seed0", "pretrain/reach-wall/seed0", "rewind/door-lock/seed1",
                           "rewind/reach-wall/seed1", "sparse/door-lock/seed0", "sparse/door-lock/seed1",
                           "sparse/reach-wall/seed0", "sparse/reach-wall/seed1"]
    sparse = [c for c in fk.calls if c[0] == "online" and c[4] == "sparse"]
    assert len(sparse) == 4 and all(c[5] == os.path.join(out, "offline-sparse") and c[6] == "sparse" for c in sparse)
    pops = [c for c in fk.calls if c[0] == "population"]
    if population_size == 1:  # the single-run learner: no population
        assert pops == [] and len(sac_calls(fk)) == 6
    else:  # the six unfinished SAC runs of the slice: one population, in method_runs order, in out/populations
        names = ("rewind/reach-wall/seed1", "rewind/door-lock/seed1", "sparse/reach-wall/seed0",
                 "sparse/reach-wall/seed1", "sparse/door-lock/seed0", "sparse/door-lock/seed1")
        assert pops == [("population", os.path.join(out, "populations", F.population_name(names)),
                        names, False, store)]
        assert got["sparse/door-lock/seed1"]["population"]["num_runs"] == 6
    # the zero-shot evaluations: one batched call (same offline run, seed and instruction store)
    assert [c for c in fk.calls if c[0] == "pretrain"] == [
        ("pretrain", os.path.join(out, "offline-sparse"), ("reach-wall", "door-lock"), (0,), 3, store)]
    # a third call finds everything done
    fk.calls.clear()
    assert PL.train_offline_methods(s2, out, r_dir, "demos", progress=False) == {}
    assert PL.run_online_methods(s2, out, r_dir, env_cfg=None, progress=False) == {} and fk.calls == []

    # eval.py curves over the folder: three methods (train_online's lines carry none: from its config.json)
    res = C.learning_curves([os.path.join(out, "online")], str(tmp_path / "curves"), reps=50)
    assert list(res["methods"]) == ["rewind", "sparse", "pretrain"]
    assert res["methods"]["rewind"]["aggregate"]["n_runs"] == 4 and res["methods"]["pretrain"]["zero_shot"]
    t = res["table"]["methods"]
    assert t["rewind"]["env_step"] == 300 and t["sparse"]["iqm"] == pytest.approx(0.105)
    assert t["pretrain"]["iqm"] == pytest.approx(0.2) and t["pretrain"]["n_runs"] == 2


def test_runs_killed_before_their_last_checkpoint_are_not_finished(tmp_path, monkeypatch):
    """train_online writes its last lines, evaluates, then checkpoints; the offline loop logs, then
    checkpoints. A run killed in between has metrics.jsonl at its end and no checkpoint there: the next call
    trains it again (it resumes), and the call after finds it done."""
    fk = patch(monkeypatch)
    cfg = base_config(methods=("rewind",), online_seeds=(0,), population_size=1)
    out, r_dir = str(tmp_path), str(tmp_path / "reward")
    assert list(PL.train_offline_methods(cfg, out, r_dir, "demos", progress=False)) == ["rewind"]
    shutil.rmtree(os.path.join(out, "offline", "checkpoints", "last", str(cfg.offline.steps)))
    assert list(PL.train_offline_methods(cfg, out, r_dir, "demos", progress=False)) == ["rewind"]
    assert PL.train_offline_methods(cfg, out, r_dir, "demos", progress=False) == {}

    fk.kill_in_final_eval = True
    PL.run_online_methods(cfg, out, r_dir, env_cfg=None, progress=False)
    fk.calls.clear()
    fk.kill_in_final_eval = False
    got = PL.run_online_methods(cfg, out, r_dir, env_cfg=None, progress=False)
    assert sorted(got) == ["rewind/door-lock/seed0", "rewind/reach-wall/seed0"] and len(sac_calls(fk)) == 2
    fk.calls.clear()
    assert PL.run_online_methods(cfg, out, r_dir, env_cfg=None, progress=False) == {} and fk.calls == []


def test_populations_of_at_most_population_size_runs_resume_when_interrupted(tmp_path, monkeypatch):
    fk = patch(monkeypatch)
    out, r_dir = str(tmp_path), str(tmp_path / "reward")
    cfg = base_config(methods=("rewind", "sparse"), online_seeds=(0, 1), population_size=3)
    names = [r.name for r in PL.method_runs(cfg, out)]
    assert len(names) == 8
    # interrupted: three populations of 3, 3, 2 runs in method_runs order, each stopped at a checkpoint
    fk.stop_at = 100
    got = PL.run_online_methods(cfg, out, r_dir, env_cfg=None, progress=False)
    pops = [c for c in fk.calls if c[0] == "population"]
    assert [c[2] for c in pops] == [tuple(names[:3]), tuple(names[3:6]), tuple(names[6:])]
    assert [c[1] for c in pops] == [os.path.join(out, "populations", F.population_name(c[2])) for c in pops]
    assert not any(c[3] for c in pops) and set(got) == set(names) and got[names[0]]["env_step"] == 100
    # the same command again: every population resumes (its runs, its folder), no new one
    fk.calls.clear()
    fk.stop_at = None
    PL.run_online_methods(cfg, out, r_dir, env_cfg=None, progress=False)
    assert [c for c in fk.calls if c[0] == "population"] == [(*c[:3], True, c[4]) for c in pops]
    fk.calls.clear()
    assert PL.run_online_methods(cfg, out, r_dir, env_cfg=None, progress=False) == {} and fk.calls == []

    # a population interrupted in its last evaluation (some runs' logs at env_steps, no last checkpoint at
    # env_steps) resumes whole; a slice holding part of an unfinished population is refused, naming it
    shutil.rmtree(os.path.join(pops[0][1], "checkpoints", "last", "300"))
    part = dataclasses.replace(cfg, methods=("rewind",), online_seeds=(0,))  # names[0], names[2] of pops[0]
    with pytest.raises(ValueError, match=r"an unfinished population of runs .*'rewind/reach-wall/seed1'.* not in "
                                         r"this call's slice"):
        PL.run_online_methods(part, out, r_dir, env_cfg=None, progress=False)
    assert fk.calls == []
    PL.run_online_methods(cfg, out, r_dir, env_cfg=None, progress=False)
    assert [c for c in fk.calls if c[0] == "population"] == [(*pops[0][:3], True, pops[0][4])]

    # a new slice adds runs: only they form a population (0 = all unfinished runs in one)
    fk.calls.clear()
    more = dataclasses.replace(cfg, online_seeds=(0, 1, 2), population_size=0)
    PL.run_online_methods(more, out, r_dir, env_cfg=None, progress=False)
    new = [r.name for r in PL.method_runs(more, out) if r.seed == 2]
    assert [c[2:4] for c in fk.calls if c[0] == "population"] == [(tuple(new), False)]


def test_learner_choice_and_bad_input(tmp_path, monkeypatch):
    fk = patch(monkeypatch)
    out, r_dir = str(tmp_path), str(tmp_path / "reward")
    for bad in (-1, 2.0, True):
        with pytest.raises(ValueError, match="population_size: found"):
            PL.run_online_methods(base_config(population_size=bad), out, r_dir, env_cfg=None, progress=False)
        with pytest.raises(ValueError, match="population_size: found"):
            PL.run_pipeline(base_config(population_size=bad), str(tmp_path / "p"), progress=False)
    assert PL.parse_args(["--population-size", "1"])[0].population_size == 1
    assert PL.PipelineConfig().population_size == 16 and PL.METHODS == C.METHODS
    # what only the single-run learner does: the population refuses it, naming the way out
    chunked = base_config(methods=("rewind",), online=dataclasses.replace(base_config().online, action_chunk=2))
    with pytest.raises(ValueError, match=r"action_chunk.*--population-size 1"):
        PL.run_online_methods(chunked, out, r_dir, env_cfg=None, progress=False)
    assert fk.calls == []
    PL.run_online_methods(dataclasses.replace(chunked, population_size=1), out, r_dir, env_cfg=None, progress=False)
    assert [c[0] for c in fk.calls] == ["online", "online"]
    # an interrupted single run continues with train_online under the population learner; a population's
    # unfinished run is refused by the single-run learner
    one = base_config(methods=("sparse",), online_tasks=("door-lock",))
    d = PL.online_run_dirs(one, out)[("sparse", "door-lock", 0)]
    os.makedirs(os.path.join(d, "checkpoints"))
    fk.calls.clear()
    PL.run_online_methods(one, out, r_dir, env_cfg=None, progress=False)
    assert [c[:2] for c in fk.calls] == [("online", d)]
    fk.stop_at = 100
    shutil.rmtree(d)
    PL.run_online_methods(one, out, r_dir, env_cfg=None, progress=False)  # a population, stopped
    with pytest.raises(ValueError, match="unfinished run of the population learner"):
        PL.run_online_methods(dataclasses.replace(one, population_size=1), out, r_dir, env_cfg=None, progress=False)
    shutil.rmtree(os.path.join(out, "populations"))  # its population gone: the run folder must go too
    with pytest.raises(ValueError, match="delete the run folder to start it over"):
        PL.run_online_methods(one, out, r_dir, env_cfg=None, progress=False)


def test_population_path_for_real_writes_runs_the_curves_read(tmp_path, monkeypatch):
    """The real online stage on tiny runs (population_scenario's world: random reward model, two IQL inits,
    horizon 16, 2 envs x 96 env steps): ReWiND and Sparse on one task x 2 seeds as one population, killed
    at env step 48 and resumed by the same call, plus Pre-train; eval.py curves groups the three methods,
    and a further call skips everything."""
    out = str(tmp_path)
    sc.make_world(out)
    os.rename(os.path.join(out, "offline-rewind"), os.path.join(out, "offline"))  # the pipeline's layout
    _, _, sac_cfg, env = sc.configs()
    online = dataclasses.replace(sc.online_config(os.path.join(out, "instructions.emb.h5")), eval_at_start=True)
    cfg = dataclasses.replace(PL.PipelineConfig(), methods=("rewind", "sparse", "pretrain"),
                              online_tasks=("reach-wall",), online_seeds=(0, 1), sac=sac_cfg, online=online)
    r_dir = os.path.join(out, "reward")
    real = F.train_population
    monkeypatch.setattr(F, "train_population", lambda *a, **k: real(*a, **k, stop_after=48))  # as if killed
    first = PL.run_online_methods(cfg, out, r_dir, env, progress=False)
    sac_names = ["rewind/reach-wall/seed0", "rewind/reach-wall/seed1", "sparse/reach-wall/seed0",
                 "sparse/reach-wall/seed1"]
    assert sorted(first) == ["pretrain/reach-wall/seed0"] + sac_names
    assert {first[n]["env_step"] for n in sac_names} == {48}
    monkeypatch.setattr(F, "train_population", real)
    again = PL.run_online_methods(cfg, out, r_dir, env, progress=False)  # resumes at 48, not from 0
    assert sorted(again) == sac_names
    pop = again[sac_names[0]]["population"]
    assert pop["num_runs"] == 4 and pop["dir"] == os.path.join(out, "populations", F.population_name(sac_names))
    for n in sac_names:
        assert again[n]["env_step"] == 96 and again[n]["updates"] == 96 - 32
        d = os.path.join(out, "online", *n.split("/"))
        rc = json.load(open(os.path.join(d, "config.json")))
        assert rc["method"] == n.split("/")[0] and rc["online"]["reward_source"] == n.split("/")[0]
        assert rc["online"]["seed"] == int(n[-1]) and os.path.isdir(os.path.join(d, "checkpoints", "best"))
        steps = [json.loads(l)["env_step"] for l in open(os.path.join(d, "metrics.jsonl")) if "eval/success" in l]
        assert steps == [0, 48, 96]  # one line per evaluation: the resumed run's log reads as one run's
    assert json.load(open(os.path.join(pop["dir"], "config.json")))["population"]["runs"][0]["dir"] == \
        os.path.abspath(os.path.join(out, "online", "rewind", "reach-wall", "seed0"))

    res = C.learning_curves([os.path.join(out, "online")], str(tmp_path / "curves"), reps=50)
    assert list(res["methods"]) == ["rewind", "sparse", "pretrain"]
    assert res["methods"]["rewind"]["aggregate"]["n_runs"] == res["methods"]["sparse"]["aggregate"]["n_runs"] == 2
    assert res["methods"]["pretrain"]["zero_shot"] and res["table"]["methods"]["rewind"]["env_step"] == 96
    # the population folder's own metrics.jsonl (throughput) is not read as a run
    assert C.collect_evals([out])["series"].keys() == C.collect_evals([os.path.join(out, "online")])["series"].keys()
    assert PL.run_online_methods(cfg, out, r_dir, env, progress=False) == {}
