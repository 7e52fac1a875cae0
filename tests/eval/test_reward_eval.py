"""evaluate_reward with a fake reward function whose metrics are known in advance."""

import json

import numpy as np
import pytest

from rewind_jax.data.store import TrajectoryStore
from rewind_jax.eval.reward_eval import (batched_prefix_rewards, evaluate_reward, format_table,
                                         write_figures, write_metrics)

TASKS = ["door-close", "window-close", "reach-wall"]
N = len(TASKS)
QUALITY = {"demo": 1.0, "success": 1.0, "near-success": 0.5, "failure": 0.25}  # exact in the store's float16


def onehot(j, scale=1.0):
    v = np.zeros(N, np.float32)
    v[j] = scale
    return v


def make_traj(task, length, outcome):
    """Frames carry the task one-hot and the outcome quality in the last dim."""
    f = np.zeros((length, N + 1), np.float32)
    f[:, task] = 1.0
    f[:, N] = QUALITY[outcome]
    return f


class FakeReward:
    """reward[b, t] = quality * (t + 1) / length if the text names the video's task, else 0.

    Entries past the length are filled with 99 so the test fails if they are ever read."""

    def __init__(self):
        self.shapes = []

    def __call__(self, frames, lengths, text):
        self.shapes.append((frames.shape, lengths.shape, text.shape, frames.dtype, lengths.dtype, text.dtype))
        b, t, _ = frames.shape
        match = frames[:, 0, :N].argmax(-1) == text.argmax(-1)
        q = frames[:, 0, N]
        steps = np.arange(1, t + 1)[None, :] / lengths[:, None]
        r = np.where(match[:, None], q[:, None] * steps, 0.0)
        return np.where(np.arange(t)[None] < lengths[:, None], r, 99.0).astype(np.float32)


def demo_store(with_rollouts=False):
    trajs, tasks, outs = [], [], []
    for j in range(N):
        for length in (5 + j, 11 + 2 * j):
            trajs.append(make_traj(j, length, "demo")), tasks.append(TASKS[j]), outs.append("demo")
    if with_rollouts:
        for j in (0, 1):
            for o in ("failure", "near-success", "success"):
                for length in (6, 9):
                    trajs.append(make_traj(j, length, o)), tasks.append(TASKS[j]), outs.append(o)
    instr = {t: np.stack([onehot(j), onehot(j, 0.9)]) for j, t in enumerate(TASKS)}
    # window-close: one good paraphrase and one that the fake model reads as "door-close" -> rho 0
    heldout = {"window-close": np.stack([onehot(1, 0.5), onehot(0)])}
    return TrajectoryStore.build(
        trajs, tasks, instr,
        instruction_texts={t: [f"{t} canonical", f"{t} alt"] for t in TASKS},
        heldout=heldout, heldout_texts={"window-close": ["shut the window", "confusing"]},
        outcomes=outs, task_order=TASKS)


def rollout_store():
    trajs, tasks, outs = [], [], []
    for j in (0, 1):
        for o in ("failure", "near-success", "success"):
            for length in (6, 9):
                trajs.append(make_traj(j, length, o)), tasks.append(TASKS[j]), outs.append(o)
    instr = {TASKS[j]: onehot(j)[None] for j in (0, 1)}
    return TrajectoryStore.build(trajs, tasks, instr, outcomes=outs, task_order=TASKS[:2])


def test_batched_prefix_rewards_fixed_shapes():
    fn = FakeReward()
    trajs = [make_traj(0, 5, "demo"), make_traj(1, 20, "failure")]
    idx = [0, 1, 1, 0, 1]
    texts = np.stack([onehot(0), onehot(1), onehot(0), onehot(2), onehot(1)])
    out, calls = batched_prefix_rewards(fn, trajs, idx, texts, chunk_size=2, time_multiple=16)
    assert calls == 3 and len({s for s in fn.shapes}) == 1
    assert fn.shapes[0][:3] == ((2, 32, N + 1), (2,), (2, N))
    assert fn.shapes[0][3:] == (np.float32, np.int32, np.float32)
    np.testing.assert_allclose(out[0], np.arange(1, 6) / 5)
    np.testing.assert_allclose(out[1], 0.25 * np.arange(1, 21) / 20, rtol=1e-6)
    np.testing.assert_array_equal(out[2], np.zeros(20))
    assert [len(o) for o in out] == [5, 20, 20, 5, 20]

    def bad(frames, lengths, text):
        return np.zeros((frames.shape[0],), np.float32)

    with pytest.raises(ValueError, match="output shape"):
        batched_prefix_rewards(bad, trajs, idx, texts)


