"""Without Pallas' Triton backend (deprecated since JAX 0.11) the opt-in kernels fail by name and the
einsum attention, the default, still runs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rewind_jax import pallas_triton
from rewind_jax.encoders.attention import einsum_attention, flash_attention
from rewind_jax.reward.attention import fused_causal_attention
from rewind_jax.reward.model import ReWiNDTransformer, RewardModelConfig


def test_kernels_without_the_triton_backend_name_the_fallback(monkeypatch):
    monkeypatch.setattr(pallas_triton, "plgpu", None)
    # a shape no other test traces, so the jitted flash_attention traces again and meets the check
    q = jnp.ones((1, 3, 1, 16))
    with pytest.raises(RuntimeError, match=r"flash attention: needs jax.experimental.pallas.triton.*use attention='xla'"):
        flash_attention(q, q, q, scale=0.25, interpret=True)
    with pytest.raises(RuntimeError, match=r"fused attention: needs jax.experimental.pallas.triton.*use attention='xla'"):
        fused_causal_attention(jnp.ones((1, 3, 48)), jnp.zeros(2, jnp.uint32), num_heads=1, interpret=True)
    # the default attention does not touch the backend
    np.testing.assert_allclose(einsum_attention(q, q, q, scale=0.25), q)
    cfg = RewardModelConfig(frame_dim=8, text_dim=8, d_model=32, num_heads=2, num_layers=1, ff_dim=64, head_dim=16, num_frames=4)
    model = ReWiNDTransformer(cfg, attention="xla")
    params = model.init(jax.random.key(0), jnp.zeros((2, 4, 8)), jnp.zeros((2, 8)))
    assert model.apply(params, jnp.zeros((2, 4, 8)), jnp.zeros((2, 8))).shape == (2, 4)


def test_tile_check():
    pallas_triton.check_tile("k", "block", 64, "x")
    for bad in (8, 24, 0):
        with pytest.raises(ValueError, match=f"k: block {bad}, expected a power of 2 >= 16; use x"):
            pallas_triton.check_tile("k", "block", bad, "x")


# the kernels' Pallas -> Triton IR lowering runs on a CPU machine too (cross-platform lowering for CUDA):
# what is left untested without a GPU is XLA's Triton -> PTX compile and the timing
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_kernels_lower_to_triton_for_cuda(dtype):
    seeds = jnp.zeros(2, jnp.uint32)

    def reward(x):  # forward and backward kernels (the paper model: 17 tokens, 8 heads of 64)
        out, vjp = jax.vjp(lambda x: fused_causal_attention(x, seeds, num_heads=8, rate=0.1), x)
        return out, vjp(jnp.ones_like(out))[0]

    precision = "tf32x3" if dtype == jnp.float32 else "native"
    flash = lambda q: flash_attention(q, q, q, scale=0.125, precision=precision)  # noqa: E731  DINOv2-B/14 at 224
    for f, x, calls in ((reward, jnp.ones((4, 17, 1536), dtype), 2), (flash, jnp.ones((2, 257, 12, 64), dtype), 1)):
        hlo = jax.jit(f).trace(x).lower(lowering_platforms=("cuda",)).as_text()
        assert hlo.count("custom_call @__gpu$xla.gpu.triton") == calls
    assert "grid_x = 5 : i32, grid_y = 2 : i32, grid_z = 12 : i32" in hlo  # 257 tokens in 5 query blocks
