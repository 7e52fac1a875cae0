"""rewind-jax evaluation entry point: parses a subcommand with tyro and calls library functions.

    python eval.py reward --ckpt runs/r1 --data data/metaworld          # Table 1 metrics + figures
    python eval.py reward --ckpt runs/r1 --data eval_demos.emb.h5 --rollouts eval_rollouts.emb.h5
    python eval.py curves --runs runs/o1 runs/o2                         # learning curves, IQM + 95% CI
    python eval.py curves --runs slice1/online slice2/online --reward-metrics slice1   # Fig. 5, merged
    python eval.py policy --ckpt runs/o1 --task window-close --episodes 25   (needs policy checkpoints)

`--data DIR` reads the embedding stores (TrajectoryStore HDF5, see rewind_jax.data.store) of one
data folder by name (DATA_FILES): DIR/eval_demos.emb.h5 (required: unseen-task demos),
DIR/eval_rollouts.emb.h5 (optional: failure / near-success / success videos for the rollout ranking)
and DIR/train_demos.emb.h5 (optional: a "train" column). The raw episode files of
`python -m rewind_jax.data.metaworld` (DIR/eval_demos.h5, ...) become these with
`python -m rewind_jax.encoders.encode --episodes DIR/eval_demos.h5 --out DIR/eval_demos.emb.h5`.

Which checkpoint: `--which best` (the default) is the checkpoint the run chose on its validation split
(held-out demos of its training tasks, or its --data.val), never on the data scored here; `last` is the
final one. A run made before the validation split chose `best` on its --data.eval: scoring it is
refused (test-set selection), use `--which last`. metrics.json's "checkpoint", the printed table and
every figure's title say which checkpoint (and step) the numbers come from.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
from typing import Annotated, Literal, Optional, Union

import tyro

from rewind_jax.checkpoint import CheckpointError
from rewind_jax.data.loading import open_store
from rewind_jax.data.store import StoreError
from rewind_jax.eval import policy_eval
from rewind_jax.eval.curves import MergeConflict, format_curves_table, learning_curves
from rewind_jax.eval.reward_eval import evaluate_reward, format_table, reward_report, write_figures, write_metrics
from rewind_jax.reward.handle import ModelFolderError, RewardModel, describe_reward_checkpoint

DATA_FILES = {"eval_demos": "eval_demos.emb.h5", "eval_rollouts": "eval_rollouts.emb.h5",
              "train_demos": "train_demos.emb.h5"}
"""Embedding stores read from a `--data` folder."""
METRICS_SCHEMA = "rewind-reward-eval/1"  # = rewind_jax.eval.reward_eval.REPORT_SCHEMA


class EvalError(ValueError):
    """A command line that cannot be run as given; the message names the flag, what was found and why."""


# -- arguments ------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class RewardArgs:
    """Reward-model metrics of the paper's Table 1 (demo alignment, rollout ranking, input robustness,
    confusion matrix) on unseen eval tasks (and optionally on train tasks); writes metrics.json,
    reward_curves.json and PNG figures."""

    ckpt: str
    """reward run folder (train.py --phase reward --out)"""
    data: str
    """eval demo store (.h5), or a data folder holding eval_demos.emb.h5 [eval_rollouts.emb.h5]
    [train_demos.emb.h5]"""
    rollouts: Optional[str] = None
    """store of failure / near-success / success rollouts of the eval tasks; if not given: the folder's
    eval_rollouts.emb.h5, else rollouts inside --data"""
    train_data: Optional[str] = None
    """train-task demo store for a 'train' column; if not given: the folder's train_demos.emb.h5, if any"""
    out: Optional[str] = None
    """output folder; if not given: CKPT/eval"""
    which: Literal["best", "last"] = "best"
    """checkpoint to restore: 'best' = chosen on the run's validation split (held-out demos of its training
    tasks or its --data.val; falls back to 'last' when the run had none; refused for runs that chose it on
    --data.eval), 'last' = the final one"""
    video_score: Literal["final", "mean"] = "final"
    """rollout ranking score of a video: reward of the whole video ('final', as the release) or the
    mean prefix reward"""
    drop_first_prefix: bool = False
    """drop the 1-frame prefix before the correlations (the release does)"""
    protocol: Literal["prefix", "release"] = "prefix"
    """'prefix': a video's curve is the reward of every prefix (the paper's definition); 'release': the release's
    own evaluation (one clip of the whole video, subsampled or front-padded, and the model's output at each of
    its positions, the first dropped), so the numbers compare like for like with the release's"""
    frame_dtype: Literal["auto", "float16", "float32"] = "auto"
    """dtype of the frames as scored: 'auto' keeps each store's own dtype and imports a release .h5 by frame
    width (float32 below 256-D, else float16, as `python -m rewind_jax.data.release h5` stores them);
    'float32' scores a release file's 768-D DINOv2 frames unrounded (float16 import shifts the metrics by
    about 1e-4). The report's data section records the dtype each split was scored in"""
    chunk_size: int = 64
    """(trajectory, instruction) pairs per compiled reward call"""


