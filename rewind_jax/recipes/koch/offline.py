"""The Koch recipe's offline phase: IQL + AWR of the chunked policy (rl/chunked_iql.py) on the labelled
demos, in the offline skeleton both recipes share (rl/offline_loop: checkpoints, resume, logging); this
module supplies the chunked state and update. ``load_offline`` opens such a run for the online phase."""

from __future__ import annotations

import os
import sys

import jax
import jax.numpy as jnp

from rewind_jax.checkpoint import (CheckpointError, RunCheckpoints, config_from_json, read_config,
                                   refuse_existing_run)
from rewind_jax.rl import chunked_iql, chunked_networks
from rewind_jax.rl.offline_loop import run_updates
from rewind_jax.recipes.koch.config import RobotConfig, run_config as koch_run_config, unread_on_resume
from rewind_jax.recipes.koch.labels import offline_dataset


def token_dims_for(robot: RobotConfig, model_cfg) -> tuple[int, ...]:
    return (model_cfg.text_dim,) + (model_cfg.frame_dim,) * len(robot.views) + (12,)


def check_chunked(cfg) -> chunked_networks.ChunkedConfig:
    want = token_dims_for(cfg.robot, cfg.model)
    c = cfg.chunked
    if tuple(c.token_dims) != want:
        raise ValueError(f"chunked.token_dims: found {tuple(c.token_dims)}, expected {want} = (text, "
                         f"{len(cfg.robot.views)} view(s) of {cfg.model.frame_dim}, proprio 12) for this robot/encoder")
    if c.act_dim != 12:
        raise ValueError(f"chunked.act_dim: found {c.act_dim}, expected 12 (two 6-joint arms)")
    return c


def run_offline(cfg) -> dict:
    """Label the demos with the reward model, then IQL + AWR of the chunked policy (the loop, checkpoints and
    resume: rl/offline_loop.run_updates)."""

    ccfg, hp, oc = check_chunked(cfg), cfg.chunked_iql, cfg.koch_offline
    out = cfg.out
    refuse_existing_run(out, cfg.resume)  # before labelling
    data = offline_dataset(cfg, cfg.reward_ckpt or run_ref(out, "reward_ckpt"))
    dev = {k: jnp.asarray(v) for k, v in data.items()}

    def show(step, last):
        print(f"[koch offline] step {step}/{oc.steps} " + " ".join(f"{k_}={v:.4g}" for k_, v in last.items()),
              file=sys.stderr)

    return run_updates(out, koch_run_config(cfg), lambda key: chunked_iql.create(key, ccfg, hp),
                       lambda state, key, n: chunked_iql.update_n(state, key, dev, n), oc, resume=cfg.resume,
                       ignore_on_resume=("resume", "koch_offline.updates_per_call") + unread_on_resume(cfg),
                       phase="koch_offline", log_backend=cfg.log_backend, on_log=show,
                       summary={"num_transitions": int(len(data["rewards"]))})


def run_ref(out: str, key: str) -> str:
    """The run folder ``key`` (reward_ckpt / offline_ckpt) recorded in ``out``'s config.json (a resume)."""
    v = read_config(out).get(key) if os.path.exists(os.path.join(out, "config.json")) else None
    if not v:
        raise SystemExit(f"--{key.replace('_', '-')} RUN_DIR is needed")
    return v


def load_offline(run_dir: str):
    """(ChunkedIQLState, run config dict) of a koch offline run folder."""
    rc = read_config(run_dir)
    if "chunked" not in rc or "chunked_iql" not in rc:
        raise CheckpointError(f"{run_dir}/config.json: no 'chunked' / 'chunked_iql' section — not a koch offline run")
    ccfg = config_from_json(chunked_networks.ChunkedConfig, rc["chunked"], f"{run_dir}/config.json: chunked")
    hp = config_from_json(chunked_iql.ChunkedIQLConfig, rc["chunked_iql"], f"{run_dir}/config.json: chunked_iql")
    target = {"iql": chunked_iql.create(jax.random.PRNGKey(0), ccfg, hp), "rng": jax.random.PRNGKey(0)}
    ck = RunCheckpoints(run_dir)
    state = ck.restore(target)
    ck.close()
    return state["iql"], rc
