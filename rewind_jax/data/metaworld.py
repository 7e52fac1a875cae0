"""Generate ReWiND's MetaWorld raw data: scripted demos and the policy-rollout ranking sets.

One command (resumable; re-running skips what exists)::

    python -m rewind_jax.data.metaworld --out data/metaworld [--tasks door-open reach] [--demos 5]
        [--no-rollouts] [--no-render] [--workers 4]

Files under ``--out`` (``rewind_jax.data.episodes.EpisodeStore`` format):

- ``train_demos.h5``: per train task, ``demos_per_task`` noise-free scripted-policy demos, outcome "demo".
- ``eval_demos.h5``: the same for the eval tasks (reward evaluation on unseen tasks).
- ``eval_rollouts.h5``: per eval task, ``rollouts_per_label`` (2) episodes of each outcome "failure",
  "near-success" and "success" (the policy-rollout ranking metric).

Keys are ``<task>/seed<seed>/<outcome>``. Episodes hold frames {"corner2": (T+1, 224, 224, 3) uint8}
(empty with ``--no-render``), actions (T, 4), proprio (T+1, 4), state (T+1, 39), success (T+1,), the
canonical instruction (instruction_id 0), and ``info`` with the criterion values below. The store
metadata records the render settings, the env config and these constants.

Demos. Seeds are tried in order from ``config.train_seeds[0]`` (at most ``max_seed_tries``); a seed
whose noise-free scripted run succeeds within ``demo_horizon`` (500, MetaWorld's own limit) is kept,
ending at its first success.

Rollouts (seeds from ``config.eval_seeds[0]``). With d_t = the env's ``info["obj_to_target"]`` after
step t, d_0 its value after the first step and d* its value one step before the first success of the
noise-free scripted run of the same seed (the closest that run gets without succeeding), the task
progress is ``p_t = (d_0 - d_t) / (d_0 - d*)`` (0 at the start, about 1 at the edge of success).

- ``success``: scripted policy + Gaussian action noise (std ``NOISE_STD``); must succeed within
  ``demo_horizon``; ends at the first success.
- ``near-success``: the same noisy scripted policy until p_t >= p_switch (0.75, 0.6, 0.45, 0.3 on
  retries; the second round of retries moves the hand at ``SLOW_SPEED``), then the hand holds still (``MetaWorldEnv.hold_action``: the mocap target is pulled back onto the hand,
  same gripper command) for ``HOLD_STEPS``; as a last resort (tasks whose object jumps into success,
  like coffee-button) the noisy scripted run cut one step before its first success; accepted
  when it never succeeded and ends with p_T >= ``NEAR_MIN_PROGRESS`` (0.5).
- ``failure``: a wandering policy (smoothed random actions, AR(1) with coefficient 0.9) for
  ``rollout_horizon`` (128) steps; accepted when it never succeeded and max_t p_t < ``FAIL_MAX_PROGRESS``
  (0.25).

Physics is deterministic, so each candidate is simulated state-only first and only accepted episodes are
replayed with rendering (the replay is checked against the state-only run).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
from importlib import resources
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from rewind_jax.data.episodes import Episode, EpisodeStore
from rewind_jax.envs.metaworld import ALL_TASKS, EVAL_TASKS, TRAIN_TASKS, MetaWorldConfig, MetaWorldEnv

GENERATOR_VERSION = 1
NOISE_STD = 0.1
"""Std of the Gaussian action noise of success / near-success rollouts (actions live in [-1, 1])."""
P_SWITCH = (0.75, 0.6, 0.45, 0.3)
"""Progress at which a near-success rollout stops moving, per retry (cycled)."""
SLOW_SPEED = 0.3
"""Scale of the hand motion in the later near-success retries (the first len(P_SWITCH) use full speed)."""
HOLD_STEPS = 15
"""Steps a near-success rollout holds still after stopping."""
NEAR_MIN_PROGRESS = 0.5
"""A near-success rollout must end with progress >= this (and never succeed)."""
FAIL_MAX_PROGRESS = 0.25
"""A failure rollout's progress must stay below this (and never succeed)."""
WANDER_RHO = 0.9
"""AR(1) coefficient of the failure rollouts' wandering actions."""
LABELS = ("failure", "near-success", "success")
STORE_FILES = {"train_demos": "train_demos.h5", "eval_demos": "eval_demos.h5", "eval_rollouts": "eval_rollouts.h5"}


