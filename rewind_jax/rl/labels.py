"""Offline RL transitions from labelled demos (REFERENCE §6): ``label_store`` and the transitions file.

For a trajectory of T+1 frames (T actions) and an instruction z, the reward of action t is the
progress after it, R(o_0..o_{t+1}, z) (the release's choice), plus the success bonus on the last action
of a successful trajectory, which is also the terminal transition (the rule: reward/labeling.py
``action_rewards``, shared with the online phase). ``LabelConfig.reward_source='sparse'`` (the paper's
Sparse and Pre-train baselines) keeps the bonus alone: the reward model is not called. Every training
instruction of the task labels its own copy of the trajectory, so the transition count is
sum_k T_k * n_instructions(task_k).

With ``LabelConfig.action_chunk`` H > 1 the transitions are chunk-level (rl/chunking.chunk_transitions):
one per step t, actions a_t..a_{t+H-1} flattened (padded past the end by repeating the last action),
reward sum_k gamma^k r_{t+k}, next_obs at t+H (or the episode end), and a 'discounts' column gamma^h
(``LabelConfig.chunk_return='release'``: the release's undiscounted chunk sums and discount gamma).

The policy observation is ``[instruction (E) | frame embedding (D) | proprio (P)]``; the release meant
this layout, but a slicing bug dropped the proprio and half the image embedding.

Transitions file (``transitions.h5``, format ``rewind-transitions`` v1): one dataset per array and an
``info`` JSON attribute that records how the labels were made (``success_bonus``, ``reward_source``,
``action_chunk``, ``chunk_gamma``, ``chunk_return``, the store metadata, the reward checkpoint). What reads the labels
checks them against its own config: ``check_transition_chunks`` (chunk length and discount) and
``check_success_bonus`` (the online phase's bonus against the labels'). The Koch recipe's chunked demos use
the same file in their chunk-rows form (``CHUNK_ROW_KEYS``: ``step_actions`` + ``chunk_rows`` for ``actions``).
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Literal

import h5py
import jax.numpy as jnp
import numpy as np

from rewind_jax.data.store import TrajectoryStore
from rewind_jax.files import atomic_path
from rewind_jax.reward.handle import RewardModel
from rewind_jax.reward.labeling import REWARD_FRAMES, action_rewards
from rewind_jax.rl import networks as nets
from rewind_jax.rl.chunking import CHUNK_RETURNS, chunk_transitions

LABEL_SOURCES = ("rewind", "sparse")
FORMAT = "rewind-transitions"
VERSION = 1
KEYS = ("obs", "actions", "rewards", "next_obs", "dones")
CHUNK_ROW_KEYS = ("obs", "step_actions", "chunk_rows", "rewards", "next_obs", "dones")
"""The fields of the chunk-rows form (rl/chunked_iql.chunk_dataset, the Koch recipe): per-step actions and
each row's chunk as H row indices into them, in place of ``actions``."""


