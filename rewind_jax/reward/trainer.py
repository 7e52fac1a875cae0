"""Reward-model training: optimizer, jitted multi-step train call, held-out evaluation, the loop.

Optimizer (REFERENCE §3, release): gradient-norm clip 1.0, coupled L2 weight decay 1e-4 (added to the
gradient before Adam, as torch.optim.Adam(weight_decay=...) does), Adam, learning rate cosine from 1e-4
to 1e-5 over the run's own length (``decay_steps=300000``: the release's horizon).

Checkpoint selection (REFERENCE §3): the 'best' checkpoint is chosen on a validation split that is neither
the training demos nor the data being reported on: by default one demo per training task held out of
training (``validation_split``), or a validation store the caller gives (``--data.val``). The held-out
eval store (``--data.eval``, the unseen tasks) is evaluated and logged as ``eval/*`` for information only;
it never selects a checkpoint. ``describe_reward_checkpoint`` (rewind_jax.reward.handle) says which checkpoint
a number came from. The split, its check and the selection metric live in rewind_jax/reward/validation.py.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import sys
import time
from typing import Any, Literal

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import NamedSharding, PartitionSpec as P
from tqdm.auto import tqdm

from rewind_jax import parallel
from rewind_jax.checkpoint import CheckpointError, RunCheckpoints, config_from_json, config_to_json, read_config
from rewind_jax.reward.sampler import ClipSamplerConfig, sample_batch
from rewind_jax.data.store import TrajectoryStore
from rewind_jax.logging import MetricsLogger
from rewind_jax.reward.handle import describe_reward_checkpoint  # noqa: F401  (its home before the handle)
from rewind_jax.reward.loss import progress_loss, release_group_loss
from rewind_jax.reward.model import ReWiNDTransformer, RewardModelConfig, init_params
from rewind_jax.reward.validation import (VAL_OUTCOMES, RewardSetupError, _trajectory_digests,  # noqa: F401
                                         canonical_texts, check_validation_split, demo_alignment_spearman,
                                         validation_split)


@dataclasses.dataclass(frozen=True)
class RewardTrainConfig:
    """Optimisation and bookkeeping of the reward phase."""

    steps: int = 2000
    """Gradient steps (paper: 2k MetaWorld, 10k real robot)."""
    lr: float = 1e-4
    """Peak learning rate (Adam)."""
    final_lr: float = 1e-5
    """Learning rate at the end of the cosine decay (then held)."""
    decay_steps: int | None = None
    """Length of the cosine decay from lr to final_lr: None = the run's own length (``steps``; the default);
    300000 = the release's schedule (CosineWithMinLRScheduler(max_steps=300000)), nearly flat over 2k steps
    (lr 1e-4 -> 9.9996e-5)."""
    weight_decay: float = 1e-4
    """Coupled L2 weight decay added to the gradient before Adam (torch Adam's weight_decay)."""
    grad_clip: float = 1.0
    """Global gradient-norm clip."""
    compute_dtype: Literal["auto", "float32", "bfloat16"] = "auto"
    """Matmul dtype (parameters stay float32); 'auto' = bfloat16 on GPU/TPU, float32 on CPU."""
    steps_per_call: int = 10
    """Train steps fused into one compiled call (lax.scan); logging/eval happen between calls."""
    eval_every: int = 100
    """Evaluate on the held-out store (and checkpoint) every this many steps."""
    log_every: int = 10
    """Write a metrics.jsonl line every this many steps."""
    eval_batches: int = 4
    """Fixed sampled batches for the held-out loss."""
    best_metric: str = "val/demo_spearman"
    """Validation metric that selects the 'best' checkpoint: 'val/demo_spearman' (higher is better) or
    'val/loss' (lower is better). Always a metric of the validation split (held-out demos of the training
    tasks, or --data.val), never of --data.eval: a checkpoint is not selected on the data it is scored on."""
    val_holdout: int = 1
    """Without a validation store (--data.val): demos held out of training per training task as the
    validation split that selects 'best' (chosen with ``seed``; never sampled for training). Only tasks with
    more than this many demos give any: a task with fewer keeps all of its demos for training and has no
    validation demo. 0 = no validation split (no 'best' checkpoint; evaluation then uses 'last')."""
    num_devices: int | None = None
    """Devices in the data-parallel mesh (None = all)."""
    loss_weighting: Literal["mean", "release"] = "mean"
    """'mean': plain mean MSE over frames 1..15 of all rows; 'release': the release's four-group weighting
    (rewind_jax/reward/loss.py)."""
    dropout_rng: Literal["rbg", "threefry", "hash"] = "hash"
    """Where the dropout masks come from: 'hash' (each element's mask from a counter hash of its index and
    two rbg-drawn seeds per dropout site, reward.model.hash_keep_mask: nothing random is materialised, and
    the masks do not depend on the sharding; the fastest: the step alone 92.2 steps/s vs 78.3 for rbg on
    an H100, 0.85x the step time of rbg on a CPU), 'rbg' (the JAX rbg PRNG; cheaper on GPUs than threefry,
    but the masks are ~0.5G random values per paper-size step) or 'threefry' (masks identical under any
    sharding)."""
    attention: Literal["auto", "xla", "fused"] = "auto"
    """How the model's attention is computed (same function, same dropout masks): 'fused' (Pallas kernels
    holding each sequence's scores, softmax and hash dropout on chip, reward/attention.py), 'xla' (einsums),
    or 'auto' (xla until the fused kernels have been timed on a GPU; then fused on one GPU with dropout_rng
    'hash': AUTO_FUSED_ON_GPU). Not part of the run's identity: a run resumes with either."""
    seed: int = 0
    """PRNG seed of initialisation and sampling."""


AUTO_FUSED_ON_GPU = False
"""Whether attention='auto' takes the fused kernels on one GPU. Off: they are tested against the einsums on
a CPU (interpreted) but not yet compiled and timed on a GPU (bench/reward_train.py --attention fused,xla)."""


def resolve_attention(cfg: RewardTrainConfig, num_devices: int) -> str:
    """The attention implementation a train step uses (see RewardTrainConfig.attention)."""
    if cfg.attention != "auto":
        return cfg.attention
    gpu = jax.default_backend() in ("gpu", "cuda")
    fused = AUTO_FUSED_ON_GPU and gpu and num_devices == 1 and cfg.dropout_rng == "hash"
    return "fused" if fused else "xla"


class RewardTrainState(flax.struct.PyTreeNode):
    step: jax.Array
    params: Any
    opt_state: Any
    rng: jax.Array  # raw uint32 key data (orbax-friendly)


def learning_rate_schedule(cfg: RewardTrainConfig) -> optax.Schedule:
    """lr(i) = final_lr + (lr - final_lr) * (1 + cos(pi * min(i, D) / D)) / 2 at update i = 0, 1, ..., with
    D = decay_steps or steps (the release's CosineWithMinLRScheduler formula, stepped once per update)."""
    if cfg.decay_steps is not None and int(cfg.decay_steps) < 1:
        raise ValueError(f"RewardTrainConfig.decay_steps: found {cfg.decay_steps}, expected None or >= 1")
    horizon = int(cfg.decay_steps) if cfg.decay_steps is not None else max(cfg.steps, 1)
    return optax.cosine_decay_schedule(cfg.lr, horizon, alpha=cfg.final_lr / cfg.lr)


def make_optimizer(cfg: RewardTrainConfig) -> optax.GradientTransformation:
    schedule = learning_rate_schedule(cfg)
    return optax.chain(
        optax.clip_by_global_norm(cfg.grad_clip),
        optax.add_decayed_weights(cfg.weight_decay),
        optax.scale_by_adam(),
        optax.scale_by_learning_rate(schedule),
    )


def resolve_dtype(name: str):
    if name == "auto":
        return jnp.bfloat16 if jax.default_backend() in ("gpu", "tpu", "cuda", "rocm") else jnp.float32
    return {"float32": jnp.float32, "bfloat16": jnp.bfloat16}[name]


def create_state(model_cfg: RewardModelConfig, train_cfg: RewardTrainConfig) -> RewardTrainState:
    k_init, k_run = jax.random.split(jax.random.PRNGKey(train_cfg.seed))
    params = init_params(k_init, model_cfg)
    opt_state = make_optimizer(train_cfg).init(params)
    return RewardTrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=opt_state, rng=k_run)


