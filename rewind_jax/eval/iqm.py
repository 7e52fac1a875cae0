"""Interquartile mean and its stratified-bootstrap confidence interval (rliable's protocol).

Following Agarwal et al. 2021 ("Deep RL at the edge of the statistical precipice", the `rliable`
package), with numpy only:

- IQM = scipy.stats.trim_mean(all_scores, 0.25): drop the lowest and highest 25% of the pooled
  task x seed scores (int(0.25 * n) from each end) and average the rest.
- Stratified bootstrap: each replicate resamples, *within every task independently*, that task's
  seeds with replacement (tasks are the strata; every task keeps its number of runs), pools them,
  and recomputes the statistic. The CI is the percentile interval of the replicates
  (np.percentile, linear interpolation), as rliable's default `percentile` method.

Scores are given per task: a (n_seeds, n_tasks) array (rliable's layout) or a list of 1-D arrays,
one per task, which may have different numbers of seeds. A rectangular list of Python lists is refused
(it would mean tasks x seeds here and seeds x tasks in rliable).
An outside check against rliable 1.2.0 (50,000 replicates, stratified, percentile) found the same point
estimates to float rounding and CI endpoints within Monte Carlo noise, ragged seed counts included.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
from scipy.stats import trim_mean


def _per_task(scores) -> list[np.ndarray]:
    if isinstance(scores, np.ndarray) or (isinstance(scores, (list, tuple)) and scores
                                          and np.isscalar(scores[0])):
        a = np.asarray(scores, dtype=np.float64)
        if a.ndim == 1:
            a = a[:, None]  # one task
        if a.ndim != 2:
            raise ValueError(f"scores: expected (n_seeds, n_tasks) or a list of per-task arrays, found shape {a.shape}")
        tasks = [a[:, j] for j in range(a.shape[1])]
    else:
        rows = [s for s in scores if isinstance(s, (list, tuple))]
        if len(rows) == len(scores) > 1 and len({len(r) for r in rows}) == 1:
            # a rectangular list of lists reads as rows of tasks here but as rows of seeds in rliable's
            # (n_seeds, n_tasks) layout: the two give other CIs, so neither is guessed
            raise ValueError(f"scores: a {len(rows)} x {len(rows[0])} list of lists is ambiguous; pass "
                             "np.asarray(scores) for the (n_seeds, n_tasks) layout, or one 1-D numpy array "
                             "per task")
        tasks = [np.asarray(s, dtype=np.float64).reshape(-1) for s in scores]
    if not tasks or any(t.size == 0 for t in tasks):
        raise ValueError("scores: expected at least one task with at least one seed, found an empty task")
    for j, t in enumerate(tasks):
        if not np.all(np.isfinite(t)):
            raise ValueError(f"scores: task {j} has nan/inf scores {t}")
    return tasks


def iqm(scores) -> float:
    """Interquartile mean of all scores pooled over tasks and seeds (scipy trim_mean, 25%).

    Args:
      scores: (n_seeds, n_tasks) array, a 1-D array, or a list of per-task 1-D arrays.
    """
    return float(trim_mean(np.concatenate(_per_task(scores)), 0.25))


def _iqm_rows(x: np.ndarray) -> np.ndarray:
    return trim_mean(x, 0.25, axis=1)


def stratified_bootstrap(
    scores,
    seed: int,
    reps: int = 2000,
    statistic: Callable[[np.ndarray], np.ndarray] = _iqm_rows,
) -> np.ndarray:
    """Bootstrap distribution of `statistic`, resampling seeds within each task.

    Args:
      scores: (n_seeds, n_tasks) array or list of per-task 1-D arrays.
      seed: numpy Generator seed (explicit; no global RNG).
      reps: number of bootstrap replicates.
      statistic: maps a (reps, n_total) array of pooled resampled scores to (reps,) values.
    Returns:
      (reps,) float64 replicate values.
    """
    if reps < 1:
        raise ValueError(f"reps: expected a positive number of bootstrap replicates, found {reps}")
    tasks = _per_task(scores)
    rng = np.random.default_rng(seed)
    pooled = np.concatenate(
        [t[rng.integers(0, t.size, size=(reps, t.size))] for t in tasks], axis=1
    )
    return np.asarray(statistic(pooled), dtype=np.float64)


def iqm_ci(scores, seed: int = 0, reps: int = 2000, confidence: float = 0.95) -> dict:
    """IQM with a stratified-bootstrap percentile confidence interval.

    Args:
      scores: (n_seeds, n_tasks) array or list of per-task 1-D arrays (e.g. success rates in [0, 1]).
      seed: bootstrap RNG seed. reps: replicates (rliable uses 50,000; 2,000 is enough for plots).
      confidence: interval mass, e.g. 0.95 -> percentiles 2.5 and 97.5.
    Returns:
      {"iqm", "ci_low", "ci_high", "n_tasks", "n_runs"}.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence: expected a value in (0, 1), found {confidence}")
    tasks = _per_task(scores)
    boot = stratified_bootstrap(tasks, seed=seed, reps=reps)
    alpha = 100.0 * (1.0 - confidence) / 2.0
    lo, hi = np.percentile(boot, [alpha, 100.0 - alpha])
    return {
        "iqm": iqm(tasks),
        "ci_low": float(lo),
        "ci_high": float(hi),
        "n_tasks": len(tasks),
        "n_runs": int(sum(t.size for t in tasks)),
    }


def mean_and_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and population std (ddof=0) of a non-empty list, as floats."""
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        raise ValueError("mean_and_std: expected at least one value")
    return float(a.mean()), float(a.std())