@dataclasses.dataclass(frozen=True)
class LabelConfig:
    """How demos become offline transitions."""

    success_bonus: float = 200.0
    """Added to the reward of a successful trajectory's last action (paper: 200 MetaWorld, 125 real, for
    ReWiND and all baselines; release: 64). Recorded in transitions.h5; the online phase checks its own
    --online.success-bonus against it."""
    reward_source: Literal["rewind", "sparse"] = "rewind"
    """'rewind': progress R(o_0..o_t+1, z) + the success bonus; 'sparse': the success bonus alone on the
    last action of each successful demo, 0 elsewhere (the paper's Sparse / Pre-train baselines; no
    reward model needed)."""
    reward_frame: Literal["next", "current"] = "next"
    """Which prefix rewards action t: 'next' = R(o_0..o_{t+1}, z), the progress after it (the release);
    'current' = R(o_0..o_t, z), the progress at the frame it is taken from (the paper's r_t = R(o_1:t, z)).
    Recorded in transitions.h5; the online phase's --online.reward-frame is its own setting."""
    all_instructions: bool = True
    """Label each trajectory once per training instruction of its task (release); False = canonical only."""
    chunk: int = 256
    """Clips per reward-model call inside the compiled labelling."""
    action_chunk: int = 1
    """H: actions per transition. 1 = single actions; H > 1 = chunk-level transitions (the release used
    10): actions a_t..a_{t+H-1} flattened (H * A; past the episode end the last action is repeated),
    reward = sum_k gamma^k r_{t+k} over the chunk's real steps, next_obs = o_{t+H} (or the last frame),
    discount gamma^h for the h real steps. The online phase must use the same --online.action-chunk."""
    chunk_return: Literal["discounted", "release"] = "discounted"
    """With action_chunk > 1, a chunk's reward and discount: 'discounted' = sum_k gamma^k r_{t+k} over its
    real steps, discount gamma^h (the chunk's own return); 'release' = the release's chunked buffers: the
    undiscounted sum of all H entries (past the episode end the last real step's reward, without the bonus,
    repeated), the success bonus once, and discount gamma (its offline IQL bootstraps with gamma whatever
    the chunk). Recorded in transitions.h5; the online phase's --online.chunk-return must match."""

    def __post_init__(self):
        nets.check_config(self, [
            ("action_chunk", int(self.action_chunk) >= 1, ">= 1"),
            ("reward_frame", self.reward_frame in REWARD_FRAMES, f"one of {REWARD_FRAMES}"),
            ("chunk_return", self.chunk_return in CHUNK_RETURNS, f"one of {CHUNK_RETURNS}"),
            ("reward_source", self.reward_source in LABEL_SOURCES, f"one of {LABEL_SOURCES}"),
        ])


def policy_observation(text: np.ndarray, frames: np.ndarray, proprio: np.ndarray | None) -> np.ndarray:
    """(T, E + D + P) = [instruction | frame embedding | proprio], text (E,), frames (T, D), proprio (T, P)."""
    parts = [np.broadcast_to(text, (len(frames), text.shape[-1])), frames]
    if proprio is not None:
        parts.append(proprio)
    return np.concatenate(parts, axis=1).astype(np.float32)


