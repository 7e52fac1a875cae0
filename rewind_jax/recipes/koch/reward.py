"""The Koch recipe's reward phase: record + encode the demos if needed, then train the reward model on the
first ``robot.reward_demos`` demos, each camera view its own video (REFERENCE §8); the held-out demos
(``robot.eval_demos``) are the validation split that selects 'best'."""

from __future__ import annotations

import sys

from rewind_jax.reward.trainer import train_reward
from rewind_jax.recipes.koch.config import run_config as koch_run_config, unread_on_resume
from rewind_jax.recipes.koch.data import encoded_stores, views_as_videos


def run_reward(cfg) -> dict:
    """Record + encode demos if needed, then train the reward model on the first reward_demos demos."""

    robot = cfg.robot
    stores = encoded_stores(robot, "episodes")
    train = views_as_videos(stores, robot.reward_demos)
    ev = encoded_stores(robot, "eval_episodes")
    eval_store = views_as_videos(ev) if ev else None
    _check_reward_dims(cfg.model, train)
    print(f"[koch reward] {train.num_trajectories} videos ({len(stores)} view(s) x {robot.reward_demos} demos), "
          f"eval {0 if eval_store is None else eval_store.num_trajectories}", file=sys.stderr)
    # the held-out demos of the training tasks are the validation split that selects 'best'
    return train_reward(cfg.model, cfg.sampler, cfg.reward, train, cfg.out, val_store=eval_store, resume=cfg.resume,
                        run_config=koch_run_config(cfg), ignore_on_resume=unread_on_resume(cfg),
                        log_backend=cfg.log_backend, progress=cfg.progress)


def _check_reward_dims(model_cfg, store) -> None:
    if store.frame_dim != model_cfg.frame_dim or store.text_dim != model_cfg.text_dim:
        raise ValueError(f"model.frame_dim / model.text_dim: found {model_cfg.frame_dim} / {model_cfg.text_dim}, "
                         f"the encoded demos have {store.frame_dim} / {store.text_dim} (robot.state_width or the "
                         "encoders must match the reward model)")

