"""Fused causal self-attention with counter-hash dropout for the reward model: Pallas Triton kernels.

The reward model's sequences are short (1 text + 16 frame tokens), so one kernel program holds a whole
(sequence, head): scores, softmax, dropout and both products stay on chip, forward and backward. The kernel
reads q, k and v straight out of the in-projection's (B, N, 3 * D) output and writes the output as (B, N, D)
and the gradient as (B, N, 3 * D), so none of the head transposes and the (dq, dk, dv) concatenation that
the einsum attention costs in XLA are left. Dropout on the attention weights uses the same counter hash as
``model.hash_keep_mask`` over the (B, H, N, N) weights, so a model computes the same masks with either
attention implementation.

``interpret=True`` runs the kernels' bodies with jax ops (on a CPU): tests compare both directions
with the einsum attention there.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from rewind_jax import pallas_triton
from rewind_jax.pallas_triton import plgpu


def lowbias32(x: jax.Array) -> jax.Array:
    """A 32-bit integer mixing bijection (C. Wellons' "lowbias32"): neighbouring inputs, unrelated outputs."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def keep_threshold(rate: float) -> int:
    """Elements whose hash is >= this uint32 are kept (dropout ``rate``)."""
    return min(round(rate * 2 ** 32), 2 ** 32 - 1)


def _pow2(n: int) -> int:
    return max(16, 1 << (n - 1).bit_length())


def _tiles(q_ref, k_ref, v_ref, seeds_ref, *, n: int, num_heads: int, rate: float, scale: float):
    """Shared by both kernels: this program's q, k, v tiles (P, hd), the softmax p (P, P) in float32, and
    the dropout keep mask (None without dropout). Rows/columns >= n are padding (zeros, masked)."""
    bi, hi = pl.program_id(0), pl.program_id(1)
    P = _pow2(n)
    rows = jnp.arange(P)
    row_ok = (rows < n)[:, None]
    q, k, v = (plgpu.load(r.at[pl.ds(0, P), :], mask=row_ok, other=0.0) for r in (q_ref, k_ref, v_ref))
    prec = None if q.dtype != jnp.float32 else jax.lax.Precision.HIGHEST
    s = jnp.dot(q, k.T, precision=prec, preferred_element_type=jnp.float32) * scale
    allowed = (rows[None, :] <= rows[:, None]) & (rows[None, :] < n)  # causal, real keys only
    s = jnp.where(allowed, s, -jnp.inf)
    e = jnp.exp(s - s.max(axis=1, keepdims=True))
    p = e / e.sum(axis=1, keepdims=True)
    keep = None
    if rate > 0.0:
        base = (bi.astype(jnp.uint32) * jnp.uint32(num_heads) + hi.astype(jnp.uint32)) * jnp.uint32(n * n)
        idx = base + (rows[:, None] * n + rows[None, :]).astype(jnp.uint32)
        h = lowbias32(lowbias32(idx ^ seeds_ref[0]) + seeds_ref[1])
        keep = h >= jnp.uint32(keep_threshold(rate))
    return q, k, v, p, keep, prec, row_ok


def _drop(x, keep, rate):
    return x if keep is None else jnp.where(keep, x * (1.0 / (1.0 - rate)), 0.0)


def _fwd_kernel(q_ref, k_ref, v_ref, seeds_ref, o_ref, *, n, num_heads, rate, scale):
    q, k, v, p, keep, prec, row_ok = _tiles(q_ref, k_ref, v_ref, seeds_ref, n=n, num_heads=num_heads,
                                            rate=rate, scale=scale)
    o = jnp.dot(_drop(p, keep, rate).astype(v.dtype), v, precision=prec, preferred_element_type=jnp.float32)
    plgpu.store(o_ref.at[pl.ds(0, o.shape[0]), :], o.astype(o_ref.dtype), mask=row_ok)


def _bwd_kernel(q_ref, k_ref, v_ref, seeds_ref, do_ref, dqkv_ref, *, n, num_heads, rate, scale):
    q, k, v, p, keep, prec, row_ok = _tiles(q_ref, k_ref, v_ref, seeds_ref, n=n, num_heads=num_heads,
                                            rate=rate, scale=scale)
    P, hd = q.shape
    do = plgpu.load(do_ref.at[pl.ds(0, P), :], mask=row_ok, other=0.0)
    dt = q.dtype
    dot = functools.partial(jnp.dot, precision=prec, preferred_element_type=jnp.float32)
    dv = dot(_drop(p, keep, rate).astype(dt).T, do)
    dp = _drop(dot(do, v.T), keep, rate)
    ds = p * (dp - (dp * p).sum(axis=1, keepdims=True))
    dq = dot(ds.astype(dt), k) * scale
    dk = dot(ds.astype(dt).T, q) * scale
    bi, hi = pl.program_id(0), pl.program_id(1)
    d = num_heads * hd
    for which, g in enumerate((dq, dk, dv)):  # straight into the (B, N, 3 * D) in-projection gradient
        plgpu.store(dqkv_ref.at[bi, pl.ds(0, P), pl.ds(which * d + hi * hd, hd)], g.astype(dqkv_ref.dtype),
                    mask=row_ok)


def _specs(n, num_heads, hd):
    qkv = [pl.BlockSpec((None, n, hd), functools.partial(lambda w, bi, hi: (bi, 0, w * num_heads + hi), w))
           for w in range(3)]
    seeds = pl.BlockSpec((2,), lambda bi, hi: (0,))
    per_head = pl.BlockSpec((None, n, hd), lambda bi, hi: (bi, 0, hi))
    return qkv, seeds, per_head


def _call(kernel, qkv, seeds, extra, out_shape, out_spec, *, num_heads, rate, interpret, num_warps, name):
    b, n, three_d = qkv.shape
    hd = three_d // (3 * num_heads)
    qkv_specs, seeds_spec, per_head = _specs(n, num_heads, hd)
    kern = functools.partial(kernel, n=n, num_heads=num_heads, rate=float(rate), scale=hd ** -0.5)
    return pl.pallas_call(
        kern, grid=(b, num_heads),
        in_specs=qkv_specs + [seeds_spec] + [per_head] * len(extra),
        out_specs=out_spec(per_head), out_shape=out_shape,
        compiler_params=plgpu.CompilerParams(num_warps=num_warps, num_stages=1),
        interpret=interpret, name=name,
    )(qkv, qkv, qkv, seeds, *extra)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4, 5))