def load_instructions(path: str | os.PathLike | None = None) -> dict:
    """The instruction sets: {"tasks": {task: {"canonical": str, "train": [4] | "heldout": [3]}}, ...}.

    Default: the shipped ``rewind_jax/data/instructions/metaworld.json``. Validated on load.
    """
    if path is None:
        text = resources.files("rewind_jax.data.instructions").joinpath("metaworld.json").read_text()
        where = "rewind_jax/data/instructions/metaworld.json"
    else:
        where = os.fspath(path)
        with open(where) as f:
            text = f.read()
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{where}: not valid JSON ({e})") from e
    validate_instructions(data, where)
    return data


def validate_instructions(data: dict, where: str = "instructions") -> None:
    """Raise ValueError naming the task/field if the instruction dict breaks the promised schema."""
    tasks = data.get("tasks") if isinstance(data, dict) else None
    if not isinstance(tasks, dict):
        raise ValueError(f"{where}: expected a top-level object with a 'tasks' object")
    for task in ALL_TASKS:
        if task not in tasks:
            raise ValueError(f"{where}: tasks.{task} missing")
    for task, entry in tasks.items():
        if not isinstance(entry.get("canonical"), str) or not entry["canonical"].strip():
            raise ValueError(f"{where}: tasks.{task}.canonical: expected a non-empty string")
        for field, n in (("train", 4), ("heldout", 3)):
            if field in entry:
                v = entry[field]
                if not (isinstance(v, list) and len(v) == n and all(isinstance(s, str) and s.strip() for s in v)):
                    raise ValueError(f"{where}: tasks.{task}.{field}: expected {n} non-empty strings, got {v!r}")
        if task in TRAIN_TASKS and "train" not in entry:
            raise ValueError(f"{where}: tasks.{task}.train: train tasks need 4 paraphrases")
        if task in EVAL_TASKS and "heldout" not in entry:
            raise ValueError(f"{where}: tasks.{task}.heldout: eval tasks need 3 held-out paraphrases")
        texts = [entry["canonical"], *entry.get("train", []), *entry.get("heldout", [])]
        if len(set(t.strip().lower() for t in texts)) != len(texts):
            raise ValueError(f"{where}: tasks.{task}: instructions repeat")


# -- one episode ----------------------------------------------------------------------------------

@dataclasses.dataclass
class _Run:
    """A state-only simulated episode: actions (T, 4), state (T+1, 39), success (T+1,), per-step info."""

    actions: np.ndarray
    state: np.ndarray
    success: np.ndarray
    obj_to_target: np.ndarray  # (T,) after each step


def _simulate(env: MetaWorldEnv, policy: Callable[[dict, int], np.ndarray], horizon: int,
              stop_on_success: bool = True, after_step: Callable[[int, dict], bool] | None = None) -> _Run:
    """Run ``policy`` state-only; ``after_step(t, info)`` sees each step's info and returns True to stop."""
    obs, _ = env.reset()
    acts, states, succ, d = [], [obs["state"]], [False], []
    for t in range(horizon):
        a = np.clip(np.asarray(policy(obs, t), np.float32), -1, 1)
        obs, _, term, trunc, info = env.step(a)
        acts.append(a)
        states.append(obs["state"])
        succ.append(info["success"])
        d.append(info["obj_to_target"])
        stop = after_step(t, info) if after_step is not None else False
        if (info["success"] and stop_on_success) or term or trunc or stop:
            break
    return _Run(np.stack(acts), np.stack(states), np.asarray(succ, bool), np.asarray(d, np.float64))


def _render_episode(task: str, seed: int, run: _Run, config: MetaWorldConfig) -> dict[str, np.ndarray]:
    """Replay run.actions with rendering -> {camera: (T+1, S, S, 3)}; checks the replay reproduces the states."""
    cfg = dataclasses.replace(config, render=True, horizon=len(run.actions) + 1, terminate_on_success=False)
    with MetaWorldEnv(task, seed, cfg) as env:
        obs, _ = env.reset()
        frames = [obs["image"]]
        for t, a in enumerate(run.actions):
            obs, *_ = env.step(a)
            frames.append(obs["image"])
            if not np.allclose(obs["state"], run.state[t + 1], atol=1e-5):
                raise RuntimeError(f"{task}/seed{seed}: rendered replay diverged from the simulated run at step {t + 1}")
    return {config.camera: np.stack(frames)}


