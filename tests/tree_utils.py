"""Helpers shared by tests (not a test module)."""

import jax
import numpy as np


def leaves_close(a, b, atol=1e-5) -> bool:
    """Same number of leaves and every pair equal within ``atol``."""
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    return all(np.allclose(np.asarray(x), np.asarray(y), atol=atol) for x, y in zip(la, lb))
