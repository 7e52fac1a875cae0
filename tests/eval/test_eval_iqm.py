"""IQM and the stratified bootstrap against hand-computed values."""

import itertools

import numpy as np
import pytest

from rewind_jax.eval import iqm as Q


def test_iqm_hand_computed():
    assert Q.iqm(np.arange(1, 9)) == pytest.approx(4.5)  # drop 1,2 and 7,8 -> mean(3,4,5,6)
    # n = 10: int(2.5) = 2 dropped per side -> mean of the 6 middle values
    assert Q.iqm([0, 0, 1, 2, 3, 4, 5, 6, 100, 100]) == pytest.approx(21 / 6)
    # (n_seeds, n_tasks) layout pools everything: same as the flat array
    a = np.array([[0.1, 0.9, 0.5], [0.3, 0.2, 0.8], [0.0, 1.0, 0.4]])
    assert Q.iqm(a) == pytest.approx(np.sort(a.ravel())[2:7].mean())
    assert Q.iqm([np.array([1.0, 2.0]), np.array([3.0])]) == pytest.approx(2.0)  # n = 3: nothing trimmed


def test_stratified_bootstrap_keeps_task_strata():
    # Task A always 0, task B always 1: every stratified replicate pools 3 zeros and 3 ones,
    # so the IQM (mean of the middle 4 = [0, 0, 1, 1]) is always 0.5 and the CI collapses.
    est = Q.iqm_ci([np.zeros(3), np.ones(3)], seed=3, reps=500)
    assert est == {"iqm": 0.5, "ci_low": 0.5, "ci_high": 0.5, "n_tasks": 2, "n_runs": 6}
    # the (n_seeds, n_tasks) array layout means the same thing
    assert Q.iqm_ci(np.array([[0.0, 1.0]] * 3), seed=3, reps=500)["ci_high"] == 0.5


def test_bootstrap_matches_exact_enumeration():
    # 2 tasks x 2 seeds: each task has 4 equally likely ordered resamples -> 16 replicates in all.
    tasks = [np.array([0.0, 1.0]), np.array([0.2, 0.6])]
    exact = []
    for ra in itertools.product(tasks[0], repeat=2):
        for rb in itertools.product(tasks[1], repeat=2):
            exact.append(Q.iqm(np.array(ra + rb)))  # n=4: trim 1 per side
    exact = np.array(exact)
    boot = Q.stratified_bootstrap(tasks, seed=0, reps=40000)
    assert boot.shape == (40000,)
    assert set(np.round(boot, 12)) <= set(np.round(exact, 12))
    assert boot.mean() == pytest.approx(exact.mean(), abs=0.005)
    assert boot.var() == pytest.approx(exact.var(), rel=0.05)
    # percentile CI of the exact distribution (16 atoms) vs the estimate
    est = Q.iqm_ci(tasks, seed=0, reps=40000)
    assert est["ci_low"] == pytest.approx(np.percentile(exact, 2.5), abs=1e-9)
    assert est["ci_high"] == pytest.approx(np.percentile(exact, 97.5), abs=1e-9)
    assert est["iqm"] == pytest.approx(0.4)  # sorted [0, .2, .6, 1] -> mean(.2, .6)


def test_bootstrap_deterministic_and_seed_dependent():
    rng = np.random.default_rng(1)
    s = rng.random((3, 8))
    a, b = Q.iqm_ci(s, seed=7), Q.iqm_ci(s, seed=7)
    assert a == b
    assert Q.iqm_ci(s, seed=8)["ci_low"] != a["ci_low"]
    assert a["ci_low"] <= a["iqm"] <= a["ci_high"]
    wide = Q.iqm_ci(s, seed=7, confidence=0.99)
    assert wide["ci_low"] <= a["ci_low"] and wide["ci_high"] >= a["ci_high"]


def test_iqm_input_errors():
    with pytest.raises(ValueError, match="empty task"):
        Q.iqm([np.array([1.0]), np.array([])])
    with pytest.raises(ValueError, match="nan"):
        Q.iqm_ci([[0.1, np.nan]])
    # rows of tasks here, rows of seeds in rliable: a rectangular list of lists is refused, not guessed
    with pytest.raises(ValueError, match="3 x 8 list of lists is ambiguous.*np.asarray"):
        Q.iqm_ci(np.random.default_rng(0).uniform(size=(3, 8)).tolist())
    assert Q.iqm([[1.0, 2.0], [3.0]]) == pytest.approx(2.0)  # ragged lists can only be per task
    with pytest.raises(ValueError, match="confidence"):
        Q.iqm_ci([[0.1, 0.2]], confidence=95)
