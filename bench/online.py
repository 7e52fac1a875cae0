"""Online-phase throughput: env steps/s end to end (env [+ render] + encode + act + episode-end labelling
+ SAC updates at UTD 4 per env step) with N workers, and where the time goes. Prints one JSON object.

    python bench/online.py --quick                                   # CPU: state encoder, tiny nets
    python bench/online.py --frame-encoder dinov2 --num-envs 16      # GPU: images + DINOv2-B/14

The reward and offline run folders are made on the fly (random-init reward model and IQL state with
the paper's sizes unless --quick), so nothing needs to be downloaded; DINOv2 uses random weights from a
ViT-B/14 config when no checkpoint is given (timing only). Warm start is 0; a warm-up run of 132 env
steps per env compiles every piece and fills the replay buffer with its first episodes, and the measured
run resumes it, so SAC updates run at every measured env step: the number is the steady-state cost of
fine-tuning (the JSON also counts the XLA compilations of the measured run: a few tiny ones restore
its partial episodes before its timed loop, none should come inside it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import jax
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def _random_dinov2_dir(path: str) -> str:
    """A ViT-B/14 DINOv2 checkpoint folder with random weights (config.json + model.safetensors)."""
    import torch  # noqa: F401  (transformers builds the random model)
    from transformers import Dinov2Config, Dinov2Model
    cfg = Dinov2Config(hidden_size=768, num_hidden_layers=12, num_attention_heads=12, intermediate_size=3072,
                       patch_size=14, image_size=518)
    Dinov2Model(cfg).save_pretrained(path, safe_serialization=True)
    return path


def make_runs(root: str, frame_name: str, frame_dim: int, quick: bool, hidden):
    from rewind_jax.checkpoint import RunCheckpoints, config_to_json
    from rewind_jax.reward.model import RewardModelConfig
    from rewind_jax.reward.trainer import RewardTrainConfig, create_state
    from rewind_jax.rl import iql
    model = (RewardModelConfig(frame_dim=frame_dim, d_model=64, num_heads=2, num_layers=1, ff_dim=128, head_dim=32)
             if quick else RewardModelConfig(frame_dim=frame_dim))
    tc = RewardTrainConfig()
    r_dir, o_dir = os.path.join(root, "r"), os.path.join(root, "o")
    ck = RunCheckpoints(r_dir, {"model": config_to_json(model), "reward": config_to_json(tc),
                                "data_metadata": {"frame_encoder": frame_name, "text_encoder": "minilm-l6-meanpool"}})
    ck.save_last(0, create_state(model, tc))
    ck.close()
    obs_dim = 384 + frame_dim + 4
    icfg = iql.IQLConfig(hidden_dims=hidden)
    ck = RunCheckpoints(o_dir, {"iql": config_to_json(icfg), "offline_dims": {
        "obs_dim": obs_dim, "act_dim": 4, "obs_layout": {"instruction": 384, "frame": frame_dim, "proprio": 4}}})
    ck.save_last(0, {"iql": iql.create(jax.random.PRNGKey(0), obs_dim, 4, icfg), "rng": jax.random.PRNGKey(0)})
    ck.close()
    return r_dir, o_dir, model


def random_instruction_store(root: str, frame_name: str, frame_dim: int, task: str) -> str:
    """A TrajectoryStore holding a random (seeded) 384-D embedding of ``task``'s canonical instruction,
    labelled as MiniLM's, so the online loop runs without the text encoder's weights (timing only: the
    instruction is embedded once per run)."""
    from rewind_jax.data.metaworld import load_instructions
    from rewind_jax.data.store import TrajectoryStore
    text = load_instructions()["tasks"][task]["canonical"]
    emb = np.random.default_rng(0).normal(size=(1, 384)).astype(np.float32)
    path = os.path.join(root, "instructions.emb.h5")
    TrajectoryStore.build([np.zeros((3, frame_dim), np.float32)], [task], {task: emb}, {task: [text]},
                          metadata={"frame_encoder": frame_name, "text_encoder": "minilm-l6-meanpool"}).save(path)
    return path


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="CPU-sized: tiny nets and reward model, few steps")
    p.add_argument("--frame-encoder", choices=("state", "dinov2"), default="state")
    p.add_argument("--dinov2-path", default=None, help="DINOv2 checkpoint dir (default: random ViT-B/14 weights)")
    p.add_argument("--dtype", default="float32", help="DINOv2 compute dtype (float32 | bfloat16)")
    p.add_argument("--num-envs", type=int, default=None)
    p.add_argument("--num-workers", type=int, default=None)
    p.add_argument("--steps", type=int, default=None, help="env steps measured (after a warm-up run)")
    p.add_argument("--sync-timing", action="store_true", help="block after each phase (exact split, no overlap)")
    p.add_argument("--random-text", action="store_true",
                   help="random instruction embedding instead of MiniLM (machines without its weights)")
    p.add_argument("--fused", action=argparse.BooleanOptionalAction, default=True,
                   help="SACConfig.fused_optimizer (--no-fused: per-leaf Adam)")
    p.add_argument("--out", default=None, help="also write the JSON here")
    a = p.parse_args(argv)

    from rewind_jax.envs.metaworld import MetaWorldConfig
    from rewind_jax.rl.online import OnlineConfig, train_online
    from rewind_jax.rl.sac import SACConfig

    t_setup = time.perf_counter()
    n_envs = a.num_envs or (2 if a.quick else 16)
    # episodes last 128 steps (no success with an untrained policy): updates start once the first end
    steps = a.steps or (384 * n_envs if a.quick else 640 * n_envs)
    hidden = (64, 64) if a.quick else (768, 512, 256)
    tmp = tempfile.mkdtemp(prefix="bench_online_")
    path = a.dinov2_path
    if a.frame_encoder == "dinov2":
        from rewind_jax.encoders import load_frame_encoder
        if path is None:
            path = _random_dinov2_dir(os.path.join(tmp, "dinov2"))
        fe = load_frame_encoder("dinov2", path, a.dtype)
        frame_name, frame_dim = fe.name, fe.dim
    else:
        frame_name, frame_dim = "state-pad-768", 768
    r_dir, o_dir, model = make_runs(tmp, frame_name, frame_dim, a.quick, hidden)
    instr_store = random_instruction_store(tmp, frame_name, frame_dim, "reach-wall") if a.random_text else None
    sac_cfg = SACConfig(hidden_dims=hidden, batch_size=64 if a.quick else 256, fused_optimizer=a.fused)
    env_cfg = MetaWorldConfig()
    # The measured phase resumes the warm-up run from its last checkpoint, so its replay buffer already
    # holds the warm-up's episodes and SAC updates run at every one of its env steps (a fresh run would
    # do none until its first episodes end, 128 steps per env in). One replay capacity for both phases.
    warm_total = 132 * n_envs
    capacity = max(warm_total + steps, 1024)
    run_dir = os.path.join(tmp, "run")
    compiles = {"n": 0}

    def _on_event(event, duration, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles["n"] += 1

    jax.monitoring.register_event_duration_secs_listener(_on_event)
    results = {}
    t_start = time.perf_counter()
    print(f"[online bench] setup done in {t_start - t_setup:.0f}s; warm-up {warm_total} env steps, then {steps} "
          "resumed from it", file=sys.stderr, flush=True)
    total = warm_total + steps  # one config for both (a resumed run must have its run's config)
    cfg = OnlineConfig(task="reach-wall", env_steps=total, warm_start_steps=0, num_envs=n_envs,
                       num_workers=a.num_workers, eval_episodes=0, log_every=total, ckpt_every=10 * total,
                       replay_capacity=capacity, frame_encoder=a.frame_encoder,
                       frame_encoder_path=path, frame_encoder_dtype=a.dtype, sync_timing=a.sync_timing,
                       instruction_store=instr_store)
    for phase in ("warmup", "measure"):  # the warm-up compiles every piece
        t0, c0 = time.perf_counter(), compiles["n"]
        s = train_online(None, r_dir, o_dir, sac_cfg, cfg, run_dir, resume=phase == "measure", progress=False,
                         env_config=env_cfg, stop_after=warm_total if phase == "warmup" else None)
        results[phase] = (time.perf_counter() - t0, s, compiles["n"] - c0)
        done = s["env_step"] - (results["warmup"][1]["env_step"] if phase == "measure" else 0)
        print(f"[online bench] {phase}: {done} env steps in {results[phase][0]:.0f}s "
              f"({done / max(s['seconds'], 1e-9):.1f} env steps/s in the loop, {results[phase][2]} compilations)",
              file=sys.stderr, flush=True)
    wall, s, measure_compiles = results["measure"]
    warm = results["warmup"][1]
    measured_steps, measured_updates = s["env_step"] - warm["env_step"], s["updates"] - warm["updates"]
    if measured_updates == 0:
        raise SystemExit("online bench: the measured phase ran no SAC update (empty replay after the warm-up?)")
    timing = s["timing"]
    loop_s = s["seconds"]
    out = {
        "bench": "online", "device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(),
        "cpu_count": os.cpu_count(), "frame_encoder": frame_name, "dtype": a.dtype, "num_envs": n_envs,
        "num_workers": a.num_workers, "render": a.frame_encoder == "dinov2", "env_steps": measured_steps,
        "updates": measured_updates, "utd": sac_cfg.utd, "hidden_dims": list(hidden), "batch_size": sac_cfg.batch_size,
        "reward_model_params": "paper (13.3M)" if not a.quick else "tiny", "sync_timing": a.sync_timing,
        "instruction": "random embedding" if a.random_text else "MiniLM-L6", "fused_optimizer": a.fused,
        "loop_seconds": loop_s, "env_steps_per_s": measured_steps / loop_s, "updates_per_s": measured_updates / loop_s,
        "updates_per_env_step": measured_updates / measured_steps, "compilations_in_measured_run": measure_compiles,
        "wall_seconds_incl_setup": wall,
        "time_split_s": timing, "time_split_frac": {k: v / max(sum(timing.values()), 1e-9) for k, v in timing.items()},
        "minutes_per_100k_env_steps": 100_000 / (measured_steps / loop_s) / 60,
        "note": ("without --sync-timing, device work overlaps env stepping and is charged to whichever phase "
                 "waits for it next (usually 'act')"),
    }
    text = json.dumps(out, indent=2)
    print(text)
    if a.out:
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        with open(a.out, "w") as f:
            f.write(text + "\n")
    return out


if __name__ == "__main__":
    main()