def _episode(task: str, seed: int, run: _Run, outcome: str, instruction: str, info: dict,
             config: MetaWorldConfig, render: bool) -> Episode:
    frames = _render_episode(task, seed, run, config) if render else {}
    return Episode(frames=frames, actions=run.actions, proprio=run.state[:, :4].copy(), state=run.state,
                   success=run.success, task=task, instruction=instruction, instruction_id=0, seed=seed,
                   outcome=outcome, info=info)


def _progress(d: np.ndarray, d0: float, d_star: float) -> np.ndarray:
    return (d0 - d) / max(d0 - d_star, 1e-6)


# -- jobs (run in workers) ------------------------------------------------------------------------

def _demo_job(task: str, n: int, config: MetaWorldConfig, demo_horizon: int, max_seed_tries: int,
              instruction: str, render: bool, skip: set[str]) -> list[tuple[str, Episode]]:
    state_cfg = dataclasses.replace(config, render=False, horizon=demo_horizon)
    out, tried = [], []
    n_done = len([k for k in skip if k.startswith(f"{task}/") and k.endswith("/demo")])
    lo, hi = config.train_seeds
    for seed in range(lo, min(hi, lo + max_seed_tries)):
        if n_done >= n:
            break
        key = f"{task}/seed{seed}/demo"
        with MetaWorldEnv(task, seed, state_cfg) as env:
            run = _simulate(env, lambda obs, t: env.scripted_action(obs), demo_horizon)
        tried.append(seed)
        if not run.success[-1] or key in skip:
            continue  # a failed seed, or one already stored (counted in n_done)
        info = {"policy": "scripted", "noise_std": 0.0, "first_success_step": len(run.actions),
                "criterion": "noise-free scripted policy, ends at first success"}
        out.append((key, _episode(task, seed, run, "demo", instruction, info, config, render)))
        n_done += 1
    if n_done < n:
        raise RuntimeError(f"{task}: only {n_done} of {n} scripted demos succeeded within {demo_horizon} steps over "
                           f"seeds {tried}; raise max_seed_tries")
    return out


def _rollout_job(task: str, per_label: int, config: MetaWorldConfig, demo_horizon: int, rollout_horizon: int,
                 max_seed_tries: int, instruction: str, render: bool, skip: set[str]) -> list[tuple[str, Episode]]:
    state_cfg = dataclasses.replace(config, render=False, horizon=demo_horizon)
    found: dict[str, list] = {lab: [] for lab in LABELS}
    for lab in LABELS:
        found[lab] = [k for k in skip if k.startswith(f"{task}/") and k.endswith(f"/{lab}")]
    out = []
    lo, hi = config.eval_seeds
    for seed in range(lo, min(hi, lo + max_seed_tries)):
        if all(len(found[lab]) >= per_label for lab in LABELS):
            break
        env = MetaWorldEnv(task, seed, state_cfg)
        try:
            ref = _simulate(env, lambda obs, t: env.scripted_action(obs), demo_horizon)
            if not ref.success[-1]:
                continue
            if len(ref.actions) < 3:
                continue
            d0, d_star = float(ref.obj_to_target[0]), float(ref.obj_to_target[-2])
            if d0 - d_star < 1e-3:
                raise RuntimeError(f"{task}: obj_to_target does not measure progress (d0={d0}, d*={d_star})")
            base = {"d0": d0, "d_star": d_star, "reference_success_step": len(ref.actions)}
            for li, lab in enumerate(LABELS):
                key = f"{task}/seed{seed}/{lab}"
                if len(found[lab]) >= per_label or key in skip:
                    continue
                for attempt in range(2 * len(P_SWITCH) + 2):
                    rng = np.random.default_rng([seed, li, attempt])
                    run, info = _labelled_rollout(env, lab, rng, attempt, d0, d_star, demo_horizon, rollout_horizon)
                    if run is not None:
                        info.update(base, attempt=attempt)
                        out.append((key, _episode(task, seed, run, lab, instruction, info, config, render)))
                        found[lab].append(key)
                        break
        finally:
            env.close()
    missing = {lab: per_label - len(found[lab]) for lab in LABELS if len(found[lab]) < per_label}
    if missing:
        raise RuntimeError(f"{task}: could not produce rollouts {missing} over seeds {lo}..{lo + max_seed_tries - 1}")
    return out


