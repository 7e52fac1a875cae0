"""All reward metrics of the paper's Table 1 for one reward function on trajectory stores.

A reward function is any callable
    reward_fn(frames (B, T, D) float32 zero-padded, lengths (B,) int32, text (B, E) float32) -> (B, T)
whose entry [b, t] is the reward of the prefix frames[b, :t+1] under text[b] (entries t >= length
are ignored). An optional final_fn(frames, lengths, text) -> (B,) gives reward_fn's entry at length - 1
alone; the confusion matrix's mismatched pairs then cost one clip each instead of a whole curve.
Every (trajectory, instruction) pair the metrics need is gathered first and evaluated in a few calls
of one fixed shape (chunk_size, T_pad, D), so a compiled reward_fn compiles once.

    metrics = evaluate_reward(reward_fn, demo_store, rollout_store)
    print(format_table(metrics))
    write_metrics(metrics, out_dir); write_figures(metrics, out_dir)

Numbers from a reward run say which checkpoint made them: ``reward_report`` puts
``rewind_jax.reward.handle.describe_reward_checkpoint``'s description beside the metrics, and
``format_table`` / ``write_figures`` take its one-line label (``checkpoint=``).
"""

from __future__ import annotations

import os
from typing import Callable, Mapping, Sequence

import numpy as np

from rewind_jax.eval import plots
from rewind_jax.files import write_json_atomic
from rewind_jax.reward import metrics as M