@dataclasses.dataclass(frozen=True)
class _Setup:
    """Everything static about a train step; hashable so compiled steps are shared across trainers."""

    model_cfg: RewardModelConfig
    sampler_cfg: ClipSamplerConfig
    train_cfg: RewardTrainConfig
    dtype_name: str
    mesh: Any

    @property
    def model(self):
        impl = "hash" if self.train_cfg.dropout_rng == "hash" else "jax"
        return ReWiNDTransformer(self.model_cfg, dtype=jnp.dtype(self.dtype_name), dropout_impl=impl,
                                 attention=resolve_attention(self.train_cfg, self.mesh.devices.size))


def _shard_batch(setup: _Setup, batch):
    sharding = NamedSharding(setup.mesh, P(parallel.DATA_AXIS))
    return jax.tree_util.tree_map(lambda x: jax.lax.with_sharding_constraint(x, sharding), batch)


def _loss(setup: _Setup, params, batch, dropout_key, deterministic):
    pred = setup.model.apply({"params": params}, batch["frames"], batch["text"],
                             deterministic=deterministic, rngs={"dropout": dropout_key})
    if setup.train_cfg.loss_weighting == "release":
        loss = release_group_loss(pred, batch["progress"], batch["mask"], batch["oxe"], batch["rolled"],
                                  batch["mismatched"])
    else:
        loss = progress_loss(pred, batch["progress"], batch["mask"])
    return loss, pred


