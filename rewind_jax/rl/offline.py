"""The offline phase: label demos with a reward checkpoint, then pre-train the policy with IQL on device.

Run folder (see rewind_jax.checkpoint): config.json, transitions.h5 (the labelled set, reusable),
checkpoints/last (IQL state + PRNG key + step), metrics.jsonl. The loop is the skeleton both recipes share
(rl/offline_loop.run_updates); this module supplies MetaWorld's labels, IQL state and update.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp

from rewind_jax import parallel
from rewind_jax.checkpoint import (CheckpointError, RunCheckpoints, config_from_json, config_to_json, read_config,
                                   refuse_existing_run)
from rewind_jax.data.store import TrajectoryStore
from rewind_jax.reward.handle import RewardModel
from rewind_jax.rl import iql
from rewind_jax.rl.labels import LabelConfig, check_transition_chunks, label_store, load_transitions, save_transitions
from rewind_jax.rl.offline_loop import run_updates


@dataclasses.dataclass(frozen=True)
class OfflineConfig:
    """Offline pre-training loop (IQL hyper-parameters live in IQLConfig)."""

    steps: int = 100_000
    """IQL updates (paper: 100k MetaWorld, 20k real robot; release: 15k)."""
    updates_per_call: int = 1000
    """Updates fused into one compiled lax.scan call."""
    log_every: int = 1000
    """Write a metrics.jsonl line every this many updates (a multiple of updates_per_call is best)."""
    ckpt_every: int = 10_000
    """Save the last checkpoint every this many updates."""
    seed: int = 0
    """PRNG seed of initialisation and minibatch sampling."""
    num_devices: int | None = None
    """Devices in the data-parallel mesh (None = all; 1 = no sharding)."""
    reward_checkpoint: str = "best"
    """Which reward checkpoint labels the demos: 'best' or 'last'."""
    label: LabelConfig = LabelConfig()
    """Labelling of demos into transitions."""


def build_transitions(reward_ckpt: str | None, demos: TrajectoryStore, cfg: OfflineConfig,
                      gamma: float = 0.99) -> tuple[dict, dict]:
    """Label ``demos`` with the reward run in ``reward_ckpt``; checks the store matches its encoders.
    ``gamma`` (the IQL discount) discounts the rewards inside action chunks (cfg.label.action_chunk > 1).
    With ``cfg.label.reward_source='sparse'`` the labels are the success bonus alone and ``reward_ckpt``
    may be None (when given, its encoders are still checked against the store)."""
    reward = None
    if reward_ckpt is not None:
        reward = RewardModel.load(reward_ckpt, cfg.reward_checkpoint)
        reward.check_store(demos, f"demo store (labelled by the reward model in {reward_ckpt})")
    elif cfg.label.reward_source != "sparse":
        raise ValueError("offline labelling with reward_source='rewind' needs reward_ckpt (a reward run folder)")
    arrays, info = label_store(reward, demos, cfg.label, gamma=gamma)
    info.update({"reward_ckpt": os.path.abspath(reward_ckpt) if reward_ckpt else None,
                 "reward_checkpoint": cfg.reward_checkpoint})
    return arrays, info


def _device_data(arrays: dict, mesh) -> dict:
    data = {k: jnp.asarray(arrays[k], jnp.float32) for k in iql.DATA_KEYS + iql.OPTIONAL_KEYS if k in arrays}
    return data if mesh is None else parallel.replicate(mesh, data)


def train_offline(reward_ckpt: str | None, demos: TrajectoryStore | None, iql_cfg: iql.IQLConfig,
                  cfg: OfflineConfig, out_dir: str, *, resume: bool = False, run_config: dict | None = None,
                  progress: bool = True, transitions: tuple[dict, dict] | None = None,
                  stop_after: int | None = None, log_backend: str = "none") -> dict:
    """Label (or reuse out_dir/transitions.h5, or the given ``transitions``), then run IQL.

    Returns a summary with the final step and the last metrics. ``stop_after`` ends early (tests).
    The loop, its checkpoints, resume and logging: rl/offline_loop.run_updates.
    """
    refuse_existing_run(out_dir, resume)  # before labelling
    os.makedirs(out_dir, exist_ok=True)
    t_path = os.path.join(out_dir, "transitions.h5")
    if transitions is None:
        if os.path.exists(t_path):
            transitions = load_transitions(t_path)
        else:
            if demos is None or (reward_ckpt is None and cfg.label.reward_source != "sparse"):
                raise ValueError("offline phase needs --reward-ckpt and demos (--data.train) to label "
                                 "(--offline.label.reward-source sparse needs only the demos)")
            transitions = build_transitions(reward_ckpt, demos, cfg, gamma=iql_cfg.gamma)
            save_transitions(t_path, *transitions)
    arrays, info = transitions
    chunk = check_transition_chunks(arrays, info, cfg.label.action_chunk, iql_cfg.gamma, t_path,
                                    cfg.label.chunk_return)
    obs_dim, act_dim = int(arrays["obs"].shape[1]), int(arrays["actions"].shape[1])
    run_config = dict(run_config or {})
    run_config["iql"] = config_to_json(iql_cfg)  # the config this run uses (load_offline_checkpoint reads it)
    run_config["offline_dims"] = {"obs_dim": obs_dim, "act_dim": act_dim, "obs_layout": info.get("obs_layout"),
                                  "action_chunk": chunk}
    mesh = None if cfg.num_devices == 1 or (cfg.num_devices is None and jax.device_count() == 1) \
        else parallel.make_mesh(cfg.num_devices)
    data = _device_data(arrays, mesh)
    return run_updates(out_dir, run_config, lambda key: iql.create(key, obs_dim, act_dim, iql_cfg),
                       lambda state, key, n: iql.update_n(state, key, data, n, mesh), cfg,
                       resume=resume, ignore_on_resume=("resume", "offline.updates_per_call", "iql.merged_passes"),
                       phase="offline", log_backend=log_backend, progress=progress, desc="offline IQL",
                       stop_after=stop_after, summary={"num_transitions": int(len(arrays["rewards"]))})


def load_offline_checkpoint(run_dir: str):
    """(IQLState, IQLConfig, run config dict) from an offline run folder (restores on any device)."""
    cfg = read_config(run_dir)
    dims = cfg.get("offline_dims")
    if dims is None or "iql" not in cfg:
        raise CheckpointError(f"{run_dir}/config.json: no 'offline_dims'/'iql' — not an offline run folder")
    iql_cfg = config_from_json(iql.IQLConfig, cfg["iql"], f"{run_dir}/config.json: iql")
    target = {"iql": iql.create(jax.random.PRNGKey(0), dims["obs_dim"], dims["act_dim"], iql_cfg),
              "rng": jax.random.PRNGKey(0)}
    ckpt = RunCheckpoints(run_dir)
    state = ckpt.restore(target)
    ckpt.close()
    return state["iql"], iql_cfg, cfg