def test_evaluate_reward_known_metrics():
    fn = FakeReward()
    m = evaluate_reward(fn, demo_store(), rollout_store(), chunk_size=16)
    # demo alignment: every matched curve is (t+1)/L -> r = rho = 1
    assert m["demo_alignment"]["pearson"] == pytest.approx(1.0)
    assert m["demo_alignment"]["spearman"] == pytest.approx(1.0)
    assert set(m["demo_alignment"]["per_task"]) == set(TASKS)
    # confusion: final reward 1 on the diagonal, 0 elsewhere
    np.testing.assert_allclose(m["confusion"]["matrix"], np.eye(N), atol=1e-6)
    s = m["confusion"]["summary"]
    assert s["margin"] == pytest.approx(1.0) and s["video_to_instruction_accuracy"] == 1.0
    # rollouts: final rewards 0.25 < 0.5 < 1.0 -> rho 1, normalised diff 0.5
    rr = m["rollout_ranking"]
    assert rr["n_tasks"] == 2 and rr["order_spearman"] == pytest.approx(1.0)
    assert rr["reward_diff"] == pytest.approx(0.5)
    assert rr["per_task"]["door-close"]["class_reward"] == pytest.approx(
        {"failure": 0.25, "near-success": 0.5, "success": 1.0})
    # robustness: only window-close has held-out instructions: rho 1 (canonical), 1, 0
    ro = m["input_robustness"]
    assert ro["n_tasks"] == 1
    assert ro["per_task"]["window-close"]["per_instruction"] == pytest.approx(
        {"window-close canonical": 1.0, "shut the window": 1.0, "confusing": 0.0})
    assert ro["mean_spearman"] == pytest.approx(2 / 3) and ro["variance"] == pytest.approx(1 / 3)
    # batching: 6 demos x 3 tasks + 2 x 2 held-out + 12 rollouts = 34 pairs in 3 calls of one shape
    assert m["settings"]["pairs"] == 34 and m["settings"]["reward_calls"] == 3 == len(fn.shapes)
    assert len({sh for sh in fn.shapes}) == 1
    assert len(m["reward_curves"]["demo"]) == 6 and len(m["reward_curves"]["rollout"]) == 12


def test_final_fn_gives_the_same_metrics_with_one_clip_per_mismatched_pair():
    full = evaluate_reward(FakeReward(), demo_store(), rollout_store(), chunk_size=16)
    fake, rows = FakeReward(), []

    def final_fn(frames, lengths, text):  # FakeReward's entry at length - 1
        rows.append(frames.shape[0])
        return fake(frames, lengths, text)[np.arange(len(lengths)), lengths - 1]

    fast = evaluate_reward(FakeReward(), demo_store(), rollout_store(), chunk_size=16, final_fn=final_fn)
    for k in ("demo_alignment", "confusion", "rollout_ranking", "input_robustness", "reward_curves"):
        assert fast[k] == full[k], k
    # 6 demos x 2 other tasks = 12 mismatched pairs, one call of padded rows; the other 22 pairs as curves
    assert rows == [16] and fast["settings"]["pairs"] == 34 and fast["settings"]["reward_calls"] == 3
    with pytest.raises(ValueError, match=r"final_fn: expected output shape \(16,\)"):
        evaluate_reward(FakeReward(), demo_store(), chunk_size=16, final_fn=lambda f, l, t: np.zeros((16, 3)))


def test_rollouts_inside_demo_store_and_options():
    m = evaluate_reward(FakeReward(), demo_store(with_rollouts=True), video_score="mean", drop_first_prefix=True)
    rr = m["rollout_ranking"]
    assert rr["n_tasks"] == 2 and rr["order_spearman"] == pytest.approx(1.0)
    # mean of q (t+1)/L over both lengths 6 and 9: q * ((7/12) + (10/18)) / 2
    assert rr["per_task"]["window-close"]["class_reward"]["failure"] == pytest.approx(0.25 * (7 / 12 + 10 / 18) / 2)
    assert m["n_demos"] == 6 and m["demo_alignment"]["spearman"] == pytest.approx(1.0)
    no_roll = evaluate_reward(FakeReward(), demo_store(), keep_curves=False)
    assert no_roll["rollout_ranking"] is None and "reward_curves" not in no_roll
    with pytest.raises(ValueError, match="video_score"):
        evaluate_reward(FakeReward(), demo_store(), video_score="max")


EXPECTED_KEYS = {"schema", "tasks", "n_demos", "demo_alignment", "confusion", "rollout_ranking",
                 "input_robustness", "settings"}


def test_json_schema_stable_and_table(tmp_path):
    m = evaluate_reward(FakeReward(), demo_store(), rollout_store())
    paths = write_metrics(m, tmp_path)
    with open(paths["metrics"]) as f:
        back = json.load(f)
    assert set(back) == EXPECTED_KEYS and back["schema"] == "rewind-reward-metrics/1"
    assert set(back["demo_alignment"]) == {"pearson", "spearman", "per_task", "per_demo"}
    assert set(back["confusion"]) == {"tasks", "matrix", "summary"}
    assert set(back["confusion"]["summary"]) == {
        "n_tasks", "diagonal_mean", "off_diagonal_mean", "margin", "row_margin_mean",
        "video_to_instruction_accuracy", "instruction_to_video_accuracy"}
    assert set(back["rollout_ranking"]) == {"order_spearman", "reward_diff", "n_tasks", "per_task", "skipped_tasks"}
    assert set(back["input_robustness"]) == {"mean_spearman", "variance", "n_tasks", "per_task"}
    json.dumps(back, allow_nan=False)  # nan-free
    with open(paths["reward_curves"]) as f:
        assert len(json.load(f)["rollout"]) == 12
    table = format_table(m)
    assert "(a) demo reward alignment" in table and "+1.00" in table and "0.33" in table
    two = format_table({"train": m, "eval": m})
    assert "train (3 tasks)" in two and "eval (3 tasks)" in two
    assert len(two.splitlines()) == len(table.splitlines()) <= 24