def _update(setup: _Setup, state: RewardTrainState, batch, rng, k_drop):
    """One gradient step on a given batch; ``rng`` becomes the state's next key."""
    (loss, pred), grads = jax.value_and_grad(functools.partial(_loss, setup), has_aux=True)(
        state.params, batch, k_drop, False)
    updates, opt_state = make_optimizer(setup.train_cfg).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    m = batch["mask"]
    metrics = {"train/loss": loss, "train/grad_norm": optax.tree.norm(grads),
               "train/pred_mean": jnp.sum(pred * m) / jnp.maximum(jnp.sum(m), 1.0)}
    return state.replace(step=state.step + 1, params=params, opt_state=opt_state, rng=rng), metrics


def _dropout_key(setup: _Setup, key):
    if setup.train_cfg.dropout_rng in ("rbg", "hash"):
        return jax.random.wrap_key_data(jax.random.bits(key, (4,), jnp.uint32), impl="rbg")
    return key


def _step(setup: _Setup, state: RewardTrainState, target, oxe):
    """Sample a batch on device, then one gradient step."""
    rng, k_batch, k_drop = jax.random.split(state.rng, 3)
    k_drop = _dropout_key(setup, k_drop)
    batch = _shard_batch(setup, sample_batch(k_batch, target, oxe, cfg=setup.sampler_cfg))
    return _update(setup, state, batch, rng, k_drop)


@functools.partial(jax.jit, static_argnames=("setup", "n"), donate_argnames=("state",))
def _train_n(state, target, oxe, *, setup: _Setup, n: int):
    """n train steps as one lax.scan; metrics are averaged over the n steps."""
    state, metrics = jax.lax.scan(lambda s, _: _step(setup, s, target, oxe), state, None, length=n)
    return state, jax.tree_util.tree_map(jnp.mean, metrics)


@functools.partial(jax.jit, static_argnames=("setup",))
def _eval_loss(params, key, arrays, *, setup: _Setup):
    batch = _shard_batch(setup, sample_batch(key, arrays, None, cfg=setup.sampler_cfg))
    return _loss(setup, params, batch, key, True)[0]


