"""Progress regression loss (REFERENCE §3): plain mean squared error over the masked frames."""

from __future__ import annotations

import jax.numpy as jnp


def progress_loss(pred, progress, mask):
    """pred, progress, mask: (R, F). Mean of mask * (pred - progress)^2 over the mask's support."""
    se = mask * jnp.square(pred - progress)
    return jnp.sum(se) / jnp.maximum(jnp.sum(mask), 1.0)