def label_store(reward: RewardModel | None, store: TrajectoryStore, cfg: LabelConfig = LabelConfig(),
                success: np.ndarray | None = None, gamma: float = 0.99) -> tuple[dict[str, np.ndarray], dict]:
    """Transitions of every (trajectory, instruction) pair, rewards from one batched compiled call.

    Needs ``store.actions`` (and uses ``store.proprio`` when present). With ``cfg.reward_source='sparse'``
    the rewards are the bonus alone and ``reward`` may be None (else a RewardModel: ``RewardModel.load`` of a
    run folder, or ``RewardModel.from_params`` on parameters in memory). ``success`` (K,) bool marks the
    trajectories that end in success (default: outcome "demo" or "success"). Returns (arrays, info):
    arrays obs (N, O), actions (N, A), rewards (N,), next_obs (N, O), dones (N,) float32, plus
    traj (N,) int32, instruction (N,) int32 row into store.instructions, t (N,) int32 step index.
    With ``cfg.action_chunk`` H > 1: actions (N, H * A) and discounts (N,) as well, made with ``gamma``
    (the RL discount; recorded in info as 'chunk_gamma'), one chunk per step, so N is unchanged.
    """
    if store.actions is None:
        raise ValueError("store has no 'actions': offline labelling needs demos with actions "
                         "(encode episode stores with rewind_jax.encoders.encode)")
    if success is None:
        success = np.array([o in ("demo", "success") for o in store.outcomes])
    success = np.asarray(success, bool)
    pairs = []  # (trajectory, instruction row)
    for k in range(store.num_trajectories):
        j = int(store.traj_task[k])
        n = int(store.instr_count[j]) if cfg.all_instructions else 1
        pairs += [(k, int(store.instr_start[j]) + i) for i in range(n)]
    traj = np.array([p[0] for p in pairs], np.int32)
    instr = np.array([p[1] for p in pairs], np.int32)
    frames, lengths = store.padded()
    # Pad the pair count to a multiple of 8 so nearby dataset sizes share a compiled shape.
    n_pairs = len(pairs)
    pad = (-n_pairs) % 8
    idx = np.concatenate([traj, np.zeros(pad, np.int32)])
    txt = store.instructions[np.concatenate([instr, np.zeros(pad, np.int32)])]
    if cfg.reward_source == "sparse":
        prefix = None
    else:
        if reward is None:
            raise ValueError("label_store: reward_source='rewind' needs the reward model (a RewardModel)")
        prefix = np.asarray(reward.device_prefix_rewards(jnp.asarray(frames[idx]), jnp.asarray(lengths[idx]),
                                                         jnp.asarray(txt), chunk=cfg.chunk))[:n_pairs]
    # reward of action t -> progress at frame t + 1 (or t), + the bonus on a successful trajectory's last action
    rewards = action_rewards(prefix, store.lengths[traj].astype(np.int64) - 1, success[traj], cfg.success_bonus,
                             horizon=frames.shape[1] - 1, reward_frame=cfg.reward_frame)
    H = int(cfg.action_chunk)
    out = {k: [] for k in KEYS + ("traj", "instruction", "t") + (("discounts",) if H > 1 else ())}
    for p, (k, i) in enumerate(pairs):
        T1 = int(store.lengths[k])  # frames = T + 1
        o = int(store.offsets[k])
        f = store.frames[o:o + T1].astype(np.float32)
        pr = None if store.proprio is None else store.proprio[o:o + T1]
        obs = policy_observation(store.instructions[i], f, pr)
        r = rewards[p, :T1 - 1]
        done = np.zeros(T1 - 1, np.float32)
        if success[k]:
            done[-1] = 1.0
        acts = store.actions[o:o + T1 - 1].astype(np.float32)
        if H > 1:
            ch = chunk_transitions(obs, acts, r, T1 - 1, bool(success[k]), H, gamma,
                                   chunk_return=cfg.chunk_return, bonus=cfg.success_bonus)
            if cfg.chunk_return == "release":  # the release's IQL bootstraps every chunk row with gamma
                ch["discounts"] = np.full_like(ch["discounts"], np.float32(gamma))
            for key in KEYS + ("discounts",):
                out[key].append(ch[key])
        else:
            out["obs"].append(obs[:-1])
            out["next_obs"].append(obs[1:])
            out["actions"].append(acts)
            out["rewards"].append(r)
            out["dones"].append(done)
        out["traj"].append(np.full(T1 - 1, k, np.int32))
        out["instruction"].append(np.full(T1 - 1, i, np.int32))
        out["t"].append(np.arange(T1 - 1, dtype=np.int32))
    arrays = {k: np.concatenate(v, 0) for k, v in out.items()}
    info = {"num_pairs": n_pairs, "num_transitions": int(len(arrays["rewards"])),
            "obs_layout": {"instruction": store.text_dim, "frame": store.frame_dim,
                           "proprio": 0 if store.proprio is None else int(store.proprio.shape[1])},
            "success_bonus": cfg.success_bonus, "reward_source": cfg.reward_source, "reward_frame": cfg.reward_frame,
            "store_metadata": store.metadata, "action_chunk": H}
    if H > 1:
        info["chunk_gamma"] = float(gamma)
        info["chunk_return"] = cfg.chunk_return
    return arrays, info


# -- the transitions file ------------------------------------------------------------------------------
def save_transitions(path: str, arrays: dict[str, np.ndarray], info: dict) -> None:
    """Write atomically; ``info`` (JSON) should say which reward checkpoint made the labels."""
    with atomic_path(path, ".h5") as tmp, h5py.File(tmp, "w") as f:
        f.attrs["format"] = FORMAT
        f.attrs["version"] = VERSION
        f.attrs["info"] = json.dumps(info, sort_keys=True, default=str)
        for k, v in arrays.items():
            f.create_dataset(k, data=v)


