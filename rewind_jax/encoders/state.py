"""The ``state`` pseudo-encoder: the env's raw low-dimensional state in place of image embeddings.

It lets the whole pipeline run and be tested on CPU in minutes without image weights. It is named
honestly ("state-pad-768", "state-linear-768-seed0") in metadata and outputs, so a store or model
built with it is never mistaken for one built on DINOv2 frames.

mode "pad": the S-D state followed by zeros up to ``width`` (S <= width).
mode "linear": a fixed random projection x @ P, P ~ N(0, 1/S) of shape (S, width), drawn from an
explicit key; never trained.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

STATE_MODES = ("pad", "linear")


@dataclasses.dataclass(frozen=True)
class StateEncoderConfig:
    """state_dim: S of the input states (39 for MetaWorld). width: output size (768 = DINOv2-B's).
    mode: "pad" or "linear". seed: the projection key for "linear" (recorded in the name)."""

    state_dim: int = 39
    width: int = 768
    mode: str = "pad"
    seed: int = 0

    def __post_init__(self):
        if self.mode not in STATE_MODES:
            raise ValueError(f"state encoder mode is {self.mode!r}, expected one of {STATE_MODES}")
        if self.mode == "pad" and self.state_dim > self.width:
            raise ValueError(f"state encoder: state_dim {self.state_dim} > width {self.width} cannot be zero-padded")
        if self.state_dim <= 0 or self.width <= 0:
            raise ValueError(f"state encoder: state_dim and width must be positive, got {self.state_dim}, {self.width}")

    @property
    def name(self) -> str:
        return f"state-pad-{self.width}" if self.mode == "pad" else f"state-linear-{self.width}-seed{self.seed}"


def state_projection(key: jax.Array, state_dim: int, width: int) -> jnp.ndarray:
    """(state_dim, width) float32 fixed random projection, variance 1/state_dim per entry."""
    return jax.random.normal(key, (state_dim, width), jnp.float32) / jnp.sqrt(float(state_dim))


def encode_states(states: jnp.ndarray, cfg: StateEncoderConfig, projection: jnp.ndarray | None = None) -> jnp.ndarray:
    """(B, S) -> (B, width) float32. ``projection`` is required for mode "linear"."""
    x = jnp.asarray(states, jnp.float32)
    if cfg.mode == "pad":
        return jnp.pad(x, ((0, 0), (0, cfg.width - x.shape[-1])))
    if projection is None:
        raise ValueError("state encoder mode 'linear' needs its projection matrix")
    return jnp.dot(x, projection, precision=jax.lax.Precision.HIGHEST)
