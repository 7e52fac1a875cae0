"""Figures people can read: reward curves, confusion heatmaps, learning curves (matplotlib Agg).

Every function writes a PNG when given `path` and returns the path; they never call plt.show().
"""

from __future__ import annotations

import math
import os
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

OUTCOME_COLORS = {"failure": "tab:red", "near-success": "tab:orange", "success": "tab:green",
                  "demo": "tab:blue"}


def _save(fig, path: str | os.PathLike, dpi: int) -> str:
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def draw_reward_curve(ax, rewards, success_step: int | None = None, title: str | None = None,
                      color: str = "tab:blue", ylim: tuple[float, float] | None = (0.0, 1.0)) -> None:
    """Draw reward vs step on an existing axis; a success step (index into rewards) gets a star."""
    r = np.asarray(rewards, dtype=np.float64).reshape(-1)
    steps = np.arange(r.size)
    ax.plot(steps, r, color=color, lw=1.5)
    if success_step is not None and 0 <= success_step < r.size:
        ax.axvline(success_step, color="tab:green", ls="--", lw=1)
        ax.plot([success_step], [r[success_step]], marker="*", ms=12, color="tab:green", label="success")
    if ylim is not None:
        lo, hi = ylim
        if r.size:  # widen for rewards outside [0, 1] (e.g. with a success bonus)
            lo, hi = min(lo, float(r.min())), max(hi, float(r.max()))
        ax.set_ylim(lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo))
    ax.set_xlim(0, max(r.size - 1, 1))
    ax.set_xlabel("step")
    ax.set_ylabel("reward")
    if title:
        ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)


def plot_reward_curve(rewards, path, success_step: int | None = None, title: str | None = None,
                      size_px: tuple[int, int] = (640, 400), dpi: int = 100) -> str:
    """One episode's reward vs step, success marked. Writes a PNG of exactly size_px (w, h)."""
    fig, ax = plt.subplots(figsize=(size_px[0] / dpi, size_px[1] / dpi), dpi=dpi)
    draw_reward_curve(ax, rewards, success_step=success_step, title=title)
    fig.tight_layout()
    return _save(fig, path, dpi)


def plot_reward_grid(episodes: Sequence[Mapping], path, ncols: int = 5, panel_px: tuple[int, int] = (300, 220),
                     dpi: int = 100, title: str | None = None) -> str:
    """A grid of reward curves, one panel per episode.

    Args:
      episodes: dicts with "rewards" (T,) and optionally "title", "success_step", "outcome"
        (the outcome picks the colour: failure red, near-success orange, success green, demo blue).
      ncols: panels per row. panel_px: (w, h) pixels per panel.
    """
    if not episodes:
        raise ValueError("plot_reward_grid: expected at least one episode, found none")
    ncols = max(1, min(ncols, len(episodes)))
    nrows = math.ceil(len(episodes) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(ncols * panel_px[0] / dpi, nrows * panel_px[1] / dpi),
                             dpi=dpi, squeeze=False)
    for i, ax in enumerate(axes.flat):
        if i >= len(episodes):
            ax.axis("off")
            continue
        ep = episodes[i]
        draw_reward_curve(ax, ep["rewards"], success_step=ep.get("success_step"), title=ep.get("title"),
                          color=OUTCOME_COLORS.get(ep.get("outcome", "demo"), "tab:blue"))
        ax.set_xlabel("")
        ax.set_ylabel("")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path, dpi)


def plot_confusion_matrix(matrix, row_labels: Sequence[str], col_labels: Sequence[str] | None = None, path=None,
                          title: str = "reward of (video, instruction)", annotate: bool | None = None,
                          dpi: int = 100) -> str:
    """Labelled heatmap: rows = task videos, columns = task instructions, colour = mean final reward.

    Values are shown unnormalised (colour range [min(0, min), max(1, max)]) so models are comparable;
    cells are annotated with 2 decimals when the matrix is small enough to read (<= 20 x 20).
    """
    m = np.asarray(matrix, dtype=np.float64)
    col_labels = list(row_labels if col_labels is None else col_labels)
    if m.ndim != 2 or m.shape != (len(row_labels), len(col_labels)):
        raise ValueError(f"plot_confusion_matrix: matrix shape {m.shape} does not match "
                         f"{len(row_labels)} row and {len(col_labels)} column labels")
    if path is None:
        raise ValueError("plot_confusion_matrix: path is required")
    n = max(m.shape)
    annotate = n <= 20 if annotate is None else annotate
    side = max(4.0, 0.45 * n + 2.5)
    fig, ax = plt.subplots(figsize=(side + 1.0, side), dpi=dpi)
    vmin, vmax = min(0.0, float(m.min())), max(1.0, float(m.max()))
    im = ax.imshow(m, cmap="Blues", vmin=vmin, vmax=vmax, interpolation="nearest")
    ax.set_xticks(range(m.shape[1]), labels=col_labels, rotation=60, ha="right", fontsize=8)
    ax.set_yticks(range(m.shape[0]), labels=list(row_labels), fontsize=8)
    ax.set_xlabel("instruction")
    ax.set_ylabel("video")
    ax.set_title(title, fontsize=10)
    if annotate:
        mid = (vmin + vmax) / 2
        for i in range(m.shape[0]):
            for j in range(m.shape[1]):
                ax.text(j, i, f"{m[i, j]:.2f}", ha="center", va="center", fontsize=6,
                        color="white" if m[i, j] > mid else "black")
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    fig.tight_layout()
    return _save(fig, path, dpi)


def plot_learning_curves(curves: Mapping, path, dpi: int = 100, ncols: int = 3) -> str:
    """Success rate vs environment steps: one panel per task (mean over seeds, +- std shaded) and a
    last panel with the IQM across tasks x seeds and its 95% stratified-bootstrap CI.

    Args:
      curves: the dict from `curves.learning_curves` / `curves.compute_learning_curves`:
        {"per_task": {task: {"steps", "mean", "std", "n_seeds"}}, "aggregate": {"steps", "iqm",
        "ci_low", "ci_high"}}.
    """
    per_task = curves.get("per_task", {})
    agg = curves.get("aggregate")
    n_panels = len(per_task) + (1 if agg and agg.get("steps") else 0)
    if n_panels == 0:
        raise ValueError("plot_learning_curves: no task curves and no aggregate to plot")
    ncols = max(1, min(ncols, n_panels))
    nrows = math.ceil(n_panels / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4 * ncols, 3 * nrows), dpi=dpi, squeeze=False)
    flat = list(axes.flat)
    for ax, (task, c) in zip(flat, per_task.items()):
        s, mu, sd = (np.asarray(c[k], dtype=np.float64) for k in ("steps", "mean", "std"))
        ax.plot(s, mu, color="tab:blue")
        ax.fill_between(s, mu - sd, mu + sd, color="tab:blue", alpha=0.25)
        ax.set_title(f"{task} (n={c.get('n_seeds', '?')})", fontsize=9)
    if agg and agg.get("steps"):
        ax = flat[len(per_task)]
        s = np.asarray(agg["steps"], dtype=np.float64)
        ax.plot(s, agg["iqm"], color="black")
        ax.fill_between(s, agg["ci_low"], agg["ci_high"], color="gray", alpha=0.3)
        ax.set_title(f"IQM and 95% CI ({agg.get('n_tasks', '?')} tasks x seeds)", fontsize=9)
    for i, ax in enumerate(flat):
        if i >= n_panels:
            ax.axis("off")
            continue
        ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel("env steps")
        ax.set_ylabel("success rate")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path, dpi)
