"""The online loop: ``train_online`` = ``setup`` (everything a run is made of -> ``OnlineRun``) + ``iterate``.

``setup`` loads the offline run's policy (it initialises SAC), the reward model and the encoders, checks
them against each other, writes the run folder's config and opens its checkpoints, builds (or restores)
the on-device state and starts the envs. ``iterate`` runs the loop described in rl/online/__init__.py
from the run's current env step to the end (or ``stop_after``) and returns the summary.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from rewind_jax.checkpoint import RunCheckpoints, config_to_json, refuse_existing_run
from rewind_jax.encoders.resolve import frame_encoder_for, instruction_embedding
from rewind_jax.envs.metaworld import ACTION_DIM, PROPRIO_DIM, MetaWorldConfig, v3_name
from rewind_jax.envs.vector import VectorEnv
from rewind_jax.logging import MetricsLogger
from rewind_jax.reward.handle import RewardModel
from rewind_jax.rl import replay as rb
from rewind_jax.rl import sac
from rewind_jax.rl.chunking import chunk_rollout_init, execute_chunks, reset_chunks
from rewind_jax.rl.labels import check_success_bonus, check_transition_chunks, load_transitions, read_transitions_info
from rewind_jax.rl.offline import load_offline_checkpoint
from rewind_jax.rl.online.config import OnlineConfig
from rewind_jax.rl.online.episodes import (_finish_episodes_jit, _record_step, _start_episodes, empty_episodes,
                                           policy_obs)
from rewind_jax.rl.online.resume import _current_states, _fresh_counters, _replay_partial
from rewind_jax.rl.online.rollouts import _bucket, deterministic_episodes, encode_padded, encoder_input, reward_returns
from rewind_jax.rl.online.updates import _act, _train_n_jit, run_keys

RECENT = 20
"""Training outcomes kept for train/success_recent."""
TIMERS = ("env", "encode", "act", "label", "update", "eval", "checkpoint")
IGNORE_ON_RESUME = ("resume", "progress", "log_backend", "online.check_success_bonus")
"""Config fields a resumed run may change: how it is driven, and a start-up check (not its numbers)."""


@dataclasses.dataclass(eq=False)
class OnlineRun:
    """One online run after ``setup``: its configs, encoder and instruction, reward model, on-device state
    ({"sac", "replay", "episodes", "loop"[, "chunk"]}, at env step ``start``), envs, logger and checkpoints.
    ``iterate`` advances it; ``close`` releases the envs, the logger and the checkpoint managers."""

    task: str
    cfg: OnlineConfig
    sac_cfg: sac.SACConfig
    horizon: int
    fe: Any
    instruction: str
    text: np.ndarray
    reward: RewardModel | None  # None without a reward run
    keys: dict
    state: dict
    start: int
    offline: dict | None  # the offline transitions' device rows, when the minibatches mix them in
    venv: VectorEnv
    eval_venv: VectorEnv | None
    logger: MetricsLogger
    ckpt: RunCheckpoints
    timing: dict = dataclasses.field(default_factory=lambda: {k: 0.0 for k in TIMERS})
    best: float = -1.0

    @property
    def n(self) -> int:
        return self.cfg.num_envs

    @property
    def chunk(self) -> int:
        return int(self.cfg.action_chunk)

    @property
    def chunk_exec(self) -> dict:
        return dict(action_chunk=self.chunk, chunk_execution=self.cfg.chunk_execution,
                    chunk_ensemble_m=float(self.cfg.chunk_ensemble_m))

    @functools.cached_property
    def finish(self):
        """_finish_episodes with this run's labelling settings (reward model config, source, bonus, chunks)."""
        model_cfg = self.reward.config if self.reward is not None else None
        return functools.partial(_finish_episodes_jit, model_cfg=model_cfg, source=self.cfg.reward_source,
                                 bonus=float(self.cfg.success_bonus), chunk=self.chunk, gamma=float(self.sac_cfg.gamma),
                                 chunk_return=self.cfg.chunk_return, reward_frame=self.cfg.reward_frame)

    @functools.cached_property
    def train_n(self):
        """_train_n with this run's minibatch settings."""
        cfg = self.cfg
        return functools.partial(_train_n_jit, batch=cfg.batch_size or self.sac_cfg.batch_size,
                                 offline_ratio=float(cfg.offline_ratio), batch_mix=cfg.batch_mix,
                                 fractions=cfg.batch_mix_fractions)

    def evaluate(self, env_step: int) -> dict:
        """Deterministic episodes on the eval envs, logged; keeps the policy as 'best' when it is."""
        t0 = time.perf_counter()
        res = deterministic_episodes(self.eval_venv, self.fe, self.state["sac"].actor, self.text, self.horizon,
                                     **self.chunk_exec)
        rec = {"eval/success": float(res["success"].mean()), "eval/length": float(res["length"].mean()),
               "eval/env_return": float(res["env_return"].mean())}
        if self.reward is not None:
            rec["eval/reward_return"] = float(reward_returns(self.reward, res, self.text)[0].mean())
        self.logger.log(env_step, rec, phase="online", env_step=int(env_step), task=self.task, seed=int(self.cfg.seed))
        self.timing["eval"] += time.perf_counter() - t0
        if self.ckpt.maybe_save_best(env_step, {"actor": self.state["sac"].actor.params}, rec["eval/success"]):
            self.best = rec["eval/success"]
        return rec

    def close(self) -> None:
        self.venv.close()
        if self.eval_venv is not None:
            self.eval_venv.close()
        self.logger.close()
        self.ckpt.close()