def test_write_figures(tmp_path):
    import imageio.v3 as iio

    m = evaluate_reward(FakeReward(), demo_store(), rollout_store())
    paths = write_figures(m, tmp_path, prefix="eval_", max_curves=4)
    names = sorted(p.split("/")[-1] for p in paths)
    assert names == ["eval_confusion.png", "eval_demo_reward_curves.png", "eval_rollout_reward_curves.png"]
    for p in paths:
        with open(p, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
        img = iio.imread(p)
        assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    # 4 panels in at most 5 columns -> one row of 4 panels of 300 x 220 px
    assert iio.imread(paths[1]).shape[:2] == (220, 1200)


def test_errors_for_users():
    store = rollout_store()  # no "demo" trajectories
    with pytest.raises(ValueError, match="outcome 'demo'"):
        evaluate_reward(FakeReward(), store)


def test_release_protocol_scores_the_models_outputs_on_one_clip_per_video(tmp_path):
    """protocol='release' = the release's generate_rewind_data: one clip per video (linspace-subsampled, or
    front-padded with its first frame), the model's output at each position (first dropped) for the
    correlations, the last position for the confusion matrix. Checked against RewardModel.clip_outputs."""
    import jax

    from rewind_jax.eval.reward_eval import release_clip
    from rewind_jax.reward import metrics as M
    from rewind_jax.reward.handle import RewardModel
    from tests.test_export import make_run

    jax.config.update("jax_default_matmul_precision", "highest")
    run, store_path = make_run(tmp_path / "r")
    rm = RewardModel.load(run)
    nf = rm.num_frames
    rng = np.random.default_rng(0)
    # videos shorter and longer than the clip, frames drifting so the outputs vary along the video
    lengths = {"open-drawer": (nf - 3, 3 * nf + 1), "push-cube": (nf, 2 * nf + 5)}
    trajs, tasks = [], []
    for t, ls in lengths.items():
        for n in ls:
            trajs.append(np.cumsum(rng.normal(size=(n, rm.frame_dim)) * 0.3, axis=0).astype(np.float32))
            tasks.append(t)
    instr = {t: rm.instruction_embedding(t)[None] for t in lengths}
    store = TrajectoryStore.build(trajs, tasks, instr, outcomes=["demo"] * len(trajs), task_order=list(lengths))
    got = evaluate_reward(rm.device_prefix_rewards, store, final_fn=rm.device_final_rewards, protocol="release",
                          num_frames=nf)
    assert got["settings"]["protocol"] == "release" and got["settings"]["drop_first_prefix"]
    clips = np.stack([release_clip(store.trajectory(k), nf) for k in range(len(trajs))])
    assert np.array_equal(clips[0][:3], np.repeat(store.trajectory(0)[:1], 3, axis=0))  # front pad, first frame
    assert np.array_equal(clips[1], store.trajectory(1)[np.linspace(0, 3 * nf, nf).astype(int)])
    text = np.stack([instr[t][0] for t in tasks])
    out = np.asarray(rm.clip_outputs(clips, text), np.float64)  # (videos, nf): the release's per-position outputs
    want = M.demo_alignment([o[1:] for o in out], np.array([0, 0, 1, 1]), store.task_names)
    assert got["demo_alignment"]["pearson"] == pytest.approx(want["pearson"], abs=1e-5)
    assert got["demo_alignment"]["spearman"] == pytest.approx(want["spearman"], abs=1e-5)
    for k in range(len(trajs)):  # the curve is the clip's outputs, whatever the video's length
        np.testing.assert_allclose(got["reward_curves"]["demo"][k]["rewards"], out[k], atol=2e-5)
    other = np.stack([instr[t][0] for t in reversed(tasks)])  # every video under the other task's text
    cross = np.asarray(rm.clip_outputs(clips, other), np.float64)[:, -1]
    m = np.array(got["confusion"]["matrix"])
    np.testing.assert_allclose(np.diag(m), [out[:2, -1].mean(), out[2:, -1].mean()], atol=1e-5)
    np.testing.assert_allclose([m[0, 1], m[1, 0]], [cross[:2].mean(), cross[2:].mean()], atol=1e-5)
    # the default protocol scores prefixes instead: a different curve for the long videos
    prefix = evaluate_reward(rm.device_prefix_rewards, store, protocol="prefix")
    assert len(prefix["reward_curves"]["demo"][1]["rewards"]) == 3 * nf + 1
    with pytest.raises(ValueError, match="num_frames"):
        evaluate_reward(rm.device_prefix_rewards, store, protocol="release")