@dataclasses.dataclass(frozen=True)
class CurvesArgs:
    """Learning curves by method (rewind, sparse, pretrain, ...) from run folders' metrics.jsonl: success
    rate vs env steps per task, every method's IQM with a stratified-bootstrap confidence interval across
    tasks x seeds on one plot (the paper's Fig. 5), and a table at --target-step with the paper's numbers
    and each task's reward-model demo rho; writes metrics.json, table.json, iqm_by_method.png and
    learning_curves.png. Folders are searched recursively, so the outputs of several GPU calls merge."""

    runs: tuple[str, ...]
    """run folders, or folders holding run folders (searched recursively for metrics.jsonl), e.g. several
    pipelines' online/ folders"""
    out: Optional[str] = None
    """output folder; if not given: <common parent of the runs>/curves (one run: RUN/curves)"""
    reward_metrics: Optional[str] = None
    """reward report giving each task's demo-alignment rho: a metrics.json, a reward run folder (its
    eval/metrics.json) or a pipeline folder (its reward/eval/metrics.json); if not given: each run's own,
    from its config's reward run or the nearest <ancestor>/reward/eval/metrics.json"""
    target_step: int = 100_000
    """env step of the table (the paper reports 100k); methods whose runs stop earlier are reported at
    their last common step, named in the table"""
    reps: int = 2000
    """bootstrap resamples (rliable's default is 50,000)"""
    seed: int = 0
    """bootstrap seed"""
    confidence: float = 0.95
    """confidence level of the interval"""


@dataclasses.dataclass(frozen=True)
class PolicyArgs:
    """Deterministic episodes of a restored policy on a MetaWorld task: success rate, episode length,
    learned- and env-reward returns, optional video (needs offline/online policy checkpoints)."""

    ckpt: str
    """policy run folder (train.py --phase offline or online)"""
    task: str
    """MetaWorld task, e.g. window-close"""
    episodes: int = 25
    """episodes to run (seeds from the eval range)"""
    video: bool = False
    """also write an mp4 (gif fallback) of episodes with their reward curve"""
    which: Literal["best", "last"] = "best"
    """checkpoint to restore"""
    seed: int = 0
    """first eval seed offset"""
    out: Optional[str] = None
    """output folder; if not given: CKPT/eval/TASK"""
    instruction_store: Optional[str] = None
    """TrajectoryStore holding the instruction's embedding, so MiniLM is not needed (default: the online
    run's own --online.instruction-store when evaluating its task)"""


Command = Union[
    Annotated[RewardArgs, tyro.conf.subcommand("reward")],
    Annotated[CurvesArgs, tyro.conf.subcommand("curves")],
    Annotated[PolicyArgs, tyro.conf.subcommand("policy")],
]


def parse(argv: list[str]) -> RewardArgs | CurvesArgs | PolicyArgs:
    return tyro.cli(Command, args=argv, prog="eval.py", description=__doc__.split("\n\n")[0])