def _check_format(f, path: str) -> None:
    if f.attrs.get("format") != FORMAT:
        raise ValueError(f"{path}: attribute 'format' is {f.attrs.get('format')!r}, expected {FORMAT!r}")


def load_transitions(path: str) -> tuple[dict[str, np.ndarray], dict]:
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: labelled transitions not found")
    with h5py.File(path, "r") as f:
        _check_format(f, path)
        keys = CHUNK_ROW_KEYS if "chunk_rows" in f else KEYS
        missing = [k for k in keys if k not in f]
        if missing:
            raise ValueError(f"{path}: missing field(s) {missing}")
        arrays = {k: f[k][()] for k in f.keys()}
        info = json.loads(f.attrs["info"])
    n = len(arrays["rewards"])
    for k in keys:
        if arrays[k].shape[0] != n:
            raise ValueError(f"{path}: field '{k}' has {arrays[k].shape[0]} rows, expected {n}")
    return arrays, info


def read_transitions_info(path: str) -> dict:
    """The ``info`` of a transitions file (how its labels were made), without reading its arrays."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: labelled transitions not found")
    with h5py.File(path, "r") as f:
        _check_format(f, path)
        return json.loads(f.attrs.get("info", "{}"))


# -- checks where the labels are read --------------------------------------------------------------------
def check_transition_chunks(arrays: dict, info: dict, action_chunk: int, gamma: float, where: str,
                            chunk_return: str = "discounted", flag: str = "--offline.label.chunk-return") -> int:
    """Raise unless the labelled transitions were made with ``action_chunk`` (and, for chunks, with the
    discount ``gamma``, the ``chunk_return`` rule and a 'discounts' column); returns action_chunk. Files
    from before chunking count as action_chunk 1, files from before chunk_return as 'discounted'.
    ``flag`` names the setting that asked for ``chunk_return`` in the message."""
    made = int(info.get("action_chunk", 1))
    if made != int(action_chunk):
        raise ValueError(f"{where}: transitions were labelled with action_chunk={made}, but the config asks "
                         f"for action_chunk={action_chunk} (--offline.label.action-chunk); relabel into a new "
                         "--out or use the same chunk length")
    if made > 1:
        if "discounts" not in arrays:
            raise ValueError(f"{where}: action_chunk={made} transitions have no 'discounts' column")
        g = info.get("chunk_gamma")
        if g is None or abs(float(g) - float(gamma)) > 1e-9:
            raise ValueError(f"{where}: chunk rewards were discounted with gamma={g}, but the RL gamma is "
                             f"{gamma}; relabel with the same gamma")
        rule = info.get("chunk_return", "discounted")
        if rule != chunk_return:
            raise ValueError(f"{where}: chunk rewards were made with chunk_return={rule!r}, but {flag} is "
                             f"{chunk_return!r}; relabel into a new --out or use the same rule")
    return made


def check_success_bonus(info: dict, bonus: float, where: str, *, labelled_by: str = "offline.label.success_bonus",
                        field: str = "OnlineConfig.success_bonus", flag: str = "--online.success-bonus",
                        opt_out: str | None = "--online.no-check-success-bonus "
                                              "(OnlineConfig.check_success_bonus=False)") -> None:
    """Raise unless labels made with ``info`` (a transitions file's info) used the success ``bonus`` the
    online phase adds. Files that record no bonus are not checked. The message names the recipe's fields:
    ``labelled_by`` (the field the labels were made with), ``field`` / ``flag`` (the bonus being checked)
    and ``opt_out`` (the flag that skips the check; None: the recipe has none)."""
    made = info.get("success_bonus")
    if made is not None and float(made) != float(bonus):
        skip = f", or pass {opt_out} to use another bonus on purpose" if opt_out else ""
        raise ValueError(f"{where}: the offline labels were made with success_bonus={float(made)} "
                         f"({labelled_by}), but {field} is {float(bonus)} "
                         f"({flag}); pass {flag} {float(made)}, relabel the offline "
                         f"run with the same bonus{skip}")