# -- set-up ----------------------------------------------------------------------------------------
def setup(task: str | None, reward_ckpt: str | None, offline_ckpt: str, sac_cfg: sac.SACConfig, cfg: OnlineConfig,
          out_dir: str, *, resume: bool = False, run_config: dict | None = None, env_config=None,
          log_backend: str = "none") -> OnlineRun:
    """Everything ``iterate`` needs, checked (arguments as ``train_online``)."""
    task = task or cfg.task
    if task != cfg.task:
        cfg = dataclasses.replace(cfg, task=task)
    v3_name(task)
    if cfg.reward_source == "rewind" and reward_ckpt is None:
        raise ValueError("reward_source='rewind' needs reward_ckpt (a reward run folder)")
    env_config = env_config or MetaWorldConfig()
    iql_state, dims = _pretrained_policy(offline_ckpt, cfg)
    obs_dim, act_dim = int(dims["obs_dim"]), int(dims["act_dim"])

    reward = RewardModel.load(reward_ckpt, cfg.reward_checkpoint) if reward_ckpt is not None else None
    fe, instruction, text = encoders_for(reward, reward_ckpt, [task], [cfg.instruction], cfg, dims, offline_ckpt)
    instruction, text = instruction[0], text[0]

    run_config = dict(run_config or {})
    run_config["online"] = config_to_json(cfg)
    run_config["sac"] = config_to_json(sac_cfg)
    run_config["online_dims"] = {
        "obs_dim": obs_dim, "act_dim": act_dim, "action_chunk": int(cfg.action_chunk),
        "obs_layout": {"instruction": int(text.shape[0]), "frame": fe.dim, "proprio": PROPRIO_DIM},
        "frame_encoder": fe.name, "instruction": instruction, "task": task, "horizon": env_config.horizon,
        "reward_ckpt": os.path.abspath(reward_ckpt) if reward_ckpt else None,
        "offline_ckpt": os.path.abspath(offline_ckpt)}
    run_config["env"] = config_to_json(env_config)
    refuse_existing_run(out_dir, resume)
    ckpt = RunCheckpoints(out_dir, run_config, ignore_on_resume=IGNORE_ON_RESUME)

    keys = run_keys(cfg.seed)
    state = _initial_state(iql_state, keys, cfg, sac_cfg, obs_dim, act_dim, env_config.horizon, fe.dim)
    del iql_state
    start = 0
    if resume and ckpt.latest_step() is not None:
        state = ckpt.restore(state)
        start = int(state["loop"]["env_step"])
    offline = _offline_rows(offline_ckpt, cfg, sac_cfg.gamma) if cfg.uses_offline_data else None
    venv, eval_venv = _envs(task, cfg, env_config, fe)
    logger = MetricsLogger(out_dir, resume_step=start if resume else None, backend=log_backend, config=run_config)
    return OnlineRun(task, cfg, sac_cfg, env_config.horizon, fe, instruction, text, reward, keys, state, start, offline,
                     venv, eval_venv, logger, ckpt)


