"""Fused (flash) self-attention for the frozen encoders: a Pallas Triton kernel, forward only.

Why: in float32, XLA computes attention as two cuBLAS batched matmuls around a softmax, writing and
re-reading the (B, H, N, N) scores in HBM (3.2 MB per image per layer for DINOv2-B/14 at 224), and cuDNN's
fused attention takes 16-bit inputs only. This kernel keeps one (block_q, block_k) tile of scores on chip
(FlashAttention's online softmax), and takes the matmul algorithm as an argument: on a GPU the float32
default is 3xTF32 (``tf32x3``: a * b as big*big + big*small + small*big on TF32 tensor cores, float32
accumulation), which is what PyTorch's memory-efficient SDPA kernel uses for float32 on sm80+ (CUTLASS's
OpMultiplyAddFastF32), so our float32 numbers are computed the way the PyTorch reference computes them.

``interpret=True`` runs the same kernel body with jax ops (on a CPU): tests check it against
``einsum_attention`` there.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from rewind_jax import pallas_triton
from rewind_jax.pallas_triton import plgpu

PRECISIONS = {
    "ieee": jax.lax.DotAlgorithmPreset.F32_F32_F32,  # full float32 products
    "tf32x3": jax.lax.DotAlgorithmPreset.TF32_TF32_F32_X3,  # error-compensated TF32 (GPU only)
    "native": None,  # the input dtype's own tensor-core path (bfloat16 / float16 inputs)
}


def _kernel(q_ref, k_ref, v_ref, o_ref, *, seq_len: int, block_q: int, block_k: int, scale: float,
            precision):
    """One (query block, batch, head): refs are (N, D) views of one sequence and head."""
    iq = pl.program_id(0)
    rows = iq * block_q + jnp.arange(block_q)
    q = plgpu.load(q_ref.at[pl.ds(iq * block_q, block_q), :], mask=(rows < seq_len)[:, None], other=0.0)
    d = q.shape[-1]

    def body(j, carry):
        acc, m, l = carry
        cols = j * block_k + jnp.arange(block_k)
        col_ok = cols < seq_len
        k = plgpu.load(k_ref.at[pl.ds(j * block_k, block_k), :], mask=col_ok[:, None], other=0.0)
        v = plgpu.load(v_ref.at[pl.ds(j * block_k, block_k), :], mask=col_ok[:, None], other=0.0)
        s = jnp.dot(q, k.T, precision=precision, preferred_element_type=jnp.float32) * scale
        s = jnp.where(col_ok[None, :], s, -jnp.inf)
        m_new = jnp.maximum(m, s.max(axis=1))
        corr = jnp.exp(m - m_new)
        p = jnp.exp(s - m_new[:, None])
        l = corr * l + p.sum(axis=1)
        pv = jnp.dot(p.astype(v.dtype), v, precision=precision, preferred_element_type=jnp.float32)
        return corr[:, None] * acc + pv, m_new, l

    init = (jnp.zeros((block_q, d), jnp.float32), jnp.full((block_q,), -jnp.inf, jnp.float32),
            jnp.zeros((block_q,), jnp.float32))
    acc, _, l = jax.lax.fori_loop(0, pl.cdiv(seq_len, block_k), body, init)
    plgpu.store(o_ref.at[pl.ds(iq * block_q, block_q), :], (acc / l[:, None]).astype(o_ref.dtype),
                mask=(rows < seq_len)[:, None])


@functools.partial(jax.jit, static_argnames=("scale", "precision", "block_q", "block_k", "num_warps",
                                             "num_stages", "interpret"))
def flash_attention(q, k, v, *, scale: float, precision: str = "tf32x3", block_q: int = 64, block_k: int = 64,
                    num_warps: int = 4, num_stages: int = 2, interpret: bool = False):
    """softmax(q k^T * scale) v without materialising the scores.

    q, k, v: (B, N, H, D) with D a power of 2 >= 16 (any N: the last blocks are masked) -> (B, N, H, D) in
    q's dtype. ``precision``: 'tf32x3' (float32 inputs on a GPU), 'ieee' (exact float32 products), or
    'native' (16-bit inputs). Softmax statistics and accumulation are float32.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"flash attention: precision {precision!r}, expected one of {sorted(PRECISIONS)}")
    b, n, h, d = q.shape
    if k.shape != q.shape or v.shape != q.shape:
        raise ValueError(f"flash attention: q, k, v shapes {q.shape}, {k.shape}, {v.shape}, expected equal")
    pallas_triton.require("flash attention", "attention='xla'")
    pallas_triton.check_tile("flash attention", "head dim", d, "attention='xla' for this model")
    for name, blk in (("block_q", block_q), ("block_k", block_k)):
        pallas_triton.check_tile("flash attention", name, blk, "another block size")
    kernel = functools.partial(_kernel, seq_len=n, block_q=block_q, block_k=block_k, scale=float(scale),
                               precision=PRECISIONS[precision])
    seq = pl.BlockSpec((None, n, None, d), lambda i, bi, hi: (bi, 0, hi, 0))
    return pl.pallas_call(
        kernel,
        grid=(pl.cdiv(n, block_q), b, h),
        in_specs=[seq, seq, seq],
        out_specs=seq,
        out_shape=jax.ShapeDtypeStruct(q.shape, q.dtype),
        compiler_params=plgpu.CompilerParams(num_warps=num_warps, num_stages=num_stages),
        interpret=interpret,
        name="encoder_flash_attention",
    )(q, k, v)


def einsum_attention(q, k, v, *, scale: float, precision=None):
    """The same product as two einsums around a float32 softmax (DINOv2's attention='xla'); XLA writes the
    (B, H, N, N) scores to memory."""
    s = jnp.einsum("bqhd,bkhd->bhqk", q, k, precision=precision) * scale
    p = jax.nn.softmax(s.astype(jnp.float32), axis=-1).astype(q.dtype)  # softmax in float32 for 16-bit inputs
    return jnp.einsum("bhqk,bkhd->bqhd", p, v, precision=precision)


__all__ = ["flash_attention", "einsum_attention", "PRECISIONS"]
