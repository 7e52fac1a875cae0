"""The online phase's configuration: ``OnlineConfig`` (SAC hyper-parameters live in rl/sac.SACConfig)."""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

from rewind_jax.reward.labeling import REWARD_FRAMES
from rewind_jax.rl import chunking
from rewind_jax.rl import networks as nets

REWARD_SOURCES = ("rewind", "sparse", "env")
CHUNK_EXECUTIONS = ("open_loop", "ensemble")
BATCH_MIXES = ("uniform", "offline_failure_success")


@dataclasses.dataclass(frozen=True)
class OnlineConfig:
    """Online SAC fine-tuning loop (SAC hyper-parameters live in SACConfig)."""

    task: str = "window-close"
    """Unseen MetaWorld task to learn (paper: the 8 POLICY_TASKS)."""
    instruction: str | None = None
    """Instruction z_new given to the reward model and the policy; None = the task's canonical one."""
    env_steps: int = 100_000
    """Total env steps (summed over the parallel envs)."""
    warm_start_steps: int = 4000
    """The first env steps are collected by the frozen pre-trained policy, with no updates."""
    num_envs: int = 8
    """Parallel envs; each has its own fixed train variation (seed train_seeds[0] + seed * num_envs + i)."""
    num_workers: int | None = None
    """Worker processes stepping the envs (None = min(num_envs, CPU count); 0 = in this process)."""
    reward_source: Literal["rewind", "sparse", "env"] = "rewind"
    """'rewind': learned progress R(o_0..o_t+1, z) + success bonus (paper eq. 6); 'sparse': the success
    bonus alone (the paper's Sparse baseline); 'env': the env's own dense reward (an oracle, no bonus)."""
    success_bonus: float = 200.0
    """Added to the reward of the success step (paper: 200 MetaWorld). Must equal the bonus the offline
    run's labels were made with (--offline.label.success-bonus, recorded in its transitions.h5) unless
    check_success_bonus is False."""
    check_success_bonus: bool = True
    """Refuse to start when success_bonus differs from the bonus recorded with the offline labels
    (reward_source 'env' adds none: not checked); False (--online.no-check-success-bonus) = use another
    bonus on purpose, e.g. an ablation."""
    offline_ratio: float = 0.0
    """Share of every minibatch drawn from the offline transitions (paper 0; release 0.5)."""
    replay_capacity: int = 100_000
    """Rows of the device replay ring buffer."""
    batch_size: int | None = None
    """Minibatch of each critic step; None = SACConfig.batch_size (256)."""
    eval_every: int = 10_000
    """Deterministic evaluation every this many env steps (and at the end)."""
    eval_episodes: int = 10
    """Evaluation episodes, one per eval variation (seeds eval_seeds[0] + j)."""
    eval_at_start: bool = True
    """Also evaluate the pre-trained policy at env step 0."""
    log_every: int = 1000
    """Write a training metrics.jsonl line every this many env steps."""
    ckpt_every: int = 10_000
    """Save the resumable 'last' checkpoint every this many env steps."""
    seed: int = 0
    """PRNG seed (actions, updates) and train variation offset."""
    frame_encoder: Literal["state", "dinov2"] = "state"
    """Frame encoder of the policy and reward inputs; must be the one the reward model was trained on."""
    frame_encoder_path: str | None = None
    """DINOv2 checkpoint directory or Hub id (None = facebook/dinov2-base)."""
    frame_encoder_dtype: str = "float32"
    """DINOv2 compute dtype ('float32' or 'bfloat16')."""
    instruction_store: str | None = None
    """A TrajectoryStore (.emb.h5) whose instruction table already holds the instruction's embedding
    (e.g. the encoded eval store, which has every eval task's instructions). The text encoder is then not
    loaded, so the phase runs where its weights are not installed. None = encode with MiniLM."""
    reward_checkpoint: str = "best"
    """Which reward checkpoint labels the rollouts: 'best' or 'last'."""
    sync_timing: bool = False
    """Block after every phase so the recorded time split is exact (slower: updates no longer overlap
    env stepping)."""
    action_chunk: int = 1
    """H: the policy predicts chunks of H actions (act_dim = H * 4); 1 = single actions. Must equal the
    offline run's --offline.label.action-chunk (the release used 10)."""
    reward_frame: Literal["next", "current"] = "next"
    """Which prefix rewards action t ('rewind' source): 'next' = R(o_0..o_{t+1}, z_new), the progress after
    it (the release's labelling); 'current' = R(o_0..o_t, z_new), the paper's R_psi(o_{1:t}, z_new)."""
    chunk_return: Literal["discounted", "release"] = "discounted"
    """With action_chunk > 1, a chunk row's reward and discount (rl/chunking.chunk_transitions):
    'discounted' = its discounted reward over its real steps, discount gamma^h; 'release' = the release's
    online buffer: the undiscounted sum of all H entries (past the episode end the last real step's reward
    repeated), the success bonus once, discount gamma^H on every row (offline rows mixed in too). Must
    equal the offline run's --offline.label.chunk-return when offline rows are mixed in."""
    chunk_execution: Literal["open_loop", "ensemble"] = "open_loop"
    """How chunks are executed (training and evaluation): 'open_loop' = sample a chunk every H steps and
    run it to its end (the release); 'ensemble' = a chunk every step, execute the temporal ensemble of
    the predictions for the step (ACT; weights exp(-m i), oldest first)."""
    chunk_ensemble_m: float = chunking.DEFAULT_M
    """Temporal-ensembling rate m for chunk_execution='ensemble' (paper §8: 0.01; 0.1 for grasping)."""
    batch_mix: Literal["uniform", "offline_failure_success"] = "uniform"
    """Minibatch composition: 'uniform' = offline_ratio from the offline transitions, the rest uniform
    from the replay; 'offline_failure_success' = offline / online-failure / online-success rows in
    batch_mix_fractions (the real-robot 50/25/25 sampling, replay.sample_by_outcome)."""
    batch_mix_fractions: tuple[float, float, float] = (0.5, 0.25, 0.25)
    """Offline / online-failure / online-success shares for batch_mix='offline_failure_success'."""

    def __post_init__(self):
        checks = [
            ("env_steps", self.env_steps >= 1, ">= 1"),
            ("warm_start_steps", self.warm_start_steps >= 0, ">= 0"),
            ("num_envs", self.num_envs >= 1, ">= 1"),
            ("reward_source", self.reward_source in REWARD_SOURCES, f"one of {REWARD_SOURCES}"),
            ("offline_ratio", 0.0 <= self.offline_ratio <= 1.0, "in [0, 1]"),
            ("replay_capacity", self.replay_capacity >= 1, ">= 1"),
            ("batch_size", self.batch_size is None or self.batch_size >= 1, "None or >= 1"),
            ("eval_every", self.eval_every >= 1, ">= 1"),
            ("eval_episodes", self.eval_episodes >= 0, ">= 0"),
            ("log_every", self.log_every >= 1, ">= 1"),
            ("ckpt_every", self.ckpt_every >= 1, ">= 1"),
            ("frame_encoder", self.frame_encoder in ("state", "dinov2"), "'state' or 'dinov2'"),
            ("reward_checkpoint", self.reward_checkpoint in ("best", "last"), "'best' or 'last'"),
            ("action_chunk", self.action_chunk >= 1, ">= 1"),
            ("reward_frame", self.reward_frame in REWARD_FRAMES, f"one of {REWARD_FRAMES}"),
            ("chunk_return", self.chunk_return in chunking.CHUNK_RETURNS, f"one of {chunking.CHUNK_RETURNS}"),
            ("chunk_execution", self.chunk_execution in CHUNK_EXECUTIONS, f"one of {CHUNK_EXECUTIONS}"),
            ("chunk_ensemble_m", math.isfinite(self.chunk_ensemble_m) and self.chunk_ensemble_m >= 0,
             "a finite number >= 0"),
            ("batch_mix", self.batch_mix in BATCH_MIXES, f"one of {BATCH_MIXES}"),
            ("batch_mix_fractions", len(self.batch_mix_fractions) == 3 and min(self.batch_mix_fractions) >= 0
             and abs(sum(self.batch_mix_fractions) - 1.0) < 1e-6, "three non-negative numbers summing to 1"),
            ("offline_ratio", self.batch_mix == "uniform" or self.offline_ratio == 0.0,
             "0 with batch_mix='offline_failure_success' (its offline share is batch_mix_fractions[0])"),
        ]
        object.__setattr__(self, "batch_mix_fractions", tuple(float(f) for f in self.batch_mix_fractions))
        nets.check_config(self, checks)

    @property
    def uses_offline_data(self) -> bool:
        return self.batch_mix != "uniform" or self.offline_ratio > 0