def _pretrained_policy(offline_ckpt: str, cfg: OnlineConfig):
    """(IQL state, offline_dims) of the offline run, checked against the online action chunk and bonus."""
    iql_state, _, off_cfg = load_offline_checkpoint(offline_ckpt)
    check_offline_bonus(offline_ckpt, cfg)
    dims = off_cfg["offline_dims"]
    act_dim, chunk = int(dims["act_dim"]), int(cfg.action_chunk)
    off_chunk = int(dims.get("action_chunk", 1))
    if off_chunk != chunk:
        raise ValueError(f"{offline_ckpt}: the offline policy predicts action chunks of {off_chunk} "
                         f"(--offline.label.action-chunk {off_chunk}), but OnlineConfig.action_chunk is {chunk}; "
                         f"pass --online.action-chunk {off_chunk} or pre-train with the same chunk length")
    if act_dim != ACTION_DIM * chunk:
        raise ValueError(f"{offline_ckpt}: policy act_dim {act_dim}, MetaWorld with action_chunk {chunk} needs "
                         f"{ACTION_DIM} * {chunk} = {ACTION_DIM * chunk}")
    return iql_state, dims


def encoders_for(reward: RewardModel | None, reward_ckpt: str | None, tasks: Sequence[str],
              instructions: Sequence[str | None], cfg: OnlineConfig, dims: dict, offline_ckpt: str):
    """The frame encoder that reproduces the reward model's frame embeddings (or, without one, the policy's
    frame width), and each task's (instruction, (E,) embedding) by the reward model's text encoder;
    checked against the reward model and the policy's observation width. Shared with the population."""
    obs_dim, layout = int(dims["obs_dim"]), dims.get("obs_layout") or {}
    frame_dim = reward.frame_dim if reward else int(layout.get("frame", obs_dim - 384 - PROPRIO_DIM))
    fe = frame_encoder_for(cfg.frame_encoder, reward.frame_encoder_name if reward else None, frame_dim,
                           cfg.frame_encoder_path, cfg.frame_encoder_dtype, where=f"reward model in {reward_ckpt}")
    text_on = reward.text_encoder_name if reward else None
    found = {}
    for key in dict.fromkeys(zip(tasks, instructions)):
        found[key] = instruction_embedding(key[0], key[1], trained_on=text_on, store=cfg.instruction_store)
    texts = np.stack([found[key][1] for key in zip(tasks, instructions)]).astype(np.float32)
    if reward is not None and texts.shape[1] != reward.text_dim:
        raise ValueError(f"instruction embedding is {texts.shape[1]}-D; the reward model expects {reward.text_dim}")
    want = texts.shape[1] + fe.dim + PROPRIO_DIM
    if want != obs_dim:
        raise ValueError(f"{offline_ckpt}: policy obs_dim {obs_dim} (layout {layout}), but instruction "
                         f"{texts.shape[1]} + frame {fe.dim} ({fe.name}) + proprio {PROPRIO_DIM} = {want}")
    return fe, [found[key][0] for key in zip(tasks, instructions)], texts


def check_offline_bonus(offline_ckpt: str, cfg: OnlineConfig, reward_source: str | None = None) -> None:
    """Raise unless cfg.success_bonus is the bonus the offline run's labels were made with (its
    transitions.h5 info.success_bonus), for a run whose reward source (default cfg.reward_source) adds a
    bonus, unless cfg.check_success_bonus is False. An offline run without transitions.h5, or whose file
    records no bonus, is not checked."""
    t_path = os.path.join(offline_ckpt, "transitions.h5")
    if (reward_source or cfg.reward_source) == "env" or not cfg.check_success_bonus or not os.path.exists(t_path):
        return
    check_success_bonus(read_transitions_info(t_path), cfg.success_bonus, t_path)


