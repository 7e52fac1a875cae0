"""Metrics logging: JSONL always; W&B or TensorBoard only when installed and asked for."""

from __future__ import annotations

import json
import os
import sys


class MetricsLogger:
    """Appends one JSON object per call to ``<run>/metrics.jsonl``.

    On resume, lines logged after the restored step are dropped first, so a resumed run's log reads
    as if it had never stopped. ``backend`` is "none", "wandb" or "tensorboard".
    In a multi-process run only process 0 writes (``primary`` defaults to that); the others' calls do
    nothing, so the processes of one run never write the same file.
    """

    def __init__(self, run_dir: str, resume_step: int | None = None, backend: str = "none",
                 config: dict | None = None, primary: bool | None = None):
        self.primary = _is_process_zero() if primary is None else bool(primary)
        self.path = os.path.join(run_dir, "metrics.jsonl")
        self._backend = None
        if backend not in ("none", "wandb", "tensorboard"):
            raise ValueError(f"log backend must be 'none', 'wandb' or 'tensorboard', got {backend!r}")
        if not self.primary:
            return
        os.makedirs(run_dir, exist_ok=True)
        if resume_step is None:
            open(self.path, "w").close()
        elif os.path.exists(self.path):
            keep = []
            with open(self.path) as f:
                for line in f:
                    try:
                        rec = json.loads(line)
                    except json.JSONDecodeError:
                        break  # a line cut by the kill; everything after it is stale too
                    if rec.get("step", 0) <= resume_step:
                        keep.append(line if line.endswith("\n") else line + "\n")
            with open(self.path, "w") as f:
                f.writelines(keep)
        if backend == "wandb":
            try:
                import wandb
            except ImportError as e:
                raise RuntimeError("--log-backend wandb needs the 'wandb' package (pip install wandb)") from e
            self._backend = ("wandb", wandb.init(dir=run_dir, config=config, resume="allow"))
        elif backend == "tensorboard":
            try:
                from tensorboardX import SummaryWriter
            except ImportError as e:
                raise RuntimeError("--log-backend tensorboard needs 'tensorboardX' (pip install tensorboardX)") from e
            self._backend = ("tensorboard", SummaryWriter(run_dir))

    def log(self, step: int, metrics: dict, **extra) -> None:
        if not self.primary:
            return
        rec = {"step": int(step), **extra, **{k: float(v) for k, v in metrics.items()}}
        with open(self.path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        if self._backend is not None:
            kind, obj = self._backend
            if kind == "wandb":
                obj.log(metrics, step=step)
            else:
                for k, v in metrics.items():
                    obj.add_scalar(k, float(v), step)

    def close(self) -> None:
        if self._backend is not None:
            kind, obj = self._backend
            obj.finish() if kind == "wandb" else obj.close()


def _is_process_zero() -> bool:
    jax = sys.modules.get("jax")  # a process that never imported jax is not part of a jax.distributed run
    return jax is None or jax.process_index() == 0


def read_metrics(run_dir: str) -> list[dict]:
    path = os.path.join(run_dir, "metrics.jsonl")
    with open(path) as f:
        return [json.loads(l) for l in f if l.strip()]
