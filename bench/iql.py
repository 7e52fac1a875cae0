"""IQL offline throughput: updates/s of ``iql.update_n`` (on-device minibatch sampling + update, n per
compiled call) at batch 256 with the paper networks (MLP 768-512-256, obs 384 + 768 + 4 = 1156, action 4)
and 10 critics (2 sampled). Target on one H100: >= 2000 updates/s. Writes JSON with the device.

    python bench/iql.py [--quick] [--out bench/out/iql.json]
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
from _common import compiled_op_count, device_info, kernel_summary, trace_call, write_result
import jax.numpy as jnp

from rewind_jax.rl import iql




def synthetic_dataset(key, n, obs_dim, act_dim):
    k = jax.random.split(key, 5)
    return {
        "obs": jax.random.normal(k[0], (n, obs_dim)), "actions": jnp.tanh(jax.random.normal(k[1], (n, act_dim))),
        "rewards": jax.random.uniform(k[2], (n,)), "next_obs": jax.random.normal(k[3], (n, obs_dim)),
        "dones": (jax.random.uniform(k[4], (n,)) < 0.01).astype(jnp.float32),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="small dataset and few updates (CPU smoke run)")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--num-critics", type=int, default=10)
    ap.add_argument("--dataset-size", type=int, default=50_000, help="rows (MetaWorld: 20 tasks x 5 demos x ~100 steps x 5 instructions)")
    ap.add_argument("--updates-per-call", type=int, default=1000)
    ap.add_argument("--calls", type=int, default=5)
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"], help="matmul compute dtype")
    ap.add_argument("--variants", default="default",
                    help="comma list of base (per-leaf Adam, no unroll, separate passes) | fused | unrollN | merged "
                         "(actor, critics and targets in one pass) | mergedactor (actor and critics) | shared (critic matmuls "
                         "against transposed kernels, critic_broadcast_inputs=False), joined by +, e.g. "
                         "fused+unroll4+merged; default = IQLConfig's defaults")
    ap.add_argument("--op-count", action="store_true",
                    help="also compile one update alone and record its working HLO op count (one more compile)")
    ap.add_argument("--trace-dir", default=None, help="also profile 100 updates of each variant into this folder")
    ap.add_argument("--out", default="bench/out/iql.json")
    args = ap.parse_args()
    rows = [run_variant(args, v) for v in args.variants.split(",")]
    best = max(rows, key=lambda r: r["updates_per_s"])
    write_result({**best, "variants": rows, "xla_flags": os.environ.get("XLA_FLAGS", "")}, args.out)


def parse_variant(v: str) -> dict:
    if v == "default":
        return {}
    kw = {"fused_optimizer": False, "scan_unroll": 1, "merged_passes": "none"}
    for part in v.split("+"):
        if part == "fused":
            kw["fused_optimizer"] = True
        elif part in ("merged", "mergedactor"):
            kw["merged_passes"] = "actor+targets" if part == "merged" else "actor"
        elif part == "shared":
            kw["critic_broadcast_inputs"] = False
        elif part.startswith("unroll"):
            kw["scan_unroll"] = int(part[len("unroll"):])
        elif part != "base":
            raise SystemExit(f"--variants: unknown part {part!r} in {v!r}")
    return kw


def run_variant(args, variant: str) -> dict:
    obs_dim, act_dim = 384 + 768 + 4, 4
    n_rows = 2_000 if args.quick else args.dataset_size
    per_call = 10 if args.quick else args.updates_per_call
    calls = 2 if args.quick else args.calls

    cfg = iql.IQLConfig(batch_size=args.batch, num_critics=args.num_critics, compute_dtype=args.dtype,
                        **parse_variant(variant))
    data = synthetic_dataset(jax.random.PRNGKey(0), n_rows, obs_dim, act_dim)
    state = iql.create(jax.random.PRNGKey(1), obs_dim, act_dim, cfg)
    t = time.perf_counter()
    state, m = iql.update_n(state, jax.random.PRNGKey(2), data, per_call)
    jax.block_until_ready(m)
    first = time.perf_counter() - t
    t = time.perf_counter()
    for i in range(calls):
        state, m = iql.update_n(state, jax.random.PRNGKey(3 + i), data, per_call)
    jax.block_until_ready(m)
    dt = time.perf_counter() - t
    ups = calls * per_call / dt
    result = {
        "device": device_info(), "batch": args.batch, "num_critics": cfg.num_critics,
        "critics_sampled": cfg.critics_sampled, "hidden_dims": list(cfg.hidden_dims), "obs_dim": obs_dim,
        "act_dim": act_dim, "dataset_rows": n_rows, "updates_per_call": per_call, "calls": calls,
        "first_call_s_incl_compile": first, "updates_per_s": ups, "seconds_per_100k_updates": 1e5 / ups,
        "target_updates_per_s_h100": 2000, "quick": args.quick, "compute_dtype": args.dtype,
        "final_critic_loss": float(m["critic_loss"][-1]), "variant": variant,
    }
    result["merged_passes"] = iql.merged_passes(cfg)
    if args.op_count:
        one = iql.update.lower(state, jax.random.PRNGKey(98), iql.sample_batch(jax.random.PRNGKey(97), data, args.batch))
        result["update_compiled_ops"] = compiled_op_count(one.compile())  # one update, outside the scan
    if args.trace_dir:
        holder = {"s": state}

        def hundred():
            holder["s"], m_ = iql.update_n(holder["s"], jax.random.PRNGKey(99), data, 100)
            return m_
        jax.block_until_ready(hundred())
        path = trace_call(hundred, os.path.join(args.trace_dir, variant))
        result["profile"] = kernel_summary(path, per=100) if path else {"error": "no trace written"}
    print(variant, round(ups, 1), "updates/s", flush=True)
    return result


if __name__ == "__main__":
    main()
