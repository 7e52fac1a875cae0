"""Which runs a population holds: one RunSpec per run (task x seed x method)."""

from __future__ import annotations

import dataclasses
from typing import Literal, Sequence

from rewind_jax.rl.online.config import REWARD_SOURCES, OnlineConfig


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One online run of a population. The population's OnlineConfig gives everything else (env steps,
    warm start, envs per run, evaluation, ...); ``task``, ``seed``, ``reward_source`` and ``instruction``
    replace its fields for this run."""

    task: str
    """Unseen MetaWorld task the run learns."""
    seed: int = 0
    """PRNG seed (actions, updates) and train variation offset, as OnlineConfig.seed."""
    reward_source: Literal["rewind", "sparse", "env"] = "rewind"
    """'rewind' (ReWiND: learned progress + success bonus), 'sparse' (the Sparse baseline: the bonus
    alone; the reward model labels none of its episodes) or 'env' (the env's dense reward, an oracle)."""
    offline_ckpt: str | None = None
    """Offline (IQL) run folder that starts this run's SAC; None = the population's default (e.g. the
    sparse-label pre-training for Sparse runs, the ReWiND-label one for ReWiND runs)."""
    method: str | None = None
    """Name of the run's method in its folder and metrics (None = reward_source)."""
    instruction: str | None = None
    """Instruction z_new; None = the task's canonical one."""

    def __post_init__(self):
        if self.reward_source not in REWARD_SOURCES:
            raise ValueError(f"RunSpec.reward_source: found {self.reward_source!r}, expected one of "
                             f"{REWARD_SOURCES}")
        if int(self.seed) < 0:
            raise ValueError(f"RunSpec.seed: found {self.seed}, expected >= 0")
        if self.method is not None and (not self.method or "/" in self.method):
            raise ValueError(f"RunSpec.method: found {self.method!r}, expected a non-empty name without '/'")

    @property
    def method_name(self) -> str:
        return self.method or self.reward_source

    @property
    def name(self) -> str:
        """The run's folder inside the population folder: <method>/<task>/seed<k>."""
        return f"{self.method_name}/{self.task}/seed{int(self.seed)}"


def check_runs(runs: Sequence[RunSpec]) -> list[RunSpec]:
    """The runs as a list; raises on an empty population or two runs with the same name."""
    runs = list(runs)
    if not runs:
        raise ValueError("population: expected at least one RunSpec")
    bad = [r for r in runs if not isinstance(r, RunSpec)]
    if bad:
        raise ValueError(f"population: expected RunSpec entries, found {bad[:3]}")
    names = [r.name for r in runs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"population: runs {dup} appear more than once (task, seed and method name a run)")
    return runs


def check_online_config(cfg: OnlineConfig) -> None:
    """Refuse the single-run options the population does not implement (yet), naming the field."""
    unsupported = [
        ("action_chunk", cfg.action_chunk == 1, "1 (action chunks: one run at a time with train_online)"),
        ("offline_ratio", cfg.offline_ratio == 0.0, "0 (the paper: no offline data during online RL)"),
        ("batch_mix", cfg.batch_mix == "uniform", "'uniform'"),
        ("reward_frame", cfg.reward_frame == "next", "'next' (the paper's 'current': one run at a time with "
         "train_online)"),
    ]
    for name, ok, want in unsupported:
        if not ok:
            raise ValueError(f"population OnlineConfig.{name}: found {getattr(cfg, name)!r}, expected {want}")
