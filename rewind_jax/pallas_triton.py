"""What the Pallas Triton kernels (encoders/attention.py, reward/attention.py) share: the backend module
and the tile checks.

JAX 0.11 deprecated Pallas' Triton backend ("will be removed in a future version of JAX", Pallas
changelog). Both kernels are opt-in (``attention='flash'`` / ``'fused'``), so with a JAX that no longer has
the backend rewind-jax still imports and runs on its einsum attention; only asking for a kernel fails,
naming the fallback.
"""

from __future__ import annotations

import jax

try:
    from jax.experimental.pallas import triton as plgpu
except ImportError:  # a JAX without the Triton backend
    plgpu = None


def require(kernel: str, fallback: str) -> None:
    """Raise if this JAX has no Pallas Triton backend."""
    if plgpu is None:
        raise RuntimeError(f"{kernel}: needs jax.experimental.pallas.triton, which JAX {jax.__version__} does "
                           f"not have; use {fallback}")


def check_tile(kernel: str, name: str, value: int, fallback: str) -> None:
    """Triton tiles are powers of 2; ours are at least 16 wide (the tensor-core minimum)."""
    if value < 16 or value & (value - 1):
        raise ValueError(f"{kernel}: {name} {value}, expected a power of 2 >= 16; use {fallback}")
