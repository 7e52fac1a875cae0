"""Learning curves from run folders: success rate vs env steps per task, IQM + 95% CI over tasks x seeds.

Each run folder holds `metrics.jsonl`, one JSON object per line. Lines of online evaluations look like
    {"phase": "online", "env_step": 20000, "eval/success": 0.4, "task": "window-close", "seed": 0}
other lines (training losses, other phases) are ignored.

Runs evaluate at their own steps, so each (task, seed) series is a step function: its value at step s
is its latest evaluation at or before s, defined only between its first and last evaluation (a run
that stopped early is never extrapolated). A task's curve (mean, std over seeds) is drawn where all
its seeds are defined; the IQM where every series is.
"""

from __future__ import annotations

import json
import os
from typing import Mapping, Sequence

import numpy as np

from rewind_jax.eval.iqm import iqm_ci

SCHEMA = "rewind-learning-curves/1"
SUCCESS_KEY = "eval/success"


def read_metrics_jsonl(path) -> list[dict]:
    """All JSON objects of a metrics.jsonl file (blank lines skipped). Raises with path:line on bad JSON."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: metrics.jsonl not found (expected one JSON object per line)")
    out = []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            line = line.strip()
            if not line:
                continue
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}:{n}: not a JSON object ({e.msg})") from e
            if not isinstance(obj, dict):
                raise ValueError(f"{path}:{n}: expected a JSON object, found {type(obj).__name__}")
            out.append(obj)
    return out


def collect_online_evals(run_dirs: Sequence, phase: str = "online") -> dict[tuple[str, int], list[tuple[int, float]]]:
    """{(task, seed): [(env_step, success), ...] sorted by step} from the runs' metrics.jsonl.

    A later line for the same (task, seed, env_step) overrides an earlier one (a resumed run).
    """
    series: dict[tuple[str, int], dict[int, float]] = {}
    for d in run_dirs:
        path = os.path.join(os.fspath(d), "metrics.jsonl")
        for n, obj in enumerate(read_metrics_jsonl(path), 1):
            if obj.get("phase") != phase or SUCCESS_KEY not in obj:
                continue
            missing = [k for k in ("env_step", "task", "seed") if k not in obj]
            if missing:
                raise ValueError(f"{path}: record {n} with '{SUCCESS_KEY}' lacks field(s) {missing}; "
                                 "expected env_step (int), task (str), seed (int)")
            s = float(obj[SUCCESS_KEY])
            if not (0.0 <= s <= 1.0):
                raise ValueError(f"{path}: record {n}: '{SUCCESS_KEY}' = {s}, expected a rate in [0, 1]")
            series.setdefault((str(obj["task"]), int(obj["seed"])), {})[int(obj["env_step"])] = s
    return {k: sorted(v.items()) for k, v in sorted(series.items())}


def _values_at(points: Sequence[tuple[int, float]], grid: np.ndarray) -> np.ndarray:
    """Step-function value at each grid step; nan outside [first step, last step]."""
    steps = np.array([p[0] for p in points])
    vals = np.array([p[1] for p in points], dtype=np.float64)
    j = np.searchsorted(steps, grid, side="right") - 1
    out = np.where(j >= 0, vals[np.clip(j, 0, None)], np.nan)
    out[grid > steps[-1]] = np.nan
    return out


def compute_learning_curves(
    evals: Mapping[tuple[str, int], Sequence[tuple[int, float]]],
    reps: int = 2000,
    seed: int = 0,
    confidence: float = 0.95,
) -> dict:
    """Per-task mean/std and IQM with stratified-bootstrap CI at every common step.

    Args:
      evals: {(task, seed): [(env_step, success rate), ...]} (see collect_online_evals).
      reps / seed / confidence: bootstrap settings (explicit seed; deterministic output).
    Returns:
      {"schema", "per_task": {task: {"steps", "mean", "std", "n_seeds", "seeds"}},
       "aggregate": {"steps", "iqm", "ci_low", "ci_high", "n_tasks", "n_runs"},
       "final": {"env_step", "iqm", "ci_low", "ci_high", "per_task_mean"} or None (no common step),
       "settings": {...}}.
    """
    evals = {k: list(v) for k, v in evals.items() if len(v)}
    if not evals:
        raise ValueError("learning curves: no online evaluations found (lines with phase 'online' and "
                         f"'{SUCCESS_KEY}')")
    grid = np.array(sorted({s for pts in evals.values() for s, _ in pts}), dtype=np.int64)
    tasks = sorted({t for t, _ in evals})
    vals = {k: _values_at(v, grid) for k, v in evals.items()}
    per_task = {}
    for t in tasks:
        keys = [k for k in evals if k[0] == t]
        mat = np.stack([vals[k] for k in keys])  # (n_seeds, n_steps)
        ok = ~np.isnan(mat).any(axis=0)
        per_task[t] = {
            "steps": grid[ok].tolist(),
            "mean": mat[:, ok].mean(axis=0).tolist(),
            "std": mat[:, ok].std(axis=0).tolist(),
            "n_seeds": len(keys),
            "seeds": [k[1] for k in keys],
        }
    all_ok = ~np.isnan(np.stack(list(vals.values()))).any(axis=0)
    agg = {"steps": [], "iqm": [], "ci_low": [], "ci_high": [], "n_tasks": len(tasks), "n_runs": len(evals)}
    final = None
    for i in np.nonzero(all_ok)[0]:
        scores = [np.array([vals[k][i] for k in evals if k[0] == t]) for t in tasks]
        est = iqm_ci(scores, seed=seed, reps=reps, confidence=confidence)
        agg["steps"].append(int(grid[i]))
        for key in ("iqm", "ci_low", "ci_high"):
            agg[key].append(est[key])
        final = {"env_step": int(grid[i]), "iqm": est["iqm"], "ci_low": est["ci_low"], "ci_high": est["ci_high"],
                 "per_task_mean": {t: float(s.mean()) for t, s in zip(tasks, scores)}}
    return {"schema": SCHEMA, "per_task": per_task, "aggregate": agg, "final": final,
            "settings": {"reps": reps, "seed": seed, "confidence": confidence}}


def learning_curves(run_dirs: Sequence, out_dir, reps: int = 2000, seed: int = 0,
                    confidence: float = 0.95) -> dict:
    """Read the runs, compute the curves, write out_dir/metrics.json and out_dir/learning_curves.png.

    Returns:
      the compute_learning_curves dict plus "runs" (the folders read) and "files" (paths written).
    """
    from rewind_jax.eval.plots import plot_learning_curves

    if not run_dirs:
        raise ValueError("learning_curves: expected at least one run folder")
    result = compute_learning_curves(collect_online_evals(run_dirs), reps=reps, seed=seed, confidence=confidence)
    result["runs"] = [os.fspath(d) for d in run_dirs]
    os.makedirs(out_dir, exist_ok=True)
    png = plot_learning_curves(result, os.path.join(out_dir, "learning_curves.png"))
    js = os.path.join(out_dir, "metrics.json")
    result["files"] = {"metrics": js, "figure": png}
    with open(js, "w") as f:
        json.dump(result, f, indent=2)
    return result


def format_curves_table(result: Mapping) -> str:
    """Short text summary: final success per task and the IQM with its CI."""
    fin = result.get("final")
    if not fin:
        return "no step at which every run has an evaluation"
    w = max([len(t) for t in fin["per_task_mean"]] + [4])
    lines = [f"success at env step {fin['env_step']}"]
    lines += [f"  {t:<{w}}  {v:.2f}" for t, v in fin["per_task_mean"].items()]
    lines.append(f"  {'IQM':<{w}}  {fin['iqm']:.2f}  [{fin['ci_low']:.2f}, {fin['ci_high']:.2f}] "
                 f"({result['aggregate']['n_runs']} runs)")
    return "\n".join(lines)