def _initial_state(iql_state, keys: dict, cfg: OnlineConfig, sac_cfg: sac.SACConfig, obs_dim: int, act_dim: int,
                   horizon: int, frame_dim: int) -> dict:
    """SAC from the IQL actor / critics, an empty replay, empty episode buffers, fresh counters."""
    n, chunk = cfg.num_envs, int(cfg.action_chunk)
    state = {
        "sac": sac.create(keys["init"], obs_dim, act_dim, sac_cfg, actor_params=iql_state.actor.params,
                          critic_params=iql_state.critic.params,
                          target_critic_params=iql_state.target_critic_params),
        "replay": rb.create(cfg.replay_capacity, obs_dim, act_dim, discounts=chunk > 1),
        "episodes": empty_episodes(n, horizon, frame_dim, obs_dim, ACTION_DIM),
        "loop": _fresh_counters(n),
    }
    if chunk > 1:
        state["chunk"] = chunk_rollout_init(n, chunk, ACTION_DIM)
    # committed to the device like restored arrays, so a resumed run reuses a fresh run's compilations
    dev = jax.devices()[0]
    state.update({k: jax.device_put(v, dev) for k, v in state.items() if k != "loop"})
    return state


def _offline_rows(offline_ckpt: str, cfg: OnlineConfig, gamma: float) -> dict:
    """The offline run's labelled transitions as device rows (for minibatches that mix them in)."""
    chunk = int(cfg.action_chunk)
    t_path = os.path.join(offline_ckpt, "transitions.h5")
    arrays, t_info = load_transitions(t_path)
    check_transition_chunks(arrays, t_info, chunk, gamma, t_path, cfg.chunk_return, flag="--online.chunk-return")
    if chunk > 1 and cfg.chunk_return == "release":  # the release's online update: gamma^H on offline rows too
        arrays = {**arrays, "discounts": np.full_like(arrays["discounts"], np.float32(gamma) ** chunk)}
    keys_off = rb.ROW_KEYS + (("discounts",) if chunk > 1 else ())
    return {k: jnp.asarray(arrays[k], jnp.float32) for k in keys_off}


def _envs(task: str, cfg: OnlineConfig, env_config, fe) -> tuple[VectorEnv, VectorEnv | None]:
    """The N train envs (variation train_seeds[0] + seed * N + i) and the eval envs (eval_seeds[0] + j);
    rendering only when the frame encoder reads images."""
    n = cfg.num_envs
    env_cfg = dataclasses.replace(env_config, render=fe.input_kind == "frames")
    lo = env_cfg.train_seeds[0]
    venv = VectorEnv([task] * n, [lo + cfg.seed * n + i for i in range(n)], env_cfg, num_workers=cfg.num_workers)
    eval_venv = None
    if cfg.eval_episodes:
        elo = env_cfg.eval_seeds[0]
        eval_venv = VectorEnv([task] * cfg.eval_episodes, [elo + j for j in range(cfg.eval_episodes)], env_cfg,
                              num_workers=cfg.num_workers)
    return venv, eval_venv