# -- reward ---------------------------------------------------------------------------------------
def resolve_reward_inputs(a: RewardArgs) -> dict[str, dict[str, Optional[str]]]:
    """{split: {"demos": path, "rollouts": path or None}} from --data / --rollouts / --train-data
    (run_reward adds "frame_dtype": the dtype each store was scored in)."""
    rollouts, train = a.rollouts, a.train_data
    if os.path.isdir(a.data):
        paths = {k: os.path.join(a.data, f) for k, f in DATA_FILES.items()}
        demos = paths["eval_demos"]
        if not os.path.exists(demos):
            raw = os.path.join(a.data, "eval_demos.h5")
            hint = (f"; {raw} holds raw episodes: encode it with `python -m rewind_jax.encoders.encode "
                    f"--episodes {raw} --out {demos}`") if os.path.exists(raw) else ""
            raise EvalError(f"--data {a.data}: a folder without {DATA_FILES['eval_demos']} (expected the "
                            f"embedding stores {sorted(DATA_FILES.values())}){hint}")
        rollouts = rollouts or (paths["eval_rollouts"] if os.path.exists(paths["eval_rollouts"]) else None)
        train = train or (paths["train_demos"] if os.path.exists(paths["train_demos"]) else None)
    else:
        demos = a.data
    splits = {"eval": {"demos": demos, "rollouts": rollouts}}
    if train:
        splits["train"] = {"demos": train, "rollouts": None}
    return splits


def check_store_dims(store, model, flag: str, path: str, run_dir: str) -> None:
    """Refuse a store whose widths are not those of ``model`` (a RewardModel, or anything with frame_dim and
    text_dim), naming the flag that gave it."""
    if (store.frame_dim, store.text_dim) != (model.frame_dim, model.text_dim):
        enc = {k: store.metadata.get(k) for k in ("frame_encoder", "text_encoder") if store.metadata.get(k)}
        raise EvalError(
            f"--{flag} {path}: the store has frame_dim={store.frame_dim}, text_dim={store.text_dim}"
            f"{f' (encoders {enc})' if enc else ''}, but the reward model of --ckpt {run_dir} expects "
            f"frame_dim={model.frame_dim}, text_dim={model.text_dim}; encode the data with the "
            "encoders the model was trained on")


def run_reward(a: RewardArgs) -> dict:
    if a.chunk_size < 1:
        raise EvalError(f"--chunk-size: expected at least 1, found {a.chunk_size}")
    splits = resolve_reward_inputs(a)
    checkpoint = describe_reward_checkpoint(a.ckpt, a.which)
    if checkpoint["test_set_selected"]:
        raise EvalError(f"--which best: {a.ckpt}'s best checkpoint (step {checkpoint['step']}) was selected on "
                        f"{checkpoint['metric']!r}, its --data.eval store (the run was made before the validation "
                        "split): scoring it is test-set selection. Use --which last, or retrain the run")
    rm = RewardModel.load(a.ckpt, checkpoint["which"])
    stores = {}
    for split, p in splits.items():
        flag = "data" if split == "eval" else "train-data"
        demo = open_store(p["demos"], flag, a.frame_dtype)
        check_store_dims(demo, rm, flag, p["demos"], a.ckpt)
        roll = None
        if p["rollouts"]:
            roll = open_store(p["rollouts"], "rollouts", a.frame_dtype)
            check_store_dims(roll, rm, "rollouts", p["rollouts"], a.ckpt)
        stores[split] = (demo, roll)
        p["frame_dtype"] = {"demos": demo.frames.dtype.name, "rollouts": roll.frames.dtype.name if roll else None}

    results = {split: evaluate_reward(rm.device_prefix_rewards, demo, roll, chunk_size=a.chunk_size,
                                      video_score=a.video_score, drop_first_prefix=a.drop_first_prefix,
                                      final_fn=rm.device_final_rewards, protocol=a.protocol,
                                      num_frames=rm.num_frames)
               for split, (demo, roll) in stores.items()}
    out = a.out or os.path.join(a.ckpt, "eval")
    report = reward_report(results, checkpoint, splits)
    files = write_metrics(report, out)
    figures = [f for s, m in results.items()
               for f in write_figures(m, out, prefix=f"{s}_", checkpoint=checkpoint["short"])]
    print(format_table(results, checkpoint=checkpoint["label"]))
    print(f"\nwrote {files['metrics']}, {files['reward_curves']} and {len(figures)} figures into {out}")
    return {**report, "files": {**files, "figures": figures}}


