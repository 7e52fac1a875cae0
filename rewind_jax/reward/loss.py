"""Progress regression losses (REFERENCE §3).

``progress_loss``: plain mean squared error over the masked frames (our default).
``release_group_loss``: the release's weighting (ReWiND_Release ``utils/update_utils.train_step_fn``),
as an option. It splits the doubled batch into four groups, takes the MSE of each over frames 1..15,
and weights the four means oddly:

    G1 OXE clips           weight = rows of the whole OXE block (clips + their rolled negatives)
    G2 target clips with their own instruction
                           weight = rows of the whole target block (clips, mismatches, rolled)
    G3 OXE rolled negatives           weight = rows of G3
    G4 target mismatches + target rolled negatives   weight = rows of G4
    loss = sum_g weight_g * mse_g / sum_g weight_g

Rows count when any of their frames is in the loss mask. A group without such rows drops out (its
weight is removed from the total; the release's torch code would give NaN there).
"""

from __future__ import annotations

import jax.numpy as jnp


def progress_loss(pred, progress, mask):
    """pred, progress, mask: (R, F). Mean of mask * (pred - progress)^2 over the mask's support."""
    se = mask * jnp.square(pred - progress)
    return jnp.sum(se) / jnp.maximum(jnp.sum(mask), 1.0)


def release_group_loss(pred, progress, mask, oxe, rolled, mismatched):
    """The release's four-group weighted MSE (module docstring).

    pred, progress, mask: (R, F); oxe, rolled, mismatched: (R,) bool (a row's text comes from the OXE
    part of the batch / the row is a rolled negative / the row's instruction is another task's).
    """
    se = mask * jnp.square(pred - progress)
    live = jnp.sum(mask, axis=1) > 0
    groups = (oxe & ~rolled, ~oxe & ~rolled & ~mismatched, oxe & rolled, ~oxe & (rolled | mismatched))
    weights = (jnp.sum(live & oxe), jnp.sum(live & ~oxe), jnp.sum(live & groups[2]), jnp.sum(live & groups[3]))
    num, den = 0.0, 0.0
    for g, w in zip(groups, weights):
        g_mask = jnp.sum(mask * g[:, None])
        present = g_mask > 0
        mse = jnp.sum(se * g[:, None]) / jnp.maximum(g_mask, 1.0)
        w = jnp.where(present, w, 0).astype(jnp.float32)
        num, den = num + w * mse, den + w
    return num / jnp.maximum(den, 1.0)