# -- iteration -------------------------------------------------------------------------------------
def iterate(run: OnlineRun, *, stop_after: int | None = None, progress: bool = True) -> dict:
    """Run the loop from ``run.start`` to cfg.env_steps (or ``stop_after``, with a checkpoint there, as if
    killed right after saving); returns the summary. One iteration = one step of the N envs."""
    cfg, fe, state, timing, n = run.cfg, run.fe, run.state, run.timing, run.n
    venv, keys, start = run.venv, run.keys, run.start
    text_j = jnp.asarray(run.text)
    loop = {k: np.array(v) for k, v in jax.device_get(state["loop"]).items()}
    t_ep = loop["t"].astype(np.int64)
    obs, _ = venv.reset()
    if start > 0 and t_ep.any():
        obs = _replay_partial(venv, state["episodes"], t_ep, obs, fe, loop["state_now"])
    emb = encode_padded(fe, encoder_input(obs, fe))[:n]
    cur = policy_obs(text_j, emb, jnp.asarray(obs["proprio"]))
    if start == 0:
        state["episodes"] = _start_episodes(state["episodes"], jnp.ones(n, bool), emb, cur)
    else:  # the saved partial episodes already hold step t_i; act from the saved observation
        # (through the host, so it is an uncommitted array like the loop's, and `_act` is not recompiled)
        cur = jnp.asarray(np.asarray(state["episodes"].obs[jnp.arange(n), jnp.asarray(t_ep)]))
    if start == 0 and cfg.eval_at_start and run.eval_venv is not None:
        run.evaluate(0)
    end = cfg.env_steps if stop_after is None else min(cfg.env_steps, stop_after)
    bar = tqdm(total=cfg.env_steps, initial=start, disable=not progress, desc=f"online SAC {run.task}", unit="step")
    step, last_metrics, t_start = start, {}, time.perf_counter()
    num_updates = int(loop["updates"])
    recent = list(loop["recent"][loop["recent"] >= 0][-RECENT:])
    log_t0, log_step0, log_upd0 = time.perf_counter(), step, num_updates
    while step < end:
        t0 = time.perf_counter()
        actions = _act(state["sac"].actor, jax.random.fold_in(keys["act"], step), cur)
        if run.chunk > 1:  # sampled chunks (N, H * A) -> the actions executed at this step (N, A)
            state["chunk"], actions = execute_chunks(state["chunk"], actions, mode=cfg.chunk_execution,
                                                     m=float(cfg.chunk_ensemble_m))
        a_host = np.asarray(actions)
        t1 = time.perf_counter()
        timing["act"] += t1 - t0
        if step >= cfg.warm_start_steps and int(loop["inserted"]) > 0:
            state["sac"], last_metrics = run.train_n(state["sac"], state["replay"], run.offline,
                                                     jax.random.fold_in(keys["update"], step), n=n)
            num_updates += n
            if cfg.sync_timing:
                jax.block_until_ready(state["sac"])
        t2 = time.perf_counter()
        timing["update"] += t2 - t1
        nobs, r_env, term, trunc, _ = venv.step(a_host)
        idx = np.flatnonzero(term | trunc)
        x, props, robs = encoder_input(nobs, fe), nobs["proprio"], None
        if idx.size:
            robs, _ = venv.reset_at(idx)
            x = np.concatenate([x, encoder_input(robs, fe)])
            props = np.concatenate([props, robs["proprio"]])
        t3 = time.perf_counter()
        timing["env"] += t3 - t2
        emb_all = encode_padded(fe, x)
        props_all = np.zeros((emb_all.shape[0], props.shape[1]), np.float32)
        props_all[:len(props)] = props
        pobs_all = policy_obs(text_j, emb_all, jnp.asarray(props_all))
        if cfg.sync_timing:
            jax.block_until_ready(pobs_all)
        t4 = time.perf_counter()
        timing["encode"] += t4 - t3
        state["episodes"] = _record_step(state["episodes"], jnp.asarray(t_ep, jnp.int32), actions,
                                         jnp.asarray(r_env), emb_all[:n], pobs_all[:n])
        t_ep += 1
        loop["env_return"] += r_env
        if idx.size:
            recent = _end_episodes(run, idx, t_ep, np.asarray(term), loop, recent, text_j)
            cur = _start_new_episodes(run, idx, emb_all, pobs_all)
        else:
            cur = pobs_all[:n]
        if cfg.sync_timing:
            jax.block_until_ready(state["replay"])
        timing["label"] += time.perf_counter() - t4
        step += n
        bar.update(n)
        crossed = lambda every: step // every != (step - n) // every or step >= end  # noqa: E731
        if crossed(cfg.log_every):
            now = time.perf_counter()
            rec = _train_record(run, loop, recent, last_metrics, (step - log_step0, num_updates - log_upd0,
                                                                  max(now - log_t0, 1e-9)), num_updates)
            run.logger.log(step, rec, phase="online", env_step=int(step), task=run.task, seed=int(cfg.seed))
            bar.set_postfix(sps=f"{rec['perf/env_steps_per_s']:.0f}", ups=f"{rec['perf/updates_per_s']:.0f}",
                            succ=f"{rec['train/success_recent']:.2f}")
            log_t0, log_step0, log_upd0 = now, step, num_updates
        if run.eval_venv is not None and (step // cfg.eval_every != (step - n) // cfg.eval_every
                                          or step >= cfg.env_steps):
            run.evaluate(step)
        if crossed(cfg.ckpt_every):
            t5 = time.perf_counter()
            loop.update(env_step=np.int32(step), t=t_ep.astype(np.int32), updates=np.int32(num_updates),
                        recent=np.array(([-1] * RECENT + recent)[-RECENT:], np.int32),
                        state_now=_current_states(nobs, venv, idx, robs))
            state["loop"] = {k: np.asarray(v) for k, v in loop.items()}
            run.ckpt.save_last(step, state)
            timing["checkpoint"] += time.perf_counter() - t5
    bar.close()
    return {"env_step": step, "seconds": time.perf_counter() - t_start, "updates": num_updates,
            "episodes": int(loop["episodes"]), "train_successes": int(loop["successes"]),
            "best_eval_success": run.best, "timing": dict(timing),
            **{f"last/{k}": float(v) for k, v in jax.device_get(last_metrics).items()}}


