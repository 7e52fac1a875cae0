"""Run folders and orbax checkpoints that describe themselves.

Layout of a run folder::

    <run>/config.json             the full config of the run (written atomically)
    <run>/checkpoints/last/<step> newest state (orbax; only the latest is kept)
    <run>/checkpoints/best/<step> state with the best held-out metric (optional)
    <run>/metrics.jsonl           one JSON object per logged step

Orbax writes each checkpoint into a temporary folder and renames it when complete, so a killed save
never replaces a good checkpoint. Restores go through a target pytree built on the current devices,
so a checkpoint saved on a GPU restores on a CPU.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from rewind_jax import files


class CheckpointError(ValueError):
    """A run folder or checkpoint that cannot be used as asked; the message says why."""


def write_json_atomic(path: str, obj: Any) -> None:
    """A run's JSON (config, best.json): sorted keys, dataclasses and arrays made plain."""
    files.write_json_atomic(path, obj, default=_json_default)


def _json_default(o):
    if dataclasses.is_dataclass(o):
        return dataclasses.asdict(o)
    if isinstance(o, (np.generic,)):
        return o.item()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def config_to_json(cfg) -> dict:
    """A dataclass config as a JSON-able dict (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=_json_default))


def read_config(run_dir: str) -> dict:
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise CheckpointError(f"{path}: no config.json — is {run_dir!r} a rewind-jax run folder?")
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}: not valid JSON ({e})") from e


# Config fields added after run folders were already being written, with the behaviour a folder saved
# before the field existed has. When a saved config.json lacks one of these fields it reads as this value,
# so an older folder resumes under the new code whenever the new run asks for the same behaviour (and the
# message names the flag to pass when it does not). Add a field here when adding it to a config.
LEGACY_VALUES: dict[str, Any] = {
    "val_holdout": 0,  # reward: no validation split before (best was chosen on --data.eval)
    "val": None,  # data: no --data.val before
    "frame_dtype": "auto",  # data: a store's frames kept their stored dtype (float16 in stores of that time)
    "compute_dtype": "float32",  # IQL / SAC
    "fused_optimizer": False,  # IQL / SAC: per-leaf Adam before
    "scan_unroll": 1,  # IQL
    "merged_passes": "none",  # IQL: separate actor / critic / target passes before
    "instruction_store": None,  # online
    "action_chunk": 1,  # online, labelling
    "reward_frame": "next",  # offline labelling, online: action t got the progress after it before
    "chunk_return": "discounted",  # online, labelling: chunk rewards were discounted sums before
    "chunk_execution": "open_loop",
    "chunk_ensemble_m": 0.01,
    "batch_mix": "uniform",
    "batch_mix_fractions": [0.5, 0.25, 0.25],
    "decay_steps": None,  # reward: the cosine decay spanned the run's own length
    "loss_weighting": "mean",  # reward
    "task_weighting": "trajectory",  # reward sampler: every trajectory equally likely before
    "init": "flax",  # reward model: flax's default initialisers before (RewardModelConfig.init)
    "dropout_rng": "threefry",  # reward: threefry masks before
    "prior_log_std_min": None,  # SAC / chunked SAC KL option: no floor before
    "reward_source": "rewind",  # offline labelling (online configs always had the field)
    "check_success_bonus": False,  # online: the bonus was not checked against the offline labels' before
}

_MISSING = "<missing>"


def diff_configs(a: dict, b: dict, prefix: str = "", legacy: dict | None = None) -> list[str]:
    """Dotted field names whose values differ between two config dicts (``a`` the saved one).

    A field missing from ``a`` whose name is in ``legacy`` (default LEGACY_VALUES) reads as its legacy
    value there."""
    legacy = LEGACY_VALUES if legacy is None else legacy
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k, _MISSING), b.get(k, _MISSING)
        if va is _MISSING and k in legacy and not isinstance(vb, dict):
            if legacy[k] != vb:
                out.append(f"{prefix}{k}: {legacy[k]!r} (saved before the field existed) != {vb!r}")
            continue
        if isinstance(va, dict) and isinstance(vb, dict):
            out += diff_configs(va, vb, f"{prefix}{k}.", legacy)
        elif va != vb:
            out.append(f"{prefix}{k}: {va!r} != {vb!r}")
    return out


def config_from_json(cls, saved: dict, where: str):
    """``cls(**saved)`` for a config section read from a run folder's config.json. Fields the saved dict
    lacks take their LEGACY_VALUES (the behaviour the folder was made with) when listed there, else the
    current default; fields ``cls`` does not have are refused with a message naming them."""
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(saved) - set(names))
    if unknown:
        raise CheckpointError(f"{where}: {unknown} are not fields of {cls.__name__} "
                              f"(written by another version of rewind-jax?)")
    kw = dict(saved)
    for name in names:
        if name not in kw and name in LEGACY_VALUES:
            v = LEGACY_VALUES[name]
            kw[name] = tuple(v) if isinstance(v, list) else v
    return cls(**kw)


def refuse_existing_run(run_dir: str, resume: bool, hint: str = "pass --resume or choose another --out") -> None:
    """Raise unless ``run_dir`` holds no last checkpoint or the run resumes (``hint``: what the user can do)."""
    last = os.path.join(run_dir, "checkpoints", "last")
    if not resume and os.path.isdir(last) and os.listdir(last):
        raise CheckpointError(f"{run_dir}: already holds checkpoints; {hint}")


class RunCheckpoints:
    """The 'last' and 'best' orbax checkpoints of one run folder.

    state trees may hold jax/numpy arrays and Python scalars. ``config`` is the run's config dict:
    written on first use, and compared on later opens of the same folder (fields listed in
    ``ignore_on_resume``, e.g. step counts and output paths, may differ).
    """

    def __init__(self, run_dir: str, config: dict | None = None,
                 ignore_on_resume: tuple[str, ...] = ()):
        self.run_dir = os.path.abspath(run_dir)
        root = os.path.join(self.run_dir, "checkpoints")
        os.makedirs(root, exist_ok=True)
        if config is not None:
            cfg_path = os.path.join(self.run_dir, "config.json")
            if os.path.exists(cfg_path):
                old = read_config(self.run_dir)
                diffs = [d for d in diff_configs(old, config)
                         if not any(d.startswith(p) for p in ignore_on_resume)]
                if diffs:
                    raise CheckpointError(
                        f"{cfg_path}: this run folder was made with another config; differing fields: "
                        + "; ".join(diffs[:10]) + (" ..." if len(diffs) > 10 else "")
                        + ". Use a new --out folder or the same config.")
            write_json_atomic(cfg_path, config)
        opts = dict(create=True, enable_async_checkpointing=False, max_to_keep=1)
        self._last = ocp.CheckpointManager(os.path.join(root, "last"),
                                           options=ocp.CheckpointManagerOptions(**opts))
        self._best = ocp.CheckpointManager(os.path.join(root, "best"),
                                           options=ocp.CheckpointManagerOptions(**opts))
        self._best_value = self._read_best_value()

    # -- saving -----------------------------------------------------------------------------------
    def save_last(self, step: int, state) -> None:
        self._last.save(step, args=ocp.args.StandardSave(_to_host(state)), force=True)
        self._last.wait_until_finished()

    def maybe_save_best(self, step: int, state, value: float, mode: str = "max") -> bool:
        """Save as 'best' when ``value`` beats the best so far; returns whether it did."""
        if not np.isfinite(value):
            return False
        better = (self._best_value is None or
                  (value > self._best_value if mode == "max" else value < self._best_value))
        if not better:
            return False
        self._best.save(step, args=ocp.args.StandardSave(_to_host(state)), force=True)
        self._best.wait_until_finished()
        self._best_value = float(value)
        write_json_atomic(os.path.join(self.run_dir, "checkpoints", "best.json"),
                          {"step": int(step), "value": float(value), "mode": mode})
        return True

    def _read_best_value(self):
        p = os.path.join(self.run_dir, "checkpoints", "best.json")
        if os.path.exists(p) and self._best.latest_step() is not None:
            with open(p) as f:
                return json.load(f)["value"]
        return None

    # -- restoring --------------------------------------------------------------------------------
    def latest_step(self, which: str = "last") -> int | None:
        return self._manager(which).latest_step()

    def restore(self, target, which: str = "last", step: int | None = None):
        """Restore into the structure, dtypes and devices of ``target``."""
        m = self._manager(which)
        step = m.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"{self.run_dir}: no '{which}' checkpoint to restore")
        abstract = jax.tree_util.tree_map(_abstract, target)
        try:
            return m.restore(step, args=ocp.args.StandardRestore(abstract))
        except (ValueError, KeyError, TypeError) as e:
            raise CheckpointError(
                f"{self.run_dir}: checkpoint '{which}' step {step} does not match the expected state "
                f"(another model config or phase?): {e}") from e

    def _manager(self, which: str):
        if which not in ("last", "best"):
            raise ValueError(f"checkpoint must be 'last' or 'best', got {which!r}")
        return self._last if which == "last" else self._best

    def close(self) -> None:
        self._last.close()
        self._best.close()


def _to_host(tree):
    """Fetch to host numpy so the saved tree carries no device placement."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x) if hasattr(x, "shape") else x, tree)


def _abstract(x):
    if hasattr(x, "shape") and hasattr(x, "dtype"):
        sharding = getattr(x, "sharding", None)
        if sharding is None:
            sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)
    return x
