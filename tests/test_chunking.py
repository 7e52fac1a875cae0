"""Temporal ensembling (ACT convention, oldest prediction weighted exp(0)) against a hand-computed example."""

import math

import jax
import numpy as np
import pytest

from rewind_jax.rl import chunking

# H = 3, A = 1; chunk predicted at step t is 10^t * [1, 2, 3]; m = ln 2 gives weights 1, 1/2, 1/4 (oldest first).
CHUNKS = [np.array([[1.0], [2.0], [3.0]]) * 10.0**t for t in range(4)]
M = math.log(2.0)
EXPECTED = [
    1.0,                                    # step 0: chunk0[0]
    (2.0 * 1 + 10.0 * 0.5) / 1.5,           # step 1: chunk0[1] (oldest), chunk1[0]
    (3.0 * 1 + 20.0 * 0.5 + 100.0 * 0.25) / 1.75,
    (30.0 * 1 + 200.0 * 0.5 + 1000.0 * 0.25) / 1.75,  # chunk0 expired after H = 3 steps
]


def test_ensembler_hand_computed():
    ens = chunking.TemporalEnsembler(3, 1, M)
    with pytest.raises(RuntimeError):
        ens.action()
    for t, (chunk, want) in enumerate(zip(CHUNKS, EXPECTED)):
        ens.add(chunk)
        assert ens.action().shape == (1,)
        np.testing.assert_allclose(ens.action()[0], want, rtol=1e-12, err_msg=f"step {t}")
    np.testing.assert_allclose(ens.predictions()[:, 0], [30.0, 200.0, 1000.0])  # oldest first
    ens.reset()
    ens.add(CHUNKS[3])
    np.testing.assert_allclose(ens.action(), [1000.0])
    with pytest.raises(ValueError, match="chunk"):
        ens.add(np.zeros((2, 1)))


def test_ensembler_oldest_weighted_most_and_rates():
    assert chunking.ensemble_rate(True) == 0.1 and chunking.ensemble_rate(False) == 0.01
    ens = chunking.TemporalEnsembler(2, 1, 1.0)
    ens.add([[0.0], [0.0]])  # old prediction for step 1: 0
    ens.add([[1.0], [1.0]])  # new prediction for step 1: 1
    np.testing.assert_allclose(ens.action(), [math.exp(-1.0) / (1.0 + math.exp(-1.0))])
    assert ens.action()[0] < 0.5  # closer to the older prediction


def test_functional_matches_hand_computed_and_class():
    """Batched jitted version: env 0 as above, env 1 random chunks and reset mid-way, both vs the class."""
    rng = np.random.default_rng(0)
    rand = rng.normal(size=(6, 3, 2))
    add = jax.jit(chunking.ensemble_add)
    act = jax.jit(chunking.ensemble_action, static_argnums=1)
    reset = jax.jit(chunking.ensemble_reset)
    st = chunking.ensemble_init(2, 3, 2)
    ref = chunking.TemporalEnsembler(3, 2, M)
    ref_reset = chunking.TemporalEnsembler(3, 2, M)
    for t in range(6):
        if t == 3:
            st = reset(st, np.array([False, True]))
            ref_reset.reset()
        c0 = np.repeat(CHUNKS[t], 2, axis=1) if t < 4 else rand[t]
        st = add(st, np.stack([c0, rand[t]]))
        ref.add(c0)
        ref_reset.add(rand[t])
        out = np.asarray(act(st, M))
        assert out.shape == (2, 2)
        if t < 4:
            np.testing.assert_allclose(out[0], [EXPECTED[t]] * 2, rtol=1e-5)
        np.testing.assert_allclose(out[0], ref.action(), rtol=1e-5)
        np.testing.assert_allclose(out[1], ref_reset.action(), rtol=1e-5, atol=1e-6)
    assert act._cache_size() == 1 and add._cache_size() == 1