def _end_episodes(run: OnlineRun, idx: np.ndarray, t_ep: np.ndarray, term: np.ndarray, loop: dict, recent: list,
                  text_j) -> list:
    """The envs ``idx`` ended their episode: all of them labelled and inserted by one call (K padded to a
    power of 2), then their counters; returns the updated recent outcomes."""
    state = run.state
    k = _bucket(idx.size)
    pad = lambda a: np.concatenate([a, np.zeros(k - idx.size, a.dtype)])  # noqa: E731
    state["replay"], _ = run.finish(state["replay"], state["episodes"], jnp.asarray(pad(idx.astype(np.int32))),
                                    jnp.asarray(pad(t_ep[idx].astype(np.int32))),
                                    jnp.asarray(pad(term[idx].astype(bool))), jnp.int32(idx.size), text_j,
                                    run.reward.params if run.reward is not None else None)
    for i in idx:
        loop["inserted"] += int(t_ep[i])
        loop["episodes"] += 1
        loop["successes"] += int(term[i])
        recent = (recent + [int(term[i])])[-RECENT:]
        loop["returns_sum"] += float(loop["env_return"][i])
        loop["env_return"][i] = 0.0
        t_ep[i] = 0
    return recent


def _start_new_episodes(run: OnlineRun, idx: np.ndarray, emb_all, pobs_all):
    """Step 0 of the envs ``idx`` is their reset observation (rows n.. of the encoded batch); returns the
    observations every env acts from next."""
    n, state = run.n, run.state
    src = np.arange(n)
    src[idx] = n + np.arange(idx.size)
    src_j = jnp.asarray(src)
    started = np.zeros(n, bool)
    started[idx] = True
    state["episodes"] = _start_episodes(state["episodes"], jnp.asarray(started), emb_all[src_j], pobs_all[src_j])
    if run.chunk > 1:
        state["chunk"] = reset_chunks(state["chunk"], jnp.asarray(started))
    return pobs_all[src_j]


def _train_record(run: OnlineRun, loop: dict, recent: list, last_metrics, since: tuple, num_updates: int) -> dict:
    """A training metrics line: the last update's metrics, episode counts, throughput ``since`` the last
    line (env steps, updates, seconds) and the time split."""
    steps, updates, dt = since
    timing = run.timing
    rec = {k: float(v) for k, v in jax.device_get(last_metrics).items()}
    total = sum(timing.values()) or 1.0
    rec.update({"train/episodes": float(loop["episodes"]),
                "train/success_recent": float(np.mean(recent)) if recent else 0.0,
                "train/return_env_mean": float(loop["returns_sum"] / max(1, loop["episodes"])),
                "perf/env_steps_per_s": steps / dt,
                "perf/updates_per_s": updates / dt,
                "perf/updates": float(num_updates),
                **{f"time/{k}_s": v for k, v in timing.items()},
                **{f"time/{k}_frac": v / total for k, v in timing.items()}})
    return rec


def train_online(task: str | None, reward_ckpt: str | None, offline_ckpt: str, sac_cfg: sac.SACConfig,
                 cfg: OnlineConfig, out_dir: str, *, resume: bool = False, run_config: dict | None = None,
                 progress: bool = True, env_config=None, log_backend: str = "none",
                 stop_after: int | None = None) -> dict:
    """Fine-tune the offline run's policy on ``task`` with SAC; returns a summary.

    task: MetaWorld task (None = cfg.task). reward_ckpt: reward run folder (needed for
    reward_source='rewind'; also checks the frame encoder). offline_ckpt: offline run folder (IQL actor
    and critics initialise SAC; its transitions.h5 feeds offline_ratio > 0). env_config: a
    MetaWorldConfig (render is switched on only when the frame encoder needs images). ``stop_after``
    ends the run at that env step with a checkpoint, as if killed right after saving (tests).
    """
    run = setup(task, reward_ckpt, offline_ckpt, sac_cfg, cfg, out_dir, resume=resume, run_config=run_config,
                env_config=env_config, log_backend=log_backend)
    try:
        return iterate(run, stop_after=stop_after, progress=progress)
    finally:
        run.close()
