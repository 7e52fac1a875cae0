"""The Koch recipe's own config sections: the rig and its demos (``robot``), the offline loop
(``koch_offline``) and the online loop (``koch_online``). The chunked networks are ``chunked`` /
``chunked_iql`` (rl/chunked_networks.py, rl/chunked.py, rl/chunked_iql.py); the reward model's sections
are shared with MetaWorld.

The success bonus is one field, ``koch_offline.label.success_bonus``: it labels the demos, is recorded with
the labelled transitions (``<offline run>/transitions.h5``) and the online phase adds the same field on a
successful rollout after checking it against the recorded one (rl/labels.check_success_bonus).

A Koch run folder's ``config.json`` holds only the sections the recipe reads (``READS``, :func:`run_config`);
the MetaWorld sections of the shared config are neither written there nor compared on resume
(:func:`unread_on_resume`), so folders written before (with the old ``offline`` / ``iql`` values of
``--preset koch``) resume too.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from rewind_jax.checkpoint import config_to_json
from rewind_jax.rl.labels import LabelConfig

READS = ("out", "resume", "log_backend", "progress", "reward_ckpt", "offline_ckpt",
         "model", "sampler", "reward", "robot", "chunked", "chunked_iql", "koch_offline", "koch_online")
"""The config sections the Koch recipe reads: the reward model's (shared with MetaWorld) and its own; never
data, iql, offline, sac, online or env (the MetaWorld recipe's)."""
NAMES = ("phase", "preset")
"""Top-level fields a run folder records besides READS (which phase and preset made it)."""


def run_config(cfg) -> dict:
    """The JSON config a Koch phase writes to (and compares with) its run folder: READS and NAMES only."""
    return {k: v for k, v in config_to_json(cfg).items() if k in READS or k in NAMES}


def unread_on_resume(cfg) -> tuple[str, ...]:
    """``ignore_on_resume`` prefixes for every field of ``cfg`` outside READS and NAMES: a folder that
    recorded them (written before :func:`run_config`) is compared on what the recipe reads alone."""
    return tuple(p for f in dataclasses.fields(cfg) if f.name not in READS and f.name not in NAMES
                 for p in (f"{f.name}.", f"{f.name}:"))


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    """The Koch rig (simulated or real), its demos and how frames are encoded."""

    sim: bool = True
    """Use the simulated Koch (MuJoCo behind the Dynamixel simulator); False = real arms on robot.ports."""
    ports: tuple[str, ...] = ()
    """Real follower ports, left then right (/dev/serial/by-id/...); needed when sim is False."""
    calibration: tuple[str, ...] = ()
    """Real follower calibration JSON files, same order as ports (empty = identity calibration)."""
    cameras: tuple[str, ...] = ("top", "side")
    """Camera views, in policy-token order. Real rigs: NAME=INDEX_OR_PATH (e.g. top=0 side=2)."""
    transport: Literal["loopback", "pty"] = "loopback"
    """Simulator transport: in-process loopback (fast, simulated clock) or ptys (wall clock, like hardware)."""
    image_size: int = 96
    """Simulated camera renders (square, pixels)."""
    data_dir: str = "runs/koch-data"
    """Where demos and their encodings live (made on first use)."""
    episodes: str | None = None
    """Existing episode store of demos (real robot: recorded with ``python -m rewind_jax.koch.bridge record``);
    None = data_dir/episodes.h5, recorded by scripted teleop when robot.sim."""
    eval_episodes: str | None = None
    """Held-out demos for the reward phase's best checkpoint; None = data_dir/eval_episodes.h5 (sim)."""
    num_demos: int = 10
    """Demos for the policy (paper: 10 per task)."""
    reward_demos: int = 5
    """Of those, the first this many train the reward model (paper: 5 per task)."""
    eval_demos: int = 2
    """Held-out demos recorded in sim for reward-checkpoint selection (0 = none)."""
    encoder: Literal["state", "dinov2"] = "state"
    """Frame encoder: 'state' (sim state pseudo-encoder, CPU) or 'dinov2' (camera frames, per view)."""
    dinov2_weights: str | None = None
    """DINOv2 checkpoint directory or Hub id (encoder 'dinov2')."""
    state_width: int = 64
    """Width of the state pseudo-embedding."""
    grasping: bool = False
    """Grasping task: KL alpha 20 and ensembling m 0.1 (else 10 and 0.01)."""
    seed: int = 0
    """Seed of demo recording (cube placements) and of the online scene resets."""

    def __post_init__(self):
        for name, v, lo in (("num_demos", self.num_demos, 1), ("reward_demos", self.reward_demos, 1),
                            ("eval_demos", self.eval_demos, 0), ("image_size", self.image_size, 0),
                            ("state_width", self.state_width, 1)):
            if v < lo:
                raise ValueError(f"RobotConfig.{name}: found {v}, expected >= {lo}")
        if self.reward_demos > self.num_demos:
            raise ValueError(f"RobotConfig.reward_demos: found {self.reward_demos}, expected <= num_demos ({self.num_demos})")
        if self.encoder == "dinov2" and self.image_size == 0 and self.sim:
            raise ValueError("RobotConfig.image_size: the dinov2 encoder needs camera frames (image_size > 0)")

    @property
    def views(self) -> tuple[str, ...]:
        """Encoded views: the camera names (dinov2) or the single 'state' view."""
        return tuple(c.partition("=")[0] for c in self.cameras) if self.encoder == "dinov2" else ("state",)


@dataclasses.dataclass(frozen=True)
class KochOfflineConfig:
    """Offline IQL + AWR of the chunked policy (hyper-parameters in ChunkedIQLConfig)."""

    steps: int = 20_000
    """Updates (paper §8: 20k)."""
    updates_per_call: int = 500
    """Updates fused into one compiled lax.scan call."""
    log_every: int = 500
    """metrics.jsonl line every this many updates."""
    ckpt_every: int = 5000
    """Last checkpoint every this many updates."""
    reward_checkpoint: str = "best"
    """Which reward checkpoint labels the demos ('best' falls back to 'last')."""
    label: LabelConfig = LabelConfig(success_bonus=125.0)
    """Labelling (paper §8: success bonus 125). ``label.success_bonus`` is the recipe's one bonus: the online
    phase adds it on a successful rollout too, after checking it against the bonus the offline run's
    transitions were labelled with."""
    seed: int = 0
    """PRNG seed."""

    def __post_init__(self):
        # MetaWorld labelling fields the recipe would ignore are refused: its chunks come from --chunked.chunk-len
        # (rl/chunked_iql.chunk_dataset) over per-step labels, and its rollouts get the progress after each action
        chunks = "the Koch recipe's chunks are --chunked.chunk-len (ChunkedConfig.chunk_len), labelled per step"
        for name, default, why in (("action_chunk", 1, chunks), ("chunk_return", "discounted", chunks),
                                   ("reward_frame", "next", "the Koch recipe labels its demos and rollouts with "
                                                            "the progress after each action")):
            if getattr(self.label, name) != default:
                raise ValueError(f"KochOfflineConfig.label.{name}: found {getattr(self.label, name)!r}, expected "
                                 f"{default!r}; {why}")


@dataclasses.dataclass(frozen=True)
class KochOnlineConfig:
    """Online KL-regularised chunked SAC with learning while acting (paper §8)."""

    env_steps: int = 50_000
    """Robot steps in total (paper: 50k, about 1 h)."""
    max_episode_steps: int = 250
    """Episode length (paper: 250)."""
    warm_start_steps: int = 3000
    """Steps collected by the frozen pre-trained policy before the learner starts updating."""
    gradient_steps_per_rollout: int = 75
    """Critic gradient steps per rollout (paper: 75 per 250-step rollout); the actor steps once per
    ChunkedConfig.utd (5) of them. A multiple of utd."""
    batch_fractions: tuple[float, float, float] = (0.5, 0.25, 0.25)
    """Offline / online-failure / online-success shares of every batch."""
    replay_capacity: int | None = None
    """Online replay rows (None = env_steps)."""
    reward_checkpoint: str = "best"
    """Which reward checkpoint labels rollouts."""
    ensemble_m: float | None = None
    """Temporal-ensembling rate m (None = 0.1 if robot.grasping else 0.01)."""
    kl_alpha: float | None = None
    """KL weight (None = 20 if robot.grasping else 10)."""
    ckpt_every_rounds: int = 1
    """Save the online state (incl. the replay) after every this many learner rounds."""
    save_replay: bool = True
    """Include the replay buffer in checkpoints (a cheap resume; large on real-robot sizes)."""
    seed: int = 0
    """PRNG seed."""

    def __post_init__(self):
        for name, v in (("env_steps", self.env_steps), ("max_episode_steps", self.max_episode_steps),
                        ("gradient_steps_per_rollout", self.gradient_steps_per_rollout),
                        ("ckpt_every_rounds", self.ckpt_every_rounds)):
            if v < 1:
                raise ValueError(f"KochOnlineConfig.{name}: found {v}, expected >= 1")
        if self.warm_start_steps < 0:
            raise ValueError(f"KochOnlineConfig.warm_start_steps: found {self.warm_start_steps}, expected >= 0")