def _attention(qkv, seeds, num_heads, rate, interpret, num_warps):
    b, n, three_d = qkv.shape
    return _call(_fwd_kernel, qkv, seeds, (), jax.ShapeDtypeStruct((b, n, three_d // 3), qkv.dtype),
                 lambda per_head: per_head, num_heads=num_heads, rate=rate, interpret=interpret,
                 num_warps=num_warps, name="reward_attention_fwd")


def _attention_fwd(qkv, seeds, num_heads, rate, interpret, num_warps):
    return _attention(qkv, seeds, num_heads, rate, interpret, num_warps), (qkv, seeds)


def _attention_bwd(num_heads, rate, interpret, num_warps, res, do):
    qkv, seeds = res
    whole = pl.BlockSpec(qkv.shape, lambda bi, hi: (0, 0, 0))
    dqkv = _call(_bwd_kernel, qkv, seeds, (do,), jax.ShapeDtypeStruct(qkv.shape, qkv.dtype),
                 lambda per_head: whole, num_heads=num_heads, rate=rate, interpret=interpret,
                 num_warps=num_warps, name="reward_attention_bwd")
    return dqkv, None


_attention.defvjp(_attention_fwd, _attention_bwd)


def fused_causal_attention(qkv: jax.Array, seeds: jax.Array, *, num_heads: int, rate: float = 0.0,
                           interpret: bool = False, num_warps: int = 4) -> jax.Array:
    """Causal multi-head attention with dropout ``rate`` on the weights, differentiable in ``qkv``.

    qkv (B, N, 3 * D): the in-projection output, laid out as (B, N, 3, H, hd) (q, k, v, then heads);
    seeds (2,) uint32: the dropout hash seeds (ignored when rate is 0) -> (B, N, D), heads laid out as
    (B, N, H, hd). Equals einsum attention with softmax in float32 and keep mask
    ``model.hash_keep_mask(seeds, (B, H, N, N), rate)``. Requires hd a power of 2 >= 16 and N <= 128.
    """
    b, n, three_d = qkv.shape
    if three_d % (3 * num_heads):
        raise ValueError(f"fused attention: last dim {three_d}, expected a multiple of 3 x {num_heads} heads")
    hd = three_d // (3 * num_heads)
    pallas_triton.require("fused attention", "attention='xla'")
    pallas_triton.check_tile("fused attention", "head dim", hd, "attention='xla'")
    if n > 128:
        raise ValueError(f"fused attention: {n} tokens, expected <= 128 (one tile per sequence); use 'xla'")
    if b * num_heads * n * n >= 2 ** 32:
        raise ValueError(f"fused attention: {b * num_heads * n * n} attention weights, expected < 2^32")
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"fused attention: dropout rate {rate}, expected in [0, 1)")
    seeds = jnp.asarray(seeds, jnp.uint32).reshape(2)
    return _attention(qkv, seeds, int(num_heads), float(rate), bool(interpret), int(num_warps))
