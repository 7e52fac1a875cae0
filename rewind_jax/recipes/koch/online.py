"""The Koch recipe's online phase (REFERENCE §8): KL-regularised chunked SAC (rl/chunked.py) with the
learner in its own thread (rl/learner.py) while the newest published parameters act on the robot with
temporal ensembling; episodes of ``koch_online.max_episode_steps``, rewards from the reward model on every
prefix (mean over views) plus ``koch_offline.label.success_bonus`` on success, checked against the bonus
the offline run's transitions were labelled with; batches of 50/25/25 offline / failure / success."""

from __future__ import annotations

import dataclasses
import functools
import os
import sys
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np

from rewind_jax.checkpoint import RunCheckpoints, refuse_existing_run
from rewind_jax.logging import MetricsLogger
from rewind_jax.reward.handle import RewardModel
from rewind_jax.reward.labeling import action_rewards
from rewind_jax.rl import chunked, chunked_iql, chunking, replay
from rewind_jax.rl import networks as nets
from rewind_jax.rl.learner import Learner, act_while_learning
from rewind_jax.recipes.koch.config import run_config as koch_run_config, unread_on_resume
from rewind_jax.recipes.koch.data import encoded_stores, frame_encoder, from_unit, to_unit
from rewind_jax.recipes.koch.env import make_env
from rewind_jax.recipes.koch.labels import check_bonus, load_transitions, transitions_path
from rewind_jax.recipes.koch.offline import load_offline, run_ref


def rollout_rewards(prefix: np.ndarray, n: int, success: bool, bonus: float) -> np.ndarray:
    """(n,) float32 rewards of a rollout of n actions from the prefix rewards (views, >= n + 1) of each view:
    the mean over views of the progress after each action, + ``bonus`` on the last action on success
    (reward/labeling.action_rewards, the rule of the offline labels)."""
    progress = np.asarray(prefix)[:, :n + 1].mean(0)
    return np.asarray(action_rewards(progress, n, bool(success), bonus), np.float32)


@functools.lru_cache(maxsize=8)
def _round_fn(n: int, fractions: tuple, utd: int, batch: int):
    """One learner round: n KL-regularised SAC updates (utd critic steps + 1 actor step each), every
    batch drawn by ``replay.sample_by_outcome``, as one compiled scan (cached: a resume reuses it)."""

    @jax.jit
    def run(sac, buf, offline, key):
        def body(s, k):
            kb, ku = jax.random.split(k)
            rows = replay.sample_by_outcome(buf, offline, kb, utd * batch, fractions)
            rows = jax.tree_util.tree_map(lambda x: x.reshape((utd, batch) + x.shape[1:]), rows)
            return chunked._update(s, ku, rows)
        return jax.lax.scan(body, sac, jax.random.split(key, n))
    return run