def _labelled_rollout(env: MetaWorldEnv, label: str, rng: np.random.Generator, attempt: int, d0: float,
                      d_star: float, demo_horizon: int, rollout_horizon: int) -> tuple[_Run | None, dict]:
    """One candidate rollout of ``label``; (run, info) if it meets the label's criterion, else (None, info)."""
    if label == "success":
        run = _simulate(env, lambda o, t: env.scripted_action(o) + rng.normal(0, NOISE_STD, 4), demo_horizon)
        p = _progress(run.obj_to_target, d0, d_star)
        ok = bool(run.success[-1])
        info = {"policy": "scripted+noise", "noise_std": NOISE_STD, "criterion": "succeeds (ends at first success)"}
    elif label == "near-success" and attempt >= 2 * len(P_SWITCH):
        # Last resort for tasks whose object jumps into success (e.g. a stiff button): the noisy scripted
        # run cut just before its first success.
        full = _simulate(env, lambda o, t: env.scripted_action(o) + rng.normal(0, NOISE_STD, 4), demo_horizon)
        k = len(full.actions) - 1 if full.success[-1] else len(full.actions)
        run = _Run(full.actions[:k], full.state[:k + 1], full.success[:k + 1], full.obj_to_target[:k])
        p = _progress(run.obj_to_target, d0, d_star) if k else np.zeros(1)
        ok = k > 0 and (not run.success.any()) and p[-1] >= NEAR_MIN_PROGRESS
        info = {"policy": "scripted+noise, cut one step before success", "noise_std": NOISE_STD,
                "criterion": f"never succeeds and final progress >= {NEAR_MIN_PROGRESS}"}
        if not ok:
            return None, info
    elif label == "near-success":
        p_switch = P_SWITCH[attempt % len(P_SWITCH)]
        speed = 1.0 if attempt < len(P_SWITCH) else SLOW_SPEED  # finer stopping for tasks that jump to success
        state = {"stop": None, "grip": 0.0}

        def policy(o, t):
            if state["stop"] is None and t > 0:
                if _progress(np.asarray(env_last_d[0]), d0, d_star) >= p_switch:
                    state["stop"] = t
            if state["stop"] is not None:
                return env.hold_action(state["grip"])
            a = env.scripted_action(o) + rng.normal(0, NOISE_STD, 4)
            a[:3] *= speed
            state["grip"] = float(np.clip(a[3], -1, 1))
            return a

        env_last_d = [d0]
        run = _simulate_tracking(env, policy, demo_horizon, env_last_d, state, HOLD_STEPS)
        p = _progress(run.obj_to_target, d0, d_star)
        ok = (not run.success.any()) and state["stop"] is not None and p[-1] >= NEAR_MIN_PROGRESS
        info = {"policy": "scripted+noise then hold", "noise_std": NOISE_STD, "p_switch": p_switch, "speed": speed,
                "stop_step": state["stop"], "hold_steps": HOLD_STEPS,
                "criterion": f"never succeeds and final progress >= {NEAR_MIN_PROGRESS}"}
    elif label == "failure":
        prev = np.zeros(4)

        def policy(o, t):
            nonlocal prev
            prev = WANDER_RHO * prev + np.sqrt(1 - WANDER_RHO ** 2) * rng.normal(0, 1, 4)
            return prev

        run = _simulate(env, policy, rollout_horizon, stop_on_success=False)
        p = _progress(run.obj_to_target, d0, d_star)
        ok = (not run.success.any()) and p.max() < FAIL_MAX_PROGRESS
        info = {"policy": "wander (AR(1) random actions)", "rho": WANDER_RHO,
                "criterion": f"never succeeds and max progress < {FAIL_MAX_PROGRESS}"}
    else:
        raise ValueError(f"unknown rollout label {label!r}; expected one of {LABELS}")
    info.update(success_any=bool(run.success.any()), progress_final=float(p[-1]), progress_max=float(p.max()),
                d_final=float(run.obj_to_target[-1]), length=len(run.actions))
    return (run if ok else None), info


