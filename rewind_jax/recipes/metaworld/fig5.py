"""The pipeline's online stage by method (paper Fig. 5, issue 31): which runs a PipelineConfig asks for,
where each lives, and the calls that make them. rewind_jax.recipes.metaworld.pipeline (the job, ``python -m
rewind_jax.pipeline``) runs it and re-exports its names.

Runs: methods x online_tasks x online_seeds (``method_runs``). Each ReWiND / Sparse run is one online SAC
run in <out>/online/<method>/<task>/seed<k>/, each Pre-train run one zero-shot evaluation of the
sparse-label offline policy there (env step 0, batched by rewind_jax.rl.population.pretrain_baseline).

How the SAC runs train (``PipelineConfig.population_size``):
  * > 1 (default 16) or 0: the unfinished runs train as populations (rewind_jax.rl.population.train_population,
    every step of all of a population's runs one compiled call), at most ``population_size`` runs each (0: all
    in one), grouped in method_runs order (runs of one population share the instruction store). A
    population's own folder is <out>/populations/<R>runs-<hash of its run names>/ (config.json,
    checkpoints/last to resume, metrics.jsonl of population-wide throughput); its runs' folders are the
    online/<method>/<task>/seed<k>/ above (config.json with "method", metrics.jsonl with "method" on every
    line, checkpoints/best), so eval.py curves and the skip-finished check read them as single runs.
  * 1: one run at a time with rewind_jax.rl.online.train_online (the single-run learner; it also has the
    options the population refuses: action chunks, offline data online).
A run of a population equals the same run made alone (tests/rl/population/test_population.py): the slices a call takes
(``--online-tasks``, ``--online-seeds``, ``--methods``) and ``population_size`` change how runs are batched,
not their numbers.

Re-running a command continues: an unfinished population (its last checkpoint short of env_steps) that
holds runs of the slice resumes from that checkpoint (its runs, in its order; all of them must be in the
slice, else the call stops and says which); other runs whose metrics.jsonl reached env_steps are skipped;
an interrupted train_online run continues with train_online (plan_populations has the details).

Populations and single runs evaluate alike: every run on the same ``eval_episodes`` eval variations
(eval_seeds[0] + j), so a run's numbers do not depend on the learner or on which runs share its population.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys

from rewind_jax.checkpoint import config_to_json
from rewind_jax.eval.curves import METHODS
from rewind_jax.rl.labels import LabelConfig
from rewind_jax.rl.offline import OfflineConfig, train_offline
from rewind_jax.rl.online import OnlineConfig, train_online
from rewind_jax.rl.population import RunSpec, pretrain_baseline, train_population
from rewind_jax.rl.population.spec import check_online_config

POPULATIONS = "populations"
"""<out>/populations/: the population folders of the online stage."""


@dataclasses.dataclass(frozen=True)
class MethodRun:
    """One run of the online stage."""

    method: str
    """'rewind', 'sparse' or 'pretrain'."""
    task: str
    seed: int
    run_dir: str
    """<out>/online/<method>/<task>/seed<k>."""
    offline_dir: str
    """The offline run whose policy starts it (pretrain: the policy evaluated)."""
    reward_source: str | None
    """OnlineConfig.reward_source of its SAC run; None = zero-shot (no online steps)."""

    @property
    def name(self) -> str:
        """<method>/<task>/seed<k> (RunSpec.name of its population run; the key of the stage's summary)."""
        return f"{self.method}/{self.task}/seed{self.seed}"


@dataclasses.dataclass(frozen=True)
class Population:
    """A group of SAC runs trained by one train_population call."""

    dir: str
    """<out>/populations/<name>: config.json, checkpoints/last, population-wide metrics.jsonl."""
    runs: tuple[MethodRun, ...]
    """Its runs, in the population's order (a resumed population: the order it was made with)."""
    online: OnlineConfig
    """The OnlineConfig its runs share (task / seed / reward_source replaced per run)."""
    resume: bool
    """Whether the folder exists (it then continues from its last checkpoint, if it has one)."""


def check_methods(methods) -> None:
    bad = [m for m in methods if m not in METHODS]
    if not methods or bad or len(set(methods)) != len(methods):
        raise ValueError(f"methods: found {list(methods)}, expected one or more distinct of {METHODS}")


def check_population_size(size) -> int:
    """PipelineConfig.population_size as an int: 0 (all runs in one population), 1 (train_online, one run
    at a time) or the most runs per population."""
    if isinstance(size, bool) or not isinstance(size, int) or size < 0:
        raise ValueError(f"population_size: found {size!r}, expected an int >= 0 (0: all SAC runs in one "
                         "population; 1: one run at a time with train_online; k: populations of at most k runs)")
    return size


def offline_dirs(cfg, out: str) -> dict[str, str]:
    """{label source: offline run folder} of the offline runs ``cfg.methods`` need: 'rewind' -> out/offline
    (method rewind), 'sparse' -> out/offline-sparse (methods sparse and pretrain)."""
    check_methods(cfg.methods)
    need = {"rewind"} if "rewind" in cfg.methods else set()
    need |= {"sparse"} if {"sparse", "pretrain"} & set(cfg.methods) else set()
    return {src: os.path.join(out, "offline" if src == "rewind" else f"offline-{src}") for src in ("rewind", "sparse")
            if src in need}


def method_runs(cfg, out: str) -> list[MethodRun]:
    """The slice of runs ``cfg`` (a PipelineConfig) asks for: methods x online_tasks x online_seeds, in that
    order; pretrain once per task with the offline seed ``cfg.seed`` (one deterministic policy: another seed
    would repeat it)."""
    offline = offline_dirs(cfg, out)
    runs = []
    for m in cfg.methods:
        seeds = (cfg.seed,) if m == "pretrain" else cfg.online_seeds
        src = "rewind" if m == "rewind" else "sparse"
        for t in cfg.online_tasks:
            for k in seeds:
                runs.append(MethodRun(m, t, int(k), os.path.join(out, "online", m, t, f"seed{k}"), offline[src],
                                      None if m == "pretrain" else src))
    return runs


def online_run_dirs(cfg, out: str) -> dict[tuple[str, str, int], str]:
    """(method, task, seed) -> the run folder of each run of the online stage."""
    return {(r.method, r.task, r.seed): r.run_dir for r in method_runs(cfg, out)}


def sparse_offline_config(offline: OfflineConfig) -> OfflineConfig:
    """``offline`` labelling with the success bonus alone (LabelConfig.reward_source='sparse', issue 31 part 1)."""
    if "reward_source" not in {f.name for f in dataclasses.fields(LabelConfig)}:
        raise ValueError("methods 'sparse' / 'pretrain' need LabelConfig.reward_source (offline labelling with the "
                         "success bonus alone, issue 31 part 1), which this checkout does not have yet")
    return dataclasses.replace(offline, label=dataclasses.replace(offline.label, reward_source="sparse"))


def train_offline_methods(cfg, out: str, r_dir: str, train_demos, progress: bool = True) -> dict:
    """Train the offline runs of offline_dirs (skipping finished ones); {label source: summary} of those trained."""
    summary = {}
    for src, o_dir in offline_dirs(cfg, out).items():
        off = cfg.offline if src == "rewind" else sparse_offline_config(cfg.offline)
        if not _finished(o_dir, off.steps):
            print(f"[pipeline] offline ({src} labels)", file=sys.stderr, flush=True)
            summary[src] = train_offline(r_dir, train_demos, cfg.iql, off, o_dir,
                                         resume=os.path.isdir(os.path.join(o_dir, "checkpoints")),
                                         run_config={"iql": config_to_json(cfg.iql)}, progress=progress)
    return summary


def instruction_store(cfg, out: str, task: str) -> str | None:
    """The instruction store of a task's online run: cfg.online.instruction_store, else the eval store (it
    holds the unseen tasks' instruction embeddings: no text encoder needed) for an eval task, else None."""
    return cfg.online.instruction_store or (
        os.path.join(out, "data", "eval_demos.emb.h5") if task in cfg.eval_tasks else None)


def run_online_config(cfg, out: str, run: MethodRun) -> OnlineConfig:
    """The OnlineConfig of one SAC run (as its run folder's config.json records it, either learner)."""
    return dataclasses.replace(cfg.online, task=run.task, seed=run.seed, reward_source=run.reward_source,
                               instruction_store=instruction_store(cfg, out, run.task))


def run_online_methods(cfg, out: str, r_dir: str, env_cfg, progress: bool = True) -> dict:
    """Run every unfinished run of method_runs: the SAC runs as populations (plan_populations), or one by
    one with train_online when ``cfg.population_size`` is 1; the zero-shot (pretrain) evaluations batched
    by pretrain_baseline. Returns {"<method>/<task>/seed<k>": summary} of the runs made now."""
    size = check_population_size(cfg.population_size)
    summary, zero_shot, sac_runs = {}, {}, []
    for run in method_runs(cfg, out):
        if run.reward_source is not None:
            sac_runs.append(run)
        elif not _has_eval(run.run_dir):
            zero_shot.setdefault((run.offline_dir, run.seed, instruction_store(cfg, out, run.task)), []).append(run)
    if size == 1:
        for run in sac_runs:
            if _finished(run.run_dir, cfg.online.env_steps, key="env_step"):
                continue
            held = _population_of(run.run_dir)
            if held is not None:
                raise ValueError(f"{run.run_dir}: an unfinished run of the population learner (population folder "
                                 f"{held}); finish it with population_size != 1 (--population-size 16), or delete "
                                 "the run folder to start it over with train_online")
            summary[run.name] = _train_single(cfg, out, r_dir, run, env_cfg, progress)
    else:
        pops, singles = plan_populations(cfg, out, sac_runs)
        for run in singles:  # started by train_online before: it continues there
            summary[run.name] = _train_single(cfg, out, r_dir, run, env_cfg, progress)
        for pop in pops:
            summary.update(_train_population(cfg, r_dir, pop, env_cfg, progress))
    for (o_dir, seed, instr_store), runs in zero_shot.items():
        print(f"[pipeline] zero-shot {[r.task for r in runs]} seed {seed}", file=sys.stderr, flush=True)
        recs = pretrain_baseline(
            o_dir, [r.task for r in runs], [seed], episodes=cfg.online.eval_episodes, env_config=env_cfg,
            frame_encoder=cfg.online.frame_encoder, frame_encoder_path=cfg.online.frame_encoder_path,
            frame_encoder_dtype=cfg.online.frame_encoder_dtype, instruction_store=instr_store,
            reward_ckpt=r_dir, num_workers=cfg.online.num_workers, out_dir=os.path.join(out, "online"),
            method="pretrain")
        for rec in recs:
            summary[f"pretrain/{rec['task']}/seed{rec['seed']}"] = rec
    return summary


def plan_populations(cfg, out: str, sac_runs: list[MethodRun]) -> tuple[list[Population], list[MethodRun]]:
    """(the populations to train, the runs that continue with train_online) for the SAC runs of a slice.

    An unfinished population (a folder in <out>/populations/ whose last checkpoint is short of its
    env_steps) holding any of ``sac_runs`` resumes with its runs in its order; all of them must be in the
    slice, else this raises, naming them. (A kill during a population's last evaluation leaves some of its
    runs' logs at env_steps: the resume recomputes that last stretch, deterministically.) The slice's other
    runs are skipped when their metrics.jsonl reached env_steps; of the rest, an interrupted train_online
    run (checkpoints/, config.json without "population") continues alone, one whose population folder is
    gone raises, and the others form new populations of at most cfg.population_size runs (0: all), one
    instruction store each, in method_runs order."""
    size = check_population_size(cfg.population_size)
    by_name = {r.name: r for r in sac_runs}
    if len(by_name) != len(sac_runs):
        raise ValueError(f"online runs: {[r.name for r in sac_runs]} name a run twice")
    pops, held = [], {}
    root = os.path.join(out, POPULATIONS)
    for d in sorted(os.listdir(root)) if os.path.isdir(root) else []:
        p_dir = os.path.join(root, d)
        names = _unfinished_population(p_dir)
        if not names or not set(names) & set(by_name):
            continue
        outside = [n for n in names if n not in by_name]
        if outside:
            raise ValueError(f"{p_dir}: an unfinished population of runs {names}, of which {outside} are not in "
                             "this call's slice: run a slice holding all of them (--methods / --online-tasks / "
                             "--online-seeds) to continue it, or delete the folder and its runs' "
                             "online/<method>/<task>/seed<k> folders to start them over")
        twice = [n for n in names if n in held]
        if twice:
            raise ValueError(f"{p_dir} and {held[twice[0]]} both hold unfinished runs {twice}: delete one of them")
        runs = tuple(by_name[n] for n in names)
        held.update({n: p_dir for n in names})
        pops.append(Population(p_dir, runs, _shared_online(cfg, out, runs), resume=True))
    order = {n: i for i, n in enumerate(by_name)}
    pops.sort(key=lambda p: min(order[r.name] for r in p.runs))  # resumed ones in method_runs order too
    singles, new = [], []
    for run in sac_runs:
        if run.name in held or _finished(run.run_dir, cfg.online.env_steps, key="env_step"):
            continue
        owner = _population_of(run.run_dir)
        if owner is not None:
            raise ValueError(f"{run.run_dir}: an unfinished run of the population {owner}, which is not an "
                             f"unfinished population in {root}; delete the run folder to start it over")
        if os.path.isdir(os.path.join(run.run_dir, "checkpoints")):
            singles.append(run)
        else:
            new.append(run)
    groups: dict[str | None, list[MethodRun]] = {}
    for run in new:
        groups.setdefault(instruction_store(cfg, out, run.task), []).append(run)
    for runs in groups.values():
        step = size or len(runs)
        for i in range(0, len(runs), step):
            chunk = tuple(runs[i:i + step])
            p_dir = os.path.join(root, population_name([r.name for r in chunk]))
            if os.path.exists(os.path.join(p_dir, "config.json")):
                raise ValueError(f"{p_dir}: already there for runs that are not unfinished ({[r.name for r in chunk]})"
                                 "; delete it to train them again")
            pops.append(Population(p_dir, chunk, _shared_online(cfg, out, chunk), resume=False))
    return pops, singles


def population_name(names) -> str:
    """<R>runs-<10 hex digits of a hash of the run names, in order>: the same runs give the same folder."""
    names = list(names)
    digest = hashlib.sha1("\n".join(names).encode()).hexdigest()[:10]
    return f"{len(names)}runs-{digest}"


def _shared_online(cfg, out: str, runs) -> OnlineConfig:
    stores = {instruction_store(cfg, out, r.task) for r in runs}
    if len(stores) != 1:
        raise ValueError(f"a population's runs {[r.name for r in runs]} need different instruction stores {stores}")
    return dataclasses.replace(cfg.online, instruction_store=stores.pop(), instruction=None)


def _train_population(cfg, r_dir: str, pop: Population, env_cfg, progress: bool) -> dict:
    try:
        check_online_config(pop.online)
    except ValueError as e:
        raise ValueError(f"{e}; or train one run at a time with train_online (--population-size 1)") from e
    specs = [RunSpec(r.task, r.seed, r.reward_source, r.offline_dir, method=r.method,
                     instruction=cfg.online.instruction) for r in pop.runs]
    print(f"[pipeline] online population of {len(specs)} runs {[r.name for r in pop.runs]} in {pop.dir}"
          + (" (resuming)" if pop.resume else ""), file=sys.stderr, flush=True)
    s = train_population(specs, r_dir, None, cfg.sac, pop.online, pop.dir, resume=pop.resume, progress=progress,
                         env_config=env_cfg, run_dirs=[r.run_dir for r in pop.runs])
    info = {"dir": pop.dir, "num_runs": s["num_runs"], "seconds": s["seconds"], "env_steps_per_s": s["env_steps_per_s"]}
    return {r.name: {**s["runs"][r.name], "env_step": s["env_step"], "population": info} for r in pop.runs}


def _train_single(cfg, out: str, r_dir: str, run: MethodRun, env_cfg, progress: bool) -> dict:
    online = run_online_config(cfg, out, run)
    print(f"[pipeline] online {run.name}", file=sys.stderr, flush=True)
    return train_online(run.task, r_dir, run.offline_dir, cfg.sac, online, run.run_dir,
                        resume=os.path.isdir(os.path.join(run.run_dir, "checkpoints")),
                        run_config={"method": run.method, "sac": config_to_json(cfg.sac),
                                    "online": config_to_json(online)},
                        progress=progress, env_config=env_cfg)


def _read_json(path: str):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError):
        return None