class RewardTrainer:
    """The compiled train/eval calls for one (model, sampler, optimiser, mesh) setting.

    ``train(state, n)`` runs n steps in one call; data arrays live on the devices (replicated), the
    sampled batch is sharded over the mesh's 'data' axis, parameters are replicated. Compiled steps are
    cached on the (hashable) setting, so several trainers with one setting compile once.
    """

    def __init__(self, model_cfg: RewardModelConfig, sampler_cfg: ClipSamplerConfig,
                 train_cfg: RewardTrainConfig, target: TrajectoryStore, oxe: TrajectoryStore | None = None,
                 mesh=None):
        if target.frame_dim != model_cfg.frame_dim or target.text_dim != model_cfg.text_dim:
            raise ValueError(
                f"target store has frame_dim={target.frame_dim}, text_dim={target.text_dim} but the model "
                f"expects frame_dim={model_cfg.frame_dim}, text_dim={model_cfg.text_dim} (model.frame_dim / "
                f"model.text_dim, --model.frame-dim / --model.text-dim)")
        if oxe is not None:
            target.check_compatible(oxe, "target vs OXE store")
        self.model_cfg, self.sampler_cfg, self.train_cfg = model_cfg, sampler_cfg, train_cfg
        self.mesh = mesh if mesh is not None else parallel.make_mesh(train_cfg.num_devices)
        rows = sampler_cfg.batch_size * (2 if sampler_cfg.roll_negatives else 1)
        if rows % self.mesh.devices.size:
            raise ValueError(f"batch of {rows} rows does not divide over {self.mesh.devices.size} devices")
        self.dtype = resolve_dtype(train_cfg.compute_dtype)
        self.setup = _Setup(model_cfg, sampler_cfg, train_cfg, jnp.dtype(self.dtype).name, self.mesh)
        rep = parallel.replicated(self.mesh)
        self.target = jax.device_put(target.device_arrays(), rep)
        self.oxe = None if oxe is None else jax.device_put(oxe.device_arrays(), rep)

    def init_state(self) -> RewardTrainState:
        return parallel.replicate(self.mesh, create_state(self.model_cfg, self.train_cfg))

    def place(self, state: RewardTrainState) -> RewardTrainState:
        return parallel.replicate(self.mesh, state)

    def train(self, state: RewardTrainState, n: int):
        """n steps in one compiled call -> (state, mean metrics as floats)."""
        state, metrics = _train_n(state, self.target, self.oxe, setup=self.setup, n=int(n))
        return state, {k: float(v) for k, v in metrics.items()}

    def evaluate(self, params, store: TrajectoryStore, seed: int = 12345, prefix: str = "eval") -> dict[str, float]:
        """Loss on fixed sampled batches and demo-alignment Spearman on the store's demos, as
        ``{prefix}/loss`` and ``{prefix}/demo_spearman`` ('val' for the validation split)."""
        arrays = jax.device_put(store.device_arrays(), parallel.replicated(self.mesh))
        keys = jax.random.split(jax.random.PRNGKey(seed), self.train_cfg.eval_batches)
        losses = [float(_eval_loss(params, k, arrays, setup=self.setup)) for k in keys]
        return {f"{prefix}/loss": float(np.mean(losses)),
                f"{prefix}/demo_spearman": demo_alignment_spearman(params, self.model_cfg, store, self.dtype)}


def _has_checkpoint(out_dir: str) -> bool:
    """Whether ``out_dir`` holds a finished orbax checkpoint (a step folder in checkpoints/last or best)."""
    for which in ("last", "best"):
        d = os.path.join(out_dir, "checkpoints", which)
        if os.path.isdir(d) and any(n.isdigit() for n in os.listdir(d)):
            return True
    return False