def _simulate_tracking(env: MetaWorldEnv, policy, horizon: int, last_d: list, state: dict, hold: int) -> _Run:
    """_simulate that feeds obj_to_target back to the policy and stops ``hold`` steps after it stops moving."""
    def after_step(t: int, info: dict) -> bool:
        last_d[0] = info["obj_to_target"]
        return state["stop"] is not None and t + 1 - state["stop"] >= hold
    return _simulate(env, policy, horizon, after_step=after_step)


def _run_job(job: dict) -> tuple[str, str, list[tuple[str, Episode]]]:
    kind = job.pop("kind")
    store = job.pop("store")
    fn = _demo_job if kind == "demos" else _rollout_job
    return store, job["task"], fn(**job)


# -- driver ---------------------------------------------------------------------------------------

def generate(out_dir: str | os.PathLike, tasks: Sequence[str] | None = None, demos_per_task: int = 5,
             rollouts: bool = True, render: bool = True, workers: int = 1,
             config: MetaWorldConfig = MetaWorldConfig(), rollouts_per_label: int = 2, demo_horizon: int = 500,
             rollout_horizon: int = 128, max_seed_tries: int = 15, progress: bool = True,
             instructions: dict | None = None) -> dict[str, Any]:
    """Write the MetaWorld demo and rollout stores under ``out_dir``; skips episodes that exist.

    tasks: paper task names (default: all 20 train + 17 eval); eval tasks also get rollouts.
    Returns {"paths": {name: path}, "written": {name: n_new}, "counts": {name: {task: {outcome: n}}}}.
    """
    tasks = list(ALL_TASKS if tasks is None else tasks)
    unknown = [t for t in tasks if t not in ALL_TASKS]
    if unknown:
        raise ValueError(f"generate: unknown tasks {unknown}; expected names from TRAIN_TASKS or EVAL_TASKS")
    if demos_per_task < 0 or rollouts_per_label < 0:
        raise ValueError(f"generate: demos_per_task={demos_per_task} and rollouts_per_label={rollouts_per_label} "
                         "must be >= 0")
    config.validate()
    instr = load_instructions() if instructions is None else instructions
    os.makedirs(out_dir, exist_ok=True)
    paths = {name: os.path.join(os.fspath(out_dir), f) for name, f in STORE_FILES.items()}
    meta = {"generator": "rewind_jax.data.metaworld", "generator_version": GENERATOR_VERSION,
            "env_config": dataclasses.asdict(config), "render": render,
            "render_settings": _render_settings(config, render),
            "demo_horizon": demo_horizon, "rollout_horizon": rollout_horizon,
            "rollout_criteria": {"noise_std": NOISE_STD, "p_switch": list(P_SWITCH), "hold_steps": HOLD_STEPS,
                                 "slow_speed": SLOW_SPEED, "near_min_progress": NEAR_MIN_PROGRESS, "fail_max_progress": FAIL_MAX_PROGRESS,
                                 "wander_rho": WANDER_RHO,
                                 "progress": "(d0 - d_t) / (d0 - d*) with d = info['obj_to_target']"}}
    existing: dict[str, set[str]] = {}
    for name, path in paths.items():
        if os.path.exists(path):
            with EpisodeStore(path) as st:
                existing[name] = set(st.keys())
                old = st.metadata
            if old.get("render") is not None and old.get("render") != render:
                raise ValueError(f"{path}: existing store has render={old.get('render')}, asked render={render}; "
                                 "use another --out directory")
        else:
            existing[name] = set()

    jobs = []
    for task in tasks:
        store = "train_demos" if task in TRAIN_TASKS else "eval_demos"
        have = {k for k in existing[store] if k.startswith(f"{task}/") and k.endswith("/demo")}
        canonical = instr["tasks"][task]["canonical"]
        if demos_per_task and len(have) < demos_per_task:
            jobs.append(dict(kind="demos", store=store, task=task, n=demos_per_task, config=config,
                             demo_horizon=demo_horizon, max_seed_tries=max_seed_tries, instruction=canonical,
                             render=render, skip=have))
        if rollouts and task in EVAL_TASKS and rollouts_per_label:
            have_r = {k for k in existing["eval_rollouts"] if k.startswith(f"{task}/")}
            counts = [sum(k.endswith(f"/{lab}") for k in have_r) for lab in LABELS]
            if min(counts) < rollouts_per_label:
                jobs.append(dict(kind="rollouts", store="eval_rollouts", task=task, per_label=rollouts_per_label,
                                 config=config, demo_horizon=demo_horizon, rollout_horizon=rollout_horizon,
                                 max_seed_tries=max_seed_tries, instruction=canonical, render=render, skip=have_r))

    written = {name: 0 for name in paths}
    stores: dict[str, EpisodeStore] = {}
    bar = _progress_bar(len(jobs), progress)
    try:
        for store, task, episodes in _map_jobs(jobs, workers):
            if store not in stores:
                stores[store] = EpisodeStore(paths[store], "a", metadata=meta)
            for key, ep in episodes:
                if key not in stores[store]:
                    stores[store].append(key, ep)
                    written[store] += 1
            bar.set_postfix_str(f"{task}: +{len(episodes)}")
            bar.update(1)
    finally:
        bar.close()
        for st in stores.values():
            st.close()
    counts = {}
    for name, path in paths.items():
        if os.path.exists(path):
            with EpisodeStore(path) as st:
                c: dict[str, dict[str, int]] = {}
                for k in st.keys():
                    task, _, outcome = k.split("/")
                    c.setdefault(task, {}).setdefault(outcome, 0)
                    c[task][outcome] += 1
                counts[name] = c
    return {"paths": {k: v for k, v in paths.items() if os.path.exists(v)}, "written": written, "counts": counts}


