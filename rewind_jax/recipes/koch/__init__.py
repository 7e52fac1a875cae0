"""The real-robot ReWiND recipe on the Koch (REFERENCE.md §8), simulated or real: the ``koch`` presets.

    python train.py --phase reward  --preset koch-sim-tiny --out runs/koch/reward
    python train.py --phase offline --preset koch-sim-tiny --out runs/koch/offline --reward-ckpt runs/koch/reward
    python train.py --phase online  --preset koch-sim-tiny --out runs/koch/online \\
        --reward-ckpt runs/koch/reward --offline-ckpt runs/koch/offline

One idea per file: ``config.py`` (the recipe's config sections: robot, koch_offline, koch_online),
``data.py`` (joint units, demos, their encodings, each view as its own video), ``labels.py`` (demos ->
labelled chunked transitions; the success bonus recorded with them and checked where they are read),
``reward.py`` / ``offline.py`` / ``online.py`` (the three phases), ``env.py`` (the sim rig or the real arms).

Encoders: ``state`` (default on CPU: the simulator's state vector zero-padded, the honest pseudo-encoder)
gives one view; ``dinov2`` encodes each camera of ``robot.cameras`` separately. The reward model sees
each view as its own video (REFERENCE §8: both camera views are separate videos), so its store holds
one trajectory per (demo, view); labels are the mean of the views' progress. The policy observation is
``[instruction (E) | view_1 (D) ... view_V (D) | proprio (12)]`` = ChunkedConfig.token_dims, proprio
and actions in [-1, 1] (body joints: normalised / 100; gripper: normalised / 50 - 1).

Phases: reward = ``train_reward`` on the first ``reward_demos`` demos; offline = IQL + AWR of the chunked
policy (rl/chunked_iql.py) on the labelled demos (success bonus 125); online = KL-regularised chunked
SAC (rl/chunked.py) with the learner in its own thread (rl/learner.py) while the newest published
parameters act on the robot with temporal ensembling; episodes of 250 steps, rewards from the reward
model on every prefix plus the bonus on success, 50/25/25 offline / failure / success batches.
"""

from __future__ import annotations

from rewind_jax.recipes import Recipe
from rewind_jax.recipes.koch.config import READS, KochOfflineConfig, KochOnlineConfig, RobotConfig
from rewind_jax.recipes.koch.data import (encoded_stores, ensure_demos, frame_encoder, from_unit, sim_config, subset,
                                          to_unit, views_as_videos)
from rewind_jax.recipes.koch.env import make_env
from rewind_jax.recipes.koch.labels import TRANSITIONS, label_demos, load_transitions, offline_dataset
from rewind_jax.recipes.koch.offline import check_chunked, load_offline, run_offline, token_dims_for
from rewind_jax.recipes.koch.online import run_online
from rewind_jax.recipes.koch.reward import run_reward

__all__ = ["KochOfflineConfig", "KochOnlineConfig", "RobotConfig", "RECIPE", "READS", "check_chunked",
           "encoded_stores", "ensure_demos", "frame_encoder", "from_unit", "label_demos", "load_offline",
           "load_transitions", "make_env", "offline_dataset", "run_offline", "run_online", "run_reward",
           "sim_config", "subset", "to_unit", "token_dims_for", "views_as_videos", "TRANSITIONS"]

RECIPE = Recipe(
    name="koch", command="python train.py --phase reward|offline|online",
    reads=READS, modules=tuple(f"{__name__}.{m}" for m in ("config", "data", "env", "labels", "offline", "online",
                                                           "reward")),
    phases={"reward": lambda cfg, given: run_reward(cfg), "offline": lambda cfg, given: run_offline(cfg),
            "online": lambda cfg, given: run_online(cfg)})
"""The recipe train.py runs for the koch presets (the flags set on the command line are not needed:
model widths must match the recipe's encoders, checked in the reward phase)."""
