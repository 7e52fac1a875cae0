"""SAC update throughput at utd 4: ``sac.update`` calls/s (4 critic steps as one lax.scan + one actor and
temperature step), batch 256, paper networks (MLP 768-512-256 with LayerNorm, obs 1156, action 4),
10 critics (2 sampled). Reported alone and with the replay sample (utd x batch rows from a device
ring buffer) that precedes it in the online loop. Writes JSON with the device.

    python bench/sac_update.py [--quick] [--out bench/out/sac_update.json]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax
from _common import device_info, write_result
import jax.numpy as jnp

from rewind_jax.rl import replay, sac




def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="small buffer and few updates (CPU smoke run)")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--utd", type=int, default=4)
    ap.add_argument("--num-critics", type=int, default=10)
    ap.add_argument("--capacity", type=int, default=100_000, help="replay rows (the paper's 100k env steps)")
    ap.add_argument("--updates", type=int, default=500)
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"], help="matmul compute dtype")
    ap.add_argument("--fused", action=argparse.BooleanOptionalAction, default=True,
                    help="fused (raveled) Adam: SACConfig.fused_optimizer (--no-fused: per-leaf Adam)")
    ap.add_argument("--broadcast-inputs", action=argparse.BooleanOptionalAction, default=True,
                    help="SACConfig.critic_broadcast_inputs (--no-broadcast-inputs: one matmul against transposed kernels)")
    ap.add_argument("--out", default="bench/out/sac_update.json")
    args = ap.parse_args()
    obs_dim, act_dim = 384 + 768 + 4, 4
    capacity = 2_000 if args.quick else args.capacity
    updates = 5 if args.quick else args.updates

    cfg = sac.SACConfig(batch_size=args.batch, utd=args.utd, num_critics=args.num_critics, compute_dtype=args.dtype,
                        fused_optimizer=args.fused, critic_broadcast_inputs=args.broadcast_inputs)
    state = sac.create(jax.random.PRNGKey(0), obs_dim, act_dim, cfg)
    buf = replay.create(capacity, obs_dim, act_dim)
    chunk = min(1000, capacity)
    ks = jax.random.split(jax.random.PRNGKey(1), 4)
    rows = {"obs": jax.random.normal(ks[0], (chunk, obs_dim)), "actions": jnp.tanh(jax.random.normal(ks[1], (chunk, act_dim))),
            "rewards": jax.random.uniform(ks[2], (chunk,)), "next_obs": jax.random.normal(ks[3], (chunk, obs_dim)),
            "dones": jnp.zeros(chunk)}
    for _ in range(capacity // chunk):
        buf = replay.insert(buf, rows, chunk)

    draw = jax.jit(lambda b, k: sac.as_utd_batches(replay.sample(b, k, cfg.utd * cfg.batch_size), cfg.utd))
    batches = draw(buf, jax.random.PRNGKey(2))
    t = time.perf_counter()
    state, m = sac.update(state, jax.random.PRNGKey(3), batches)
    jax.block_until_ready(m)
    first = time.perf_counter() - t

    def run(with_sample):
        nonlocal state
        b = batches
        t = time.perf_counter()
        for i in range(updates):
            if with_sample:
                b = draw(buf, jax.random.PRNGKey(10 + i))
            state, m = sac.update(state, jax.random.PRNGKey(1000 + i), b)
        jax.block_until_ready(m)
        return updates / (time.perf_counter() - t), m

    ups, _ = run(False)
    ups_sampled, m = run(True)
    result = {
        "device": device_info(), "batch": cfg.batch_size, "utd": cfg.utd, "num_critics": cfg.num_critics,
        "critics_sampled": cfg.critics_sampled, "hidden_dims": list(cfg.hidden_dims), "obs_dim": obs_dim,
        "act_dim": act_dim, "replay_capacity": capacity, "updates": updates,
        "first_update_s_incl_compile": first,
        "updates_per_s": ups, "critic_steps_per_s": ups * cfg.utd,
        "updates_per_s_with_replay_sample": ups_sampled,
        "seconds_per_100k_env_steps_of_updates": 1e5 / ups_sampled, "quick": args.quick, "compute_dtype": args.dtype,
        "final_critic_loss": float(m["critic_loss"]), "fused_optimizer": args.fused, "critic_broadcast_inputs": args.broadcast_inputs,
    }
    write_result(result, args.out)


if __name__ == "__main__":
    main()