def train_reward(model_cfg: RewardModelConfig, sampler_cfg: ClipSamplerConfig, train_cfg: RewardTrainConfig,
                 target: TrajectoryStore, out_dir: str, *, oxe: TrajectoryStore | None = None,
                 eval_store: TrajectoryStore | None = None, val_store: TrajectoryStore | None = None,
                 resume: bool = False, run_config: dict | None = None, ignore_on_resume: tuple[str, ...] = (),
                 log_backend: str = "none", progress: bool = True, stop_after: int | None = None) -> dict:
    """The reward phase: train, evaluate every ``eval_every`` steps, keep the last and best checkpoints.

    Validation: ``val_store`` if given, else ``validation_split(target, train_cfg.val_holdout,
    train_cfg.seed)`` (its held-out demos are removed from the training data). 'best' is the checkpoint
    with the best ``train_cfg.best_metric`` on it; ``eval_store`` (e.g. unseen tasks) is only logged.
    ``run_config`` (JSON dict) is stored in ``out_dir/config.json`` with the split's description under
    "validation"; a resumed run must match it (but for the fields ``ignore_on_resume`` prefixes). A folder without any checkpoint (an attempt that failed
    before its first one) is not bound to its config.json: the run starts afresh there. ``stop_after``
    ends the loop early at that step (used to test kill-and-resume). Returns a summary.
    """

    if not train_cfg.best_metric.startswith("val/"):
        raise RewardSetupError(f"reward.best_metric: found {train_cfg.best_metric!r}, expected a validation metric "
                         "('val/demo_spearman' or 'val/loss'): a checkpoint is never selected on --data.eval, "
                         "the data it is then scored on")
    if val_store is None:
        target, val_store, validation = validation_split(target, train_cfg.val_holdout, train_cfg.seed)
        if validation["tasks_without_validation"]:
            print(f"[reward] validation: tasks {validation['tasks_without_validation']} have "
                  f"{train_cfg.val_holdout} demo(s) or fewer: they keep them all for training and have no "
                  "validation demo", file=sys.stderr)
        if val_store is None:
            print("[reward] no validation split (no task has enough demos to hold one out, or "
                  "reward.val_holdout=0): no 'best' checkpoint is kept; evaluations use 'last'", file=sys.stderr)
    else:
        check_validation_split(target, val_store, eval_store)
        validation = {"source": "validation store", "source_file": val_store.metadata.get("source_file"),
                      "tasks": list(val_store.task_names), "val_trajectories": val_store.num_trajectories}
    run_config = dict(run_config or {})
    # The configs this run uses (loaders rebuild the model and state from these two sections).
    run_config["model"] = config_to_json(model_cfg)
    run_config["reward"] = config_to_json(train_cfg)
    run_config["validation"] = json.loads(json.dumps(validation))
    # Which encoders made the training data (as the store records them): later phases refuse stores encoded
    # otherwise.
    run_config["data_metadata"] = {k: target.metadata.get(k) for k in ("frame_encoder", "text_encoder", "source")}
    run_config["data_metadata"]["frame_dtype"] = target.frame_dtype
    # Everything that can refuse the inputs runs before the run folder is touched.
    trainer = RewardTrainer(model_cfg, sampler_cfg, train_cfg, target, oxe)
    if val_store is not None:
        target.check_compatible(val_store, "training store vs validation store")
    if eval_store is not None:
        target.check_compatible(eval_store, "training store vs eval store")
    has_ckpt = _has_checkpoint(out_dir)
    if not resume and has_ckpt:
        raise CheckpointError(f"{out_dir}: already holds checkpoints; pass --resume to continue it "
                              "or choose another --out")
    cfg_path = os.path.join(out_dir, "config.json")
    if has_ckpt:
        saved_metric = str((read_config(out_dir).get("reward") or {}).get("best_metric", "val/"))
        if not saved_metric.startswith("val/"):
            raise CheckpointError(
                f"{cfg_path}: this run selects its best checkpoint on {saved_metric!r} (--data.eval, made before "
                "the validation split); it cannot continue under honest selection. Start a new --out (its last "
                "checkpoint still evaluates with --which last)")
    elif os.path.exists(cfg_path):
        # The config of an attempt that never saved a checkpoint binds nothing: the run starts afresh here.
        print(f"[reward] {cfg_path}: from an attempt without any checkpoint; replaced by this run's config",
              file=sys.stderr)
        os.replace(cfg_path, cfg_path + ".attempt")
    ckpt = RunCheckpoints(out_dir, run_config,
                          ignore_on_resume=("resume", "reward.steps_per_call", "reward.attention") + tuple(ignore_on_resume))
    if os.path.exists(cfg_path + ".attempt"):
        os.remove(cfg_path + ".attempt")
    state = trainer.init_state()
    start = 0
    if resume and ckpt.latest_step() is not None:
        state = trainer.place(ckpt.restore(state))
        start = int(state.step)
    logger = MetricsLogger(out_dir, resume_step=start if resume else None, backend=log_backend,
                           config=run_config)
    end = train_cfg.steps if stop_after is None else min(stop_after, train_cfg.steps)
    mode = "min" if train_cfg.best_metric.endswith("loss") else "max"
    bar = tqdm(total=train_cfg.steps, initial=start, disable=not progress, desc="reward", unit="step")
    step, last_eval, t0, metrics = start, {}, time.perf_counter(), {}
    while step < end:
        boundary = min(_next_multiple(step, train_cfg.eval_every), _next_multiple(step, train_cfg.log_every), end)
        n = min(train_cfg.steps_per_call, boundary - step)
        state, metrics = trainer.train(state, n)
        step += n
        bar.update(n)
        if step % train_cfg.log_every == 0 or step == end:
            logger.log(step, metrics, phase="reward")
            bar.set_postfix(loss=f"{metrics['train/loss']:.4f}")
        if step % train_cfg.eval_every == 0 or step == train_cfg.steps:
            last_eval = {}
            if val_store is not None:
                last_eval.update(trainer.evaluate(state.params, val_store, prefix="val"))
            if eval_store is not None:  # information only: never selects a checkpoint
                last_eval.update(trainer.evaluate(state.params, eval_store, prefix="eval"))
            if last_eval:
                logger.log(step, last_eval, phase="reward")
            if val_store is not None:
                if train_cfg.best_metric not in last_eval:
                    raise RewardSetupError(f"reward.best_metric: {train_cfg.best_metric!r} is not a validation metric "
                                     f"(found {sorted(k for k in last_eval if k.startswith('val/'))})")
                ckpt.maybe_save_best(step, state, last_eval[train_cfg.best_metric], mode=mode)
            ckpt.save_last(step, state)
    if step == end and ckpt.latest_step() != step:
        ckpt.save_last(step, state)
    best_step = ckpt.latest_step("best")
    bar.close()
    logger.close()
    ckpt.close()
    return {"step": step, "seconds": time.perf_counter() - t0, **last_eval,
            "best_step": best_step, "best_metric": train_cfg.best_metric if best_step is not None else None,
            "validation": validation["source"],
            "final_train_loss": metrics.get("train/loss") if step > start else None}


def _next_multiple(step: int, every: int) -> int:
    return (step // every + 1) * every


def load_reward_checkpoint(run_dir: str, which: str = "best"):
    """(params, RewardModelConfig, run config dict) from a reward run folder.

    which: "best" (chosen on the run's validation split; falls back to "last" when the run had none) or
    "last". ``describe_reward_checkpoint`` says which one (and which step) this restores.
    """
    cfg = read_config(run_dir)
    if "model" not in cfg:
        raise CheckpointError(f"{run_dir}/config.json: no 'model' section — not a reward run folder")
    model_cfg = config_from_json(RewardModelConfig, cfg["model"], f"{run_dir}/config.json: model")
    train_cfg = config_from_json(RewardTrainConfig, cfg.get("reward", {}), f"{run_dir}/config.json: reward")
    ckpt = RunCheckpoints(run_dir)
    if which == "best" and ckpt.latest_step("best") is None:
        which = "last"
    target = jax.device_get(create_state(model_cfg, train_cfg))
    state = ckpt.restore(target, which=which)
    ckpt.close()
    return state.params, model_cfg, cfg
