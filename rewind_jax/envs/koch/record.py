"""Record teleoperated Koch episodes into the raw episode store (rewind_jax.data.episodes).

Each episode of T ticks stores: frames/<camera> (T+1, H, W, 3) uint8; actions (T, 12) = the clipped
goals actually sent; proprio (T+1, 12) follower joints (left then right, normalised units); success
(T+1,) bool (True from the observation after the operator pressed 'success'); extra/leader_action
(T, 12) and extra/frame_time_<camera> (T+1,) capture times (s, time.monotonic). Each episode is written
atomically, so an interrupted recording keeps every episode finished before it.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from rewind_jax.data.episodes import Episode, EpisodeStore
from rewind_jax.envs.koch.operator import QUIT, RESET, SUCCESS, OperatorSource
from rewind_jax.envs.koch.teleop import Rate, Teleop

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class RecordConfig:
    """What to record."""

    store_path: str = "data/koch_episodes.h5"
    """Episode store (HDF5) to append to; created if missing."""
    task: str = "koch-task"
    """Task name stored with every episode (the reward model's task key)."""
    instruction: str = ""
    """Language instruction stored with every episode."""
    num_episodes: int = 10
    """Episodes to record (fewer if the operator quits)."""
    max_steps: int = 250
    """Ticks per episode before it ends on its own (ReWiND: 250-step episodes)."""
    success_outcome: str = "demo"
    """Outcome label of an episode the operator marked successful ('failure' otherwise)."""
    key_prefix: str = ""
    """Prefix of episode keys '<prefix><task>/ep0000'."""

    def __post_init__(self):
        if self.max_steps < 1:
            raise ValueError(f"RecordConfig.max_steps: expected >= 1, got {self.max_steps}")
        if not self.task:
            raise ValueError("RecordConfig.task: empty task name")


def record_episode(teleop: Teleop, operator: OperatorSource, config: RecordConfig,
                   on_tick=None, state_source=None) -> Episode | None:
    """Record one episode; returns it, or None if the operator quit (before or during it).

    The episode ends on 'success' (kept, success flag on the final observation), 'reset' (kept as a
    failure), 'quit' (discarded), or after ``config.max_steps`` ticks. ``state_source()`` (optional,
    e.g. a simulator's state vector) is sampled with every observation into the episode's ``state``.
    """
    if teleop.leaders is None:
        raise ValueError("record_episode: teleop has no leader arms to record actions from")
    if not operator.wait_start(f"Episode of task {config.task!r}: '{config.instruction}'"):
        return None
    proprio, leader, sent, stamps, states = [], [], [], [], []
    frames: dict[str, list[np.ndarray]] = {c: [] for c in teleop.cameras}
    success = False
    clock = getattr(teleop, "clock", time.monotonic)
    rate = Rate(teleop.config.fps, "record", teleop.config.warn_every_s, clock=clock,
                sleep=getattr(teleop, "sleep", time.sleep))
    t_start = clock()
    for _ in range(config.max_steps):
        tk = teleop.tick()
        if state_source is not None:
            states.append(np.asarray(state_source(), np.float32))
        if on_tick is not None:
            on_tick(tk)
        proprio.append(tk.proprio)
        leader.append(tk.leader_action)
        sent.append(tk.sent_action)
        for c in frames:
            frames[c].append(tk.frames[c])
        stamps.append(tk.frame_times)
        sig = operator.poll()
        if QUIT in sig:
            log.info("operator quit: episode discarded")
            return None
        if SUCCESS in sig:
            success = True
            break
        if RESET in sig:
            break
        rate.sleep()
    last, last_frames, last_stamps = teleop.observe()  # the observation after the final action
    if state_source is not None:
        states.append(np.asarray(state_source(), np.float32))
    proprio.append(last)
    for c in frames:
        frames[c].append(last_frames[c])
    stamps.append(last_stamps)
    t = len(sent)
    flags = np.zeros(t + 1, bool)
    flags[-1] = success
    extra = {"leader_action": np.stack(leader).astype(np.float32)}
    for c in frames:
        extra[f"frame_time_{c}"] = np.array([s[c] - t_start for s in stamps], np.float64)
    ep = Episode(
        frames={c: np.stack(v).astype(np.uint8) for c, v in frames.items()},
        actions=np.stack(sent).astype(np.float32),
        proprio=np.stack(proprio).astype(np.float32),
        success=flags,
        task=config.task,
        instruction=config.instruction,
        outcome=config.success_outcome if success else "failure",
        state=np.stack(states) if state_source is not None else None,
        extra=extra,
        info={"robot": "koch-v1.1", "fps": teleop.config.fps, "units": "range_m100_100 body, 0..100 gripper",
              "layout": "left 6 then right 6" if teleop.followers.dim == 12 else f"{teleop.followers.dim} joints",
              "overruns": rate.overruns, "duration_s": clock() - t_start},
    )
    return ep


def next_key(store: EpisodeStore, config: RecordConfig) -> str:
    prefix = f"{config.key_prefix}{config.task}/ep"
    n = sum(1 for k in store.keys() if k.startswith(prefix))
    while f"{prefix}{n:04d}" in store:
        n += 1
    return f"{prefix}{n:04d}"


def record(teleop: Teleop, operator: OperatorSource, config: RecordConfig, on_tick=None,
           metadata: dict | None = None, state_source=None) -> list[str]:
    """Record up to ``config.num_episodes`` episodes; returns the keys written."""
    keys = []
    meta = {"source": "koch-v1.1 teleop", **(metadata or {})}
    with EpisodeStore(config.store_path, "a", metadata=meta):
        pass  # create the file (and fail on a bad path) before the operator starts
    for _ in range(config.num_episodes):
        ep = record_episode(teleop, operator, config, on_tick, state_source)
        if ep is None:
            break
        # open per episode: the file is closed (consistent on disk) while the next episode is recorded
        with EpisodeStore(config.store_path, "a") as store:
            key = next_key(store, config)
            store.append(key, ep)
        keys.append(key)
        log.info("wrote %s (%d steps, %s)", key, ep.length, ep.outcome)
    return keys