def _render_settings(config: MetaWorldConfig, render: bool) -> dict:
    if not render:
        return {"render": False}
    with MetaWorldEnv("reach", config.train_seeds[0], dataclasses.replace(config, render=True)) as env:
        return env.render_settings()


def _map_jobs(jobs: list[dict], workers: int) -> Iterable:
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            yield _run_job(dict(job))
        return
    ctx = mp.get_context("spawn")  # fresh processes: no inherited GL contexts or JAX threads
    with ctx.Pool(min(workers, len(jobs))) as pool:
        yield from pool.imap_unordered(_run_job, [dict(j) for j in jobs])


def _progress_bar(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc="metaworld jobs", unit="job", disable=not enabled)


def main(argv: Sequence[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m rewind_jax.data.metaworld", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="output directory (created; existing episodes are kept)")
    ap.add_argument("--tasks", nargs="*", default=None, help="paper task names (default: 20 train + 17 eval)")
    ap.add_argument("--demos", type=int, default=5, help="scripted demos per task")
    ap.add_argument("--rollouts-per-label", type=int, default=2, help="failure/near-success/success rollouts each")
    ap.add_argument("--no-rollouts", action="store_true", help="skip the eval-task rollout sets")
    ap.add_argument("--no-render", action="store_true", help="state only (no frames; for the `state` encoder)")
    ap.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    ap.add_argument("--render-mode", choices=("crop", "direct"), default=MetaWorldConfig.render_mode,
                    help="crop = 640x480 render + centre crop; direct = narrowed-FOV 224 render (same rays)")
    ap.add_argument("--slow-render", action="store_true", help="keep MSAA, shadows and reflections")
    ap.add_argument("--release-orientation", action="store_true", help="keep the 180-degree rotated view")
    ap.add_argument("--max-seed-tries", type=int, default=15)
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    a = ap.parse_args(argv)
    cfg = MetaWorldConfig(render=not a.no_render, render_mode=a.render_mode, fast_render=not a.slow_render,
                          upright=not a.release_orientation)
    res = generate(a.out, tasks=a.tasks, demos_per_task=a.demos, rollouts=not a.no_rollouts,
                   render=not a.no_render, workers=a.workers, config=cfg, rollouts_per_label=a.rollouts_per_label,
                   max_seed_tries=a.max_seed_tries, progress=not a.quiet)
    print(json.dumps({"paths": res["paths"], "written": res["written"]}, indent=1))
    return res


if __name__ == "__main__":
    main()