SCHEMA = "rewind-reward-metrics/1"
REPORT_SCHEMA = "rewind-reward-eval/1"
"""Schema of a report: {"schema", "checkpoint", "data", "splits": {split: metrics}, "reward_curves"}."""
RewardFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def batched_prefix_rewards(
    reward_fn: RewardFn,
    trajectories: Sequence[np.ndarray],
    traj_index,
    texts,
    chunk_size: int = 64,
    time_multiple: int = 16,
    final_only: bool = False,
) -> tuple[list[np.ndarray], int]:
    """Prefix rewards of many (trajectory, text) pairs in fixed-shape chunks.

    ``final_only``: ``reward_fn`` returns (B,) whole-trajectory rewards (a final_fn); each pair's entry is
    then a 1-element array holding it.

    Args:
      trajectories: list of (T_k, D) frame embeddings.
      traj_index: (P,) int, the trajectory of each pair.
      texts: (P, E) float32 text embedding of each pair.
      chunk_size: rows per call; the last chunk is padded (padding rows: zeros, length 1).
      time_multiple: T is padded to a multiple of this (one shape for all calls).
    Returns:
      ([P arrays (T_k,) float64 of prefix rewards], number of reward_fn calls).
    """
    idx = np.asarray(traj_index, dtype=np.int64).reshape(-1)
    txt = np.asarray(texts, dtype=np.float32)
    p = idx.shape[0]
    if txt.ndim != 2 or txt.shape[0] != p:
        raise ValueError(f"texts: expected ({p}, E) (one per pair), found shape {txt.shape}")
    if p == 0:
        return [], 0
    if chunk_size < 1 or time_multiple < 1:
        raise ValueError(f"chunk_size and time_multiple must be >= 1, found {chunk_size}, {time_multiple}")
    dims = {np.asarray(t).shape[1] for t in trajectories}
    if len(dims) != 1:
        raise ValueError(f"trajectories: expected one frame width, found {sorted(dims)}")
    d = dims.pop()
    lens = np.array([len(trajectories[k]) for k in idx], np.int32)
    t_pad = int(-(-int(lens.max()) // time_multiple) * time_multiple)
    b = min(chunk_size, int(-(-p // 8) * 8))  # small evals need not pad to a huge chunk
    out, calls = [None] * p, 0
    for s in range(0, p, b):
        rows = list(range(s, min(s + b, p)))
        frames = np.zeros((b, t_pad, d), np.float32)
        lengths = np.ones((b,), np.int32)
        text = np.zeros((b, txt.shape[1]), np.float32)
        for i, r in enumerate(rows):
            frames[i, :lens[r]] = trajectories[idx[r]]
            lengths[i] = lens[r]
            text[i] = txt[r]
        rew = np.asarray(reward_fn(frames, lengths, text))
        calls += 1
        want = (b,) if final_only else (b, t_pad)
        if rew.shape != want:
            raise ValueError(f"{'final_fn' if final_only else 'reward_fn'}: expected output shape {want}, "
                             f"found {rew.shape}")
        for i, r in enumerate(rows):
            out[r] = (rew[i:i + 1] if final_only else rew[i, :lens[r]]).astype(np.float64)
            if not np.all(np.isfinite(out[r])):
                raise ValueError(f"reward_fn: non-finite reward for pair {r} (trajectory {idx[r]})")
    return out, calls


def _store_trajectories(store) -> list[np.ndarray]:
    return [store.trajectory(k) for k in range(store.num_trajectories)]


PROTOCOLS = ("prefix", "release")


def release_clip(traj: np.ndarray, num_frames: int) -> np.ndarray:
    """The one clip the release's evaluation (utils.generate_rewind_data) feeds the model for a whole
    video: a longer video subsampled at ``np.linspace(0, T - 1, num_frames).astype(int)``, a shorter one
    padded with copies of its FIRST frame in front (its training pads the last frame at the end)."""
    t = len(traj)
    if t >= num_frames:
        return traj[np.linspace(0, t - 1, num_frames).astype(int)]
    return np.concatenate([np.repeat(traj[:1], num_frames - t, axis=0), traj])


def _instr_name(store, row: int) -> str:
    text = store.instruction_texts[row] if row < len(store.instruction_texts) else ""
    return text if text else f"instruction {row}"


def evaluate_reward(
    reward_fn: RewardFn,
    demo_store,
    rollout_store=None,
    *,
    chunk_size: int = 64,
    time_multiple: int = 16,
    video_score: str = "final",
    drop_first_prefix: bool = False,
    keep_curves: bool = True,
    final_fn: RewardFn | None = None,
    protocol: str = "prefix",
    num_frames: int | None = None,
) -> dict:
    """Compute every reward metric of the paper (§9) on one demo store (+ optional rollouts).

    Args:
      reward_fn: see the module docstring.
      demo_store: TrajectoryStore; its "demo" trajectories give demo alignment, the confusion matrix
        (every demo x every task's canonical instruction) and input robustness (every demo x the
        canonical + held-out instructions of its task).
      rollout_store: TrajectoryStore with "failure"/"near-success"/"success" trajectories for the
        policy-rollout ranking, each scored under its task's canonical instruction. If None, such
        trajectories inside demo_store are used (the ranking is None when there are none).
      chunk_size / time_multiple: fixed call shape (chunk_size, T padded to a multiple, D).
      video_score: "final" (reward of the whole video, as the release) or "mean" (mean prefix
        reward) for the rollout ranking.
      drop_first_prefix: drop the 1-frame prefix before the correlations (the release does; the
        model is not trained on it).
      keep_curves: include "reward_curves" (matched-instruction prefix rewards) for figures.
      final_fn: optional whole-trajectory reward (see the module docstring) for the confusion matrix's
        mismatched pairs, whose curves no metric uses; the results are the same.
      protocol: "prefix" (default): a video's reward curve is the reward of each of its prefixes, each
        resampled to the model's frames as in training (the paper's R(o_0..o_t, z)). "release": the
        release's evaluation, so numbers compare with its own: each video becomes ONE clip of
        ``num_frames`` (``release_clip``) and its curve is the model's output at each of the clip's
        positions (with a causal model, the prefix rewards of that clip), the first dropped before the
        correlations (``drop_first_prefix`` is set); the confusion matrix and the rollout ranking read the
        clip's last position. It does not copy the release's data choices: it scores every demo (the
        release takes the first 5 trajectories of a task whose names are digits), and a constant curve
        scores rho 0 (the release's gives NaN).
      num_frames: the model's frames per clip; needed for protocol "release".
    Returns:
      JSON-ready dict: "schema", "tasks", "n_demos", "demo_alignment", "confusion" {"tasks",
      "matrix", "summary"}, "rollout_ranking" (or None), "input_robustness" (or None), "settings",
      and "reward_curves" {"demo": [...], "rollout": [...]} when keep_curves.
    """
    if video_score not in ("final", "mean"):
        raise ValueError(f"video_score: expected 'final' or 'mean', found {video_score!r}")
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol: expected one of {PROTOCOLS}, found {protocol!r}")
    if protocol == "release":
        if not num_frames or num_frames < 2:
            raise ValueError(f"protocol 'release': num_frames (the model's frames per clip) must be >= 2, "
                             f"found {num_frames!r}")
        drop_first_prefix = True
    demos = [k for k in range(demo_store.num_trajectories) if demo_store.outcomes[k] == "demo"]
    if not demos:
        raise ValueError(f"demo_store: no trajectory with outcome 'demo' (found {sorted(set(demo_store.outcomes))})")
    if rollout_store is not None:
        demo_store.check_compatible(rollout_store, where="evaluate_reward(demo_store, rollout_store)")
    trajs = _store_trajectories(demo_store)
    as_clip = (lambda ts: [release_clip(t, num_frames) for t in ts]) if protocol == "release" else (lambda ts: ts)
    trajs = as_clip(trajs)
    demo_task = np.array([int(demo_store.traj_task[k]) for k in demos])
    tasks = sorted(set(demo_task.tolist()))  # confusion rows/cols: tasks that have demos
    col_of = {t: i for i, t in enumerate(tasks)}
    task_names = [demo_store.task_names[t] for t in tasks]
    canon = {t: int(demo_store.instr_start[t]) for t in tasks}

    # Gather all pairs: (trajectory list, trajectory index, instruction row, role).
    pair_traj, pair_text, roles = [], [], []
    for k in demos:
        for t in tasks:  # confusion (includes the matched pair used for alignment)
            pair_traj.append(k), pair_text.append(demo_store.instructions[canon[t]])
            roles.append(("confusion", k, t, canon[t]))
    for k in demos:
        t = int(demo_store.traj_task[k])
        s, c = int(demo_store.heldout_start[t]), int(demo_store.heldout_count[t])
        for row in range(s, s + c):
            pair_traj.append(k), pair_text.append(demo_store.instructions[row])
            roles.append(("heldout", k, t, row))

    r_store = rollout_store if rollout_store is not None else demo_store
    r_trajs = trajs if rollout_store is None else as_clip(_store_trajectories(rollout_store))
    rollouts = [k for k in range(r_store.num_trajectories) if r_store.outcomes[k] in M.OUTCOME_ORDER]
    offset = len(trajs) if rollout_store is not None else 0
    all_trajs = trajs + r_trajs if rollout_store is not None else trajs
    for k in rollouts:
        t = int(r_store.traj_task[k])
        row = int(r_store.instr_start[t])
        pair_traj.append(k + offset), pair_text.append(r_store.instructions[row])
        roles.append(("rollout", k, t, row))

    # Mismatched confusion pairs need only the whole-video reward: one clip each through final_fn.
    final_pair = [final_fn is not None and role == "confusion" and t != int(demo_store.traj_task[k])
           for role, k, t, _ in roles]
    rewards, calls = [None] * len(roles), 0
    for final_only in (False, True):
        sel = [i for i, f in enumerate(final_pair) if f == final_only]
        if not sel:
            continue
        got, n = batched_prefix_rewards(final_fn if final_only else reward_fn, all_trajs,
                                        [pair_traj[i] for i in sel], np.stack([pair_text[i] for i in sel]),
                                        chunk_size=chunk_size, time_multiple=time_multiple, final_only=final_only)
        calls += n
        for i, r in zip(sel, got):
            rewards[i] = r
    cut = (lambda r: r[1:]) if drop_first_prefix else (lambda r: r)

    # Confusion matrix + alignment.
    demo_row = {k: i for i, k in enumerate(demos)}
    final = np.zeros((len(demos), len(tasks)))
    matched: dict[int, np.ndarray] = {}
    robust_r, robust_task, robust_instr = [], [], []
    rollout_r, rollout_task, rollout_out = [], [], []
    for (role, k, t, row), r in zip(roles, rewards):
        if role == "confusion":
            final[demo_row[k], col_of[t]] = r[-1]
            if t == int(demo_store.traj_task[k]):
                matched[k] = r
                robust_r.append(cut(r)), robust_task.append(t), robust_instr.append(row)
        elif role == "heldout":
            robust_r.append(cut(r)), robust_task.append(t), robust_instr.append(row)
        else:
            rollout_r.append(r), rollout_task.append(t), rollout_out.append(r_store.outcomes[k])

    align = M.demo_alignment([cut(matched[k]) for k in demos], demo_task, demo_store.task_names)
    cm = M.confusion_matrix(final, [col_of[t] for t in demo_task], len(tasks))
    result = {
        "schema": SCHEMA,
        "tasks": task_names,
        "n_demos": len(demos),
        "demo_alignment": align,
        "confusion": {"tasks": task_names, "matrix": cm.tolist(), "summary": M.confusion_summary(cm)},
        "rollout_ranking": None,
        "input_robustness": None,
        "settings": {"protocol": protocol, "video_score": video_score, "drop_first_prefix": drop_first_prefix,
                     "chunk_size": chunk_size, "time_multiple": time_multiple, "reward_calls": calls,
                     "pairs": len(roles)},
    }
    if any(demo_store.heldout_count[t] > 0 for t in tasks):
        has_ho = {t for t in tasks if demo_store.heldout_count[t] > 0}
        keep = [i for i, t in enumerate(robust_task) if t in has_ho]  # canonical-only tasks say nothing
        names = _unique_names([_instr_name(demo_store, i) for i in range(len(demo_store.instruction_texts))])
        result["input_robustness"] = M.input_robustness(
            [robust_r[i] for i in keep], [robust_task[i] for i in keep], [robust_instr[i] for i in keep],
            demo_store.task_names, names)
    if rollouts:
        score = (lambda r: r[-1]) if video_score == "final" else (lambda r: r.mean())
        result["rollout_ranking"] = M.rollout_ranking([score(r) for r in rollout_r], rollout_task, rollout_out,
                                                      r_store.task_names)
    if keep_curves:
        result["reward_curves"] = {
            "demo": [{"task": demo_store.task_names[int(demo_store.traj_task[k])], "outcome": "demo",
                      "trajectory": int(k), "rewards": np.round(matched[k], 5).tolist()} for k in demos],
            "rollout": [{"task": r_store.task_names[t], "outcome": o, "trajectory": int(k),
                         "rewards": np.round(r, 5).tolist()}
                        for (role, k, t, _), r, o in zip([x for x in roles if x[0] == "rollout"], rollout_r,
                                                         rollout_out)],
        }
    return result


def _unique_names(names: list[str]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for i, n in enumerate(names):
        out.append(n if n not in seen else f"{n} #{i}")
        seen.setdefault(n, i)
    return out


def _fmt(v, signed: bool = True) -> str:
    if v is None:
        return "-"
    return f"{v:+.2f}" if signed else f"{v:.2f}"


def _rows(m: Mapping) -> list[tuple[str, str, str]]:
    """(category, metric, value) rows of one metrics dict, in Table 1 order."""
    a, rr, ro = m["demo_alignment"], m.get("rollout_ranking"), m.get("input_robustness")
    s = m["confusion"]["summary"]
    return [
        ("(a) demo reward alignment", "r (up)", _fmt(a["pearson"])),
        ("", "rho (up)", _fmt(a["spearman"])),
        ("(b) policy rollout ranking", "rew. order rho (up)", _fmt(rr and rr["order_spearman"])),
        ("", "rew. diff. (up)", _fmt(rr and rr["reward_diff"])),
        ("(c) input robustness", "avg. rho (up)", _fmt(ro and ro["mean_spearman"])),
        ("", "rho variance (down)", _fmt(ro and ro["variance"], signed=False)),
        ("confusion matrix", "diag - off-diag (up)", _fmt(s["margin"])),
        ("", "video->instr acc. (up)", _fmt(s["video_to_instruction_accuracy"], signed=False)),
        ("", "instr->video acc. (up)", _fmt(s["instruction_to_video_accuracy"], signed=False)),
    ]


def reward_report(results: Mapping[str, Mapping], checkpoint: Mapping | None, data: Mapping | None = None) -> dict:
    """The JSON report of one reward run's metrics: {"schema", "checkpoint" (which checkpoint scored them:
    describe_reward_checkpoint's dict), "data" (inputs per split), "splits" {split: metrics without
    curves}, "reward_curves" {split: curves}}; write it with write_metrics."""
    return {
        "schema": REPORT_SCHEMA,
        "checkpoint": dict(checkpoint) if checkpoint is not None else None,
        "data": dict(data or {}),
        "splits": {s: {k: v for k, v in m.items() if k != "reward_curves"} for s, m in results.items()},
        "reward_curves": {s: m["reward_curves"] for s, m in results.items() if "reward_curves" in m},
    }


def format_table(metrics: Mapping, checkpoint: str | None = None) -> str:
    """One-screen summary in the shape of the paper's Table 1.

    Args:
      metrics: one `evaluate_reward` dict, or {split name: dict} (e.g. {"train": ..., "eval": ...})
        for one column per split.
      checkpoint: which checkpoint made the numbers (a label, e.g. describe_reward_checkpoint's
        "label"), printed above the table.
    """
    splits = {"": metrics} if "schema" in metrics else dict(metrics)
    if not splits:
        raise ValueError("format_table: no metrics given")
    cols = {name: _rows(m) for name, m in splits.items()}
    first = next(iter(cols.values()))
    heads = [f"{name or 'value'} ({m['confusion']['summary']['n_tasks']} tasks)" for name, m in splits.items()]
    w0 = max(len(r[0]) for r in first)
    w1 = max(len(r[1]) for r in first)
    wv = [max(len(h), 6) for h in heads]
    lines = [f"{'category':<{w0}}  {'metric':<{w1}}  " + "  ".join(f"{h:>{w}}" for h, w in zip(heads, wv))]
    lines.append("-" * len(lines[0]))
    for i, (cat, met, _) in enumerate(first):
        vals = [cols[n][i][2] for n in cols]
        lines.append(f"{cat:<{w0}}  {met:<{w1}}  " + "  ".join(f"{v:>{w}}" for v, w in zip(vals, wv)))
    if checkpoint:
        lines.insert(0, f"checkpoint: {checkpoint}")
    return "\n".join(lines)


def write_metrics(metrics: Mapping, out_dir, name: str = "metrics.json") -> dict[str, str]:
    """Write `name` (metrics without the curves) and reward_curves.json (if present) into out_dir."""
    os.makedirs(out_dir, exist_ok=True)
    body = {k: v for k, v in metrics.items() if k != "reward_curves"}
    paths = {"metrics": os.path.join(out_dir, name)}
    _dump_atomic(paths["metrics"], body, indent=2)
    if "reward_curves" in metrics:
        paths["reward_curves"] = os.path.join(out_dir, "reward_curves.json")
        _dump_atomic(paths["reward_curves"], metrics["reward_curves"])
    return paths


def _dump_atomic(path: str, obj, indent: int | None = None) -> None:
    """JSON into ``path`` through a temp file in the same folder: a failed write keeps the old file."""
    write_json_atomic(path, obj, indent=indent, sort_keys=False, newline=False)


def write_figures(metrics: Mapping, out_dir, prefix: str = "", max_curves: int = 40, ncols: int = 5,
                  checkpoint: str | None = None) -> list[str]:
    """Confusion heatmap and reward-curve grids (demos; rollouts coloured by outcome) as PNGs.

    Args:
      metrics: an `evaluate_reward` dict (curves need keep_curves=True).
      prefix: file-name prefix (e.g. "eval_"). max_curves: panels per grid (first per task first).
      checkpoint: which checkpoint made the numbers (a short label, e.g. "best-on-val step 400"), put in
        every figure's title.
    Returns:
      the written paths.
    """
    if max_curves < 1:
        raise ValueError(f"max_curves: expected at least 1 panel per grid, found {max_curves}")
    os.makedirs(out_dir, exist_ok=True)
    c = metrics["confusion"]
    ck = f"\ncheckpoint: {checkpoint}" if checkpoint else ""
    paths = [plots.plot_confusion_matrix(
        c["matrix"], c["tasks"], c["tasks"], os.path.join(out_dir, f"{prefix}confusion.png"),
        title=f"mean final reward (margin {_fmt(c['summary']['margin'])}){ck}")]
    curves = metrics.get("reward_curves") or {}
    for kind in ("demo", "rollout"):
        eps = curves.get(kind) or []
        if not eps:
            continue
        # Spread panels over tasks: round-robin so every task shows up before any repeats.
        by_task: dict[str, list] = {}
        for e in eps:
            by_task.setdefault(e["task"], []).append(e)
        order = []
        while len(order) < min(max_curves, len(eps)):
            for lst in by_task.values():
                if lst and len(order) < max_curves:
                    order.append(lst.pop(0))
        panels = [{"rewards": e["rewards"], "outcome": e["outcome"],
                   "title": f"{e['task']} ({e['outcome']})"} for e in order]
        paths.append(plots.plot_reward_grid(panels, os.path.join(out_dir, f"{prefix}{kind}_reward_curves.png"),
                                            ncols=ncols, title=f"{kind} reward curves (checkpoint: {checkpoint})" if checkpoint else None))
    return paths