def run_online(cfg) -> dict:
    """KL-regularised chunked SAC on the (simulated) robot, the learner training in its own thread."""

    robot, oc, out = cfg.robot, cfg.koch_online, cfg.out
    refuse_existing_run(out, cfg.resume)
    reward_ckpt = cfg.reward_ckpt or run_ref(out, "reward_ckpt")
    offline_ckpt = cfg.offline_ckpt or run_ref(out, "offline_ckpt")
    t_path = transitions_path(offline_ckpt)
    off_data, labels_info = load_transitions(t_path)
    bonus = cfg.koch_offline.label.success_bonus  # the recipe's one bonus, as the offline labels used it
    check_bonus(labels_info, bonus, t_path)
    iql_state, off_cfg = load_offline(offline_ckpt)
    ccfg = dataclasses.replace(iql_state.config, utd=cfg.chunked.utd, batch_size=cfg.chunked.batch_size,
                               actor_lr=cfg.chunked.actor_lr, critic_lr=cfg.chunked.critic_lr,
                               kl_alpha=oc.kl_alpha if oc.kl_alpha is not None else chunked.kl_alpha_for(robot.grasping))
    if oc.gradient_steps_per_rollout % ccfg.utd:
        raise ValueError(f"koch_online.gradient_steps_per_rollout: found {oc.gradient_steps_per_rollout}, expected a "
                         f"multiple of chunked.utd ({ccfg.utd})")
    m = oc.ensemble_m if oc.ensemble_m is not None else chunking.ensemble_rate(robot.grasping)
    rm = RewardModel.load(reward_ckpt, oc.reward_checkpoint)
    offline = {"obs": off_data["obs"], "actions": chunked_iql.materialize_chunks(off_data),
               "rewards": off_data["rewards"], "next_obs": off_data["next_obs"], "dones": off_data["dones"]}
    offline = {k: jnp.asarray(v, jnp.float32) for k, v in offline.items()}
    stores = encoded_stores(robot, "episodes")
    s0 = next(iter(stores.values()))
    text = np.asarray(s0.instructions[int(s0.instr_start[0])], np.float32)  # the task's canonical instruction
    fe = frame_encoder(robot)
    views = robot.views
    horizon = oc.max_episode_steps
    cap = oc.replay_capacity or oc.env_steps
    run_config = koch_run_config(cfg)
    run_config.update(reward_ckpt=os.path.abspath(reward_ckpt), offline_ckpt=os.path.abspath(offline_ckpt))
    ckpt = RunCheckpoints(out, run_config,
                          ignore_on_resume=("resume", "koch_online.env_steps") + unread_on_resume(cfg))
    k0, k_run = jax.random.split(jax.random.PRNGKey(oc.seed))
    sac = chunked.create(k0, ccfg, actor_params=iql_state.actor.params, critic_params=iql_state.critic.params,
                         target_critic_params=iql_state.target_critic_params)
    state = {"sac": sac, "replay": replay.create(cap, ccfg.obs_dim, ccfg.flat_act_dim), "rng": k_run,
             "env_steps": np.zeros((), np.int64), "rollouts": np.zeros((), np.int64), "rounds": np.zeros((), np.int64)}
    if cfg.resume and ckpt.latest_step() is not None:
        if not oc.save_replay:
            state.pop("replay")
        restored = ckpt.restore(state)
        state = {**state, **restored}
        if "replay" not in state:
            state["replay"] = replay.create(cap, ccfg.obs_dim, ccfg.flat_act_dim)
    # commit every array to one device: the learner's outputs are committed, and a mix would compile twice
    dev0 = jax.devices()[0]
    state.update(sac=jax.device_put(state["sac"], dev0), replay=jax.device_put(state["replay"], dev0),
                 rng=jax.device_put(state["rng"], dev0))
    offline = jax.device_put(offline, dev0)
    start_steps, start_rollouts = int(state["env_steps"]), int(state["rollouts"])
    logger = MetricsLogger(out, resume_step=start_steps if cfg.resume else None, backend=cfg.log_backend,
                           config=run_config)
    log_lock = threading.Lock()

    def emit(step, metrics, **extra):
        with log_lock:
            logger.log(step, metrics, **extra)

    round_fn = _round_fn(oc.gradient_steps_per_rollout // ccfg.utd, tuple(oc.batch_fractions), ccfg.utd,
                         ccfg.batch_size)
    reward_fn = rm.device_prefix_rewards  # (views, horizon + 1) prefixes of one rollout in one compiled call
    env, close_env = make_env(cfg, horizon)
    act_fn = lambda p, ens, o: chunked.ensembled_actions(ccfg, p, ens, o, m)  # noqa: E731 (jitted)
    steps_done = [start_steps]  # rollout-thread counter, for the step of its timing log lines
    t_start = time.perf_counter()

    def encode(obs) -> list[np.ndarray]:
        if robot.encoder == "state":
            return [np.asarray(fe(obs["state"][None]), np.float32)[0]]
        return [np.asarray(fe(obs["frames"][v][None]), np.float32)[0] for v in views]

    def policy_obs(emb, proprio):
        return np.concatenate([text] + list(emb) + [to_unit(proprio)]).astype(np.float32)

    def rollout(actor_params, version, i):
        obs, _ = env.reset()
        ens = chunking.ensemble_init(1, ccfg.chunk_len, ccfg.act_dim)
        embs, proprios, chunks_, success = [encode(obs)], [obs["proprio"]], [], False
        for t in range(horizon):
            o = policy_obs(embs[-1], proprios[-1])[None]
            ens, action, chunk = act_fn(actor_params, ens, jnp.asarray(o))
            obs, _, term, trunc, info = env.step(from_unit(np.asarray(action)[0]))
            chunks_.append(np.asarray(chunk)[0].reshape(-1))
            embs.append(encode(obs))
            proprios.append(obs["proprio"])
            if term or trunc:
                success = bool(info["success"])
                break
        n = len(chunks_)
        # learned reward of every prefix, per view; the rollout's rewards by the one rule (rollout_rewards)
        frames = np.zeros((len(views), horizon + 1, rm.frame_dim), np.float32)
        for v in range(len(views)):
            frames[v, :n + 1] = np.stack([e[v] for e in embs])
        r = np.asarray(reward_fn(jnp.asarray(frames), jnp.full((len(views),), n + 1, jnp.int32),
                                 jnp.asarray(np.broadcast_to(text, (len(views), text.shape[0])))))
        rewards = rollout_rewards(r, n, success, bonus)
        dones = np.zeros(n, np.float32)
        if success:
            dones[-1] = 1.0
        all_obs = np.stack([policy_obs(e, p) for e, p in zip(embs, proprios)])
        pad = lambda x: np.concatenate([x, np.zeros((horizon - len(x),) + x.shape[1:], np.float32)])  # noqa: E731
        tr = {"obs": pad(all_obs[:-1]), "actions": pad(np.stack(chunks_)), "rewards": pad(rewards),
              "next_obs": pad(all_obs[1:]), "dones": pad(dones)}
        steps_done[0] += n
        return {"transitions": tr, "count": n, "success": success, "return": float(rewards.sum()),
                "progress_last": float(r[:, n].mean()), "version": version}

    def update_round(st, new):
        t0 = time.perf_counter()
        buf = st["replay"]
        for res in new:
            buf = replay.insert(buf, {k: jnp.asarray(v) for k, v in res["transitions"].items()}, res["count"],
                                float(res["success"]))
            st["env_steps"] = st["env_steps"] + res["count"]
            st["rollouts"] = st["rollouts"] + 1
            emit(int(st["env_steps"]), {"rollout/return": res["return"], "rollout/success": float(res["success"]),
                                        "rollout/length": res["count"], "rollout/progress_last": res["progress_last"],
                                        "rollout/params_version": res["version"]}, phase="koch_online")
        st["replay"] = buf
        metrics = {}
        warm = int(st["env_steps"]) < oc.warm_start_steps
        if not warm:
            rng, k = jax.random.split(st["rng"])
            sac, mets = round_fn(st["sac"], buf, offline, k)
            st["sac"], st["rng"] = sac, rng
            metrics = {f"train/{k_}": float(np.mean(v)) for k_, v in jax.device_get(mets).items()}
        st["rounds"] = st["rounds"] + 1
        jax.block_until_ready(st["sac"].actor.params)
        metrics["round/seconds"] = time.perf_counter() - t0
        metrics["round/warm_start"] = float(warm)
        emit(int(st["env_steps"]), metrics, phase="koch_online")
        if not warm:
            print(f"[koch online] env step {int(st['env_steps'])}: " + " ".join(
                f"{k_[6:]}={v:.4g}" for k_, v in metrics.items() if k_.startswith("train/")), file=sys.stderr)
        if int(st["rounds"]) % oc.ckpt_every_rounds == 0:
            # checkpoint steps count rounds (a round may get no new rollout, so env steps can repeat)
            ckpt.save_last(int(st["rounds"]), st if oc.save_replay else {k_: v for k_, v in st.items() if k_ != "replay"})
        return st, st["sac"].actor.params

    # compile the learner round, the policy step and the reward labelling before the robot moves, so the
    # first round's compile does not hold back the first publication (results discarded; nothing donated)
    t_c = time.perf_counter()
    # (on a buffer that went through insert and on a round's output too: those arrays may differ in
    # placement from fresh ones, and each difference is its own compile)
    empty = {k: jnp.zeros((horizon,) + v.shape[1:], jnp.float32) for k, v in offline.items()}
    buf_w = replay.insert(nets.copy_tree(state["replay"]), empty, 0)
    k_w = jax.random.split(state["rng"])  # committed like the learner's keys
    sac_w, _ = round_fn(state["sac"], buf_w, offline, k_w[0])
    jax.block_until_ready(round_fn(sac_w, buf_w, offline, k_w[1]))
    del buf_w, sac_w
    ens0 = chunking.ensemble_init(1, ccfg.chunk_len, ccfg.act_dim)
    jax.block_until_ready(act_fn(state["sac"].actor.params, ens0, jnp.zeros((1, ccfg.obs_dim), jnp.float32)))
    jax.block_until_ready(reward_fn(jnp.zeros((len(views), horizon + 1, rm.frame_dim), jnp.float32),
                                    jnp.ones((len(views),), jnp.int32), jnp.zeros((len(views), text.shape[0]))))
    print(f"[koch online] compiled learner round, policy step and reward labelling in "
          f"{time.perf_counter() - t_c:.1f} s", file=sys.stderr)

    def show(kind, d):
        if kind == "rollout":
            print(f"[koch online] rollout {d['index']}: {d['seconds']:.2f} s acting with params version "
                  f"{d['version']} (learner at version {d['learner_version_at_end']} when it ended)", file=sys.stderr)
            emit(steps_done[0], {}, kind=kind, **d)
        else:
            print(f"[koch online] learner round {d['round']}: {d['seconds']:.2f} s on {d['rollouts']} new "
                  f"rollout(s), published version {d['version']}", file=sys.stderr)

    # rollouts still to run: until env_steps; each is at most `horizon` steps (estimate by the horizon)
    remaining = max(0, oc.env_steps - start_steps)
    num_rollouts = -(-remaining // horizon)
    learner = Learner(update_round, state, state["sac"].actor.params, rounds_per_rollout=1, on_log=show)
    rollout_logs = []
    try:
        with learner:
            rollout_logs = act_while_learning(rollout, learner, num_rollouts,
                                              on_log=show)
            learner.stop(timeout=600.0, drain=True)
    finally:
        close_env()
        ckpt.close()
    final = learner.state
    succ = rollout_logs
    rounds = learner.rounds
    summary = {"env_steps": int(final["env_steps"]), "rollouts": int(final["rollouts"]) - start_rollouts,
               "rounds": len(rounds), "seconds": time.perf_counter() - t_start,
               "mean_round_s": float(np.mean([r.seconds for r in rounds])) if rounds else float("nan"),
               "mean_rollout_s": float(np.mean([r.seconds for r in succ])) if succ else float("nan"),
               "rollouts_acting_with_newer_params": int(sum(r.version > 0 for r in succ)),
               "learner_progressed_during_rollouts": int(sum(r.learner_version_at_end > r.version for r in succ))}
    logger.log(int(final["env_steps"]), {k: float(v) for k, v in summary.items()}, phase="koch_online_summary")
    logger.close()
    return summary