# -- curves ---------------------------------------------------------------------------------------
def default_curves_out(runs) -> str:
    paths = [os.path.abspath(r) for r in runs]
    base = os.path.commonpath(paths)
    if len(set(paths)) > 1 and base in paths:  # one run folder inside another: still a shared parent
        base = os.path.dirname(base)
    return os.path.join(base, "curves")


def run_curves(a: CurvesArgs) -> dict:
    if not a.runs:
        raise EvalError("--runs: expected at least one run folder")
    missing = [r for r in a.runs if not os.path.isdir(r)]
    if missing:
        raise EvalError(f"--runs: {missing} are not folders (expected run folders holding metrics.jsonl)")
    if not 0.0 < a.confidence < 1.0 or a.reps < 1:
        raise EvalError(f"--confidence must lie in (0, 1) and --reps be >= 1, found {a.confidence}, {a.reps}")
    if a.target_step < 0:
        raise EvalError(f"--target-step: expected an env step >= 0, found {a.target_step}")
    if a.reward_metrics is not None and not os.path.exists(a.reward_metrics):
        raise EvalError(f"--reward-metrics {a.reward_metrics}: no such file or folder (expected the metrics.json "
                        "of `eval.py reward`, a reward run folder or a pipeline folder)")
    out = a.out or default_curves_out(a.runs)
    result = learning_curves(list(a.runs), out, reps=a.reps, seed=a.seed, confidence=a.confidence,
                             reward_metrics=a.reward_metrics, target_step=a.target_step)
    print(format_curves_table(result))
    f = result["files"]
    print(f"\nwrote {f['metrics']}, {f['table']}, {f['iqm_figure']} and {f['figure']} "
          f"(from {len(result['metrics_files'])} metrics files)")
    return result


# -- policy ---------------------------------------------------------------------------------------
def run_policy(a: PolicyArgs) -> dict:
    """Calls rewind_jax.eval.policy_eval.evaluate_policy(run_dir, task, episodes, *, which, seed, video,
    out_dir, instruction_store) -> JSON-able dict (scalars such as success_rate / mean_length /
    reward_return / env_return are printed)."""
    if a.episodes < 1:
        raise EvalError(f"--episodes: expected at least 1, found {a.episodes}")
    out = a.out or os.path.join(a.ckpt, "eval", a.task)
    result = dict(policy_eval.evaluate_policy(a.ckpt, a.task, a.episodes, which=a.which, seed=a.seed, video=a.video,
                                  out_dir=out, instruction_store=a.instruction_store))
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "metrics.json")
    with open(path, "w") as f:
        json.dump(result, f, indent=2)
    scalars = {k: v for k, v in result.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    w = max([len(k) for k in scalars] + [6])
    print(f"policy {a.ckpt} on {a.task} ({a.episodes} episodes)")
    for k, v in scalars.items():
        print(f"  {k:<{w}}  {v:.3f}" if isinstance(v, float) and math.isfinite(v) else f"  {k:<{w}}  {v}")
    print(f"\nwrote {path}")
    return {**result, "files": {**result.get("files", {}), "metrics": path}}


# -- entry ----------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> dict:
    """Parse argv (default sys.argv[1:]), run the subcommand, return its result dict."""
    args = parse(sys.argv[1:] if argv is None else list(argv))
    if isinstance(args, RewardArgs):
        return run_reward(args)
    if isinstance(args, CurvesArgs):
        return run_curves(args)
    return run_policy(args)


USER_ERRORS = (EvalError, FileNotFoundError, CheckpointError, StoreError, MergeConflict, ModelFolderError)
"""Mistakes in the command line or its files: printed as one line, without a traceback."""


def _is_user_error(e: BaseException) -> bool:
    """A mistake in the command line or its files (message only), not a bug (traceback)."""
    return isinstance(e, USER_ERRORS)


def cli(argv: list[str] | None = None) -> int:
    """main() for the shell: user errors print `eval.py: error: ...` and return 2."""
    try:
        main(argv)
    except Exception as e:
        if not _is_user_error(e):
            raise
        print(f"eval.py: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(cli())