def _unfinished_population(p_dir: str) -> list[str] | None:
    """The run names of a population folder whose last checkpoint (if any) is short of its env_steps;
    None for a finished population or a folder that is not one."""
    cfg = _read_json(os.path.join(p_dir, "config.json"))
    if not isinstance(cfg, dict) or not isinstance(cfg.get("population"), dict):
        return None
    runs, env_steps = cfg["population"].get("runs"), (cfg.get("online") or {}).get("env_steps")
    if not isinstance(runs, list) or not isinstance(env_steps, int):
        return None
    last = _last_checkpoint(p_dir)
    return None if last is not None and last >= env_steps else [r["name"] for r in runs]


def _last_checkpoint(folder: str) -> int | None:
    """The step of a run or population folder's last checkpoint (checkpoints/last/<step>), None if none."""
    last = os.path.join(folder, "checkpoints", "last")
    steps = [int(x) for x in os.listdir(last) if x.isdigit()] if os.path.isdir(last) else []
    return max(steps) if steps else None


def _population_of(run_dir: str) -> str | None:
    """The population folder a run folder was made by (its config.json's population.dir), else None."""
    cfg = _read_json(os.path.join(run_dir, "config.json"))
    pop = cfg.get("population") if isinstance(cfg, dict) else None
    return pop.get("dir") if isinstance(pop, dict) else None


def _has_eval(run_dir: str) -> bool:
    """A zero-shot evaluation is done when its metrics.jsonl holds an online eval line."""
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        return False
    with open(path) as f:
        return any("eval/success" in json.loads(l) for l in f if l.strip())


def _finished(run_dir: str, steps: int, key: str = "step") -> bool:
    """A stage is done when its metrics.jsonl reached ``steps`` and so did the checkpoint every phase saves
    after its last line and its final evaluation: the run's own, or for a run of the population learner its
    population's. (A run killed in its final evaluation has the line and not the checkpoint: it resumes.)"""
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        return False
    with open(path) as f:
        recs = [json.loads(l) for l in f if l.strip()]
    if not any(r.get(key, -1) >= steps for r in recs):
        return False
    population = _population_of(run_dir)
    if population is not None:
        return _unfinished_population(population) is None
    last = _last_checkpoint(run_dir)
    return last is not None and last >= steps
