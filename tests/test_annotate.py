"""annotate: LeRobot v2.1 / v3.0 in, the same format out with next.reward + observation.progress, read back."""

import hashlib
import json
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from rewind_jax.annotate import AnnotateError, annotate, main
from rewind_jax.annotate.dataset import aggregate_stats, feature_stats, histogram_quantile
from rewind_jax.data import lerobot
from rewind_jax.encoders import load_frame_encoder
from rewind_jax.reward.handle import RewardModel
from tests.encoders.test_encode_step import _tiny_dinov2
from tests.test_export import TASKS, TINY, make_run
from tests.data.test_lerobot import LENGTHS, write_v21, write_v30

INSTRUCTION = TASKS["open-drawer"][0]


def tree_digest(root):
    """sha256 of every file (path + bytes) under root: the input must not change."""
    h = hashlib.sha256()
    for dirpath, dirnames, files in sorted(os.walk(root)):
        dirnames.sort()
        for f in sorted(files):
            p = os.path.join(dirpath, f)
            h.update(os.path.relpath(p, root).encode())
            h.update(open(p, "rb").read())
    return h.hexdigest()


def expected_labels(model, ds, index, encoder, key, text, bonus, success):
    """What annotate must write for one episode, computed with the readers and the library call."""
    if key == "observation.state":
        x = lerobot.episode_column(ds, index, key)
    else:
        x = lerobot.episode_frames(ds, index, key)
    prog = model.progress(np.asarray(encoder(x)), text)
    rew = np.concatenate([prog[1:], prog[-1:]])
    if success:
        rew[-1] += bonus
    return prog, rew


def check_output(src_root, out, model, encoder, key, bonus, successes):
    ds_in, ds = lerobot.open_lerobot(src_root), lerobot.open_lerobot(out)
    assert ds.version == ds_in.version and sorted(ds.episodes) == sorted(ds_in.episodes)
    info = json.load(open(os.path.join(out, "meta", "info.json")))
    for k in ("next.reward", "observation.progress"):
        assert info["features"][k] == {"dtype": "float32", "shape": [1], "names": None}
    old = json.load(open(os.path.join(src_root, "meta", "info.json")))
    assert {k: v for k, v in info["features"].items() if k not in ("next.reward", "observation.progress")} == \
        old["features"]
    text = model.instruction_embedding(INSTRUCTION)
    got = {}
    for i in sorted(ds.episodes):
        t = lerobot.episode_table(ds, i)
        assert t.schema.field("next.reward").type == "float" and t.schema.field("observation.progress").type == "float"
        prog, rew = expected_labels(model, ds_in, i, encoder, key, text, bonus, successes[i])
        np.testing.assert_array_equal(lerobot.episode_column(ds, i, "observation.progress", t)[:, 0], prog)
        np.testing.assert_allclose(lerobot.episode_column(ds, i, "next.reward", t)[:, 0], rew, rtol=0, atol=1e-6)
        # every original column is unchanged
        t_in = lerobot.episode_table(ds_in, i)
        for c in t_in.column_names:
            assert t.column(c).equals(t_in.column(c)), c
        got[i] = (prog, rew)
        # the episode reader still reads it, and a dense progress reward is not mistaken for success
        ep = lerobot.read_episode(ds, i)
        assert ep.success.tolist() == lerobot.read_episode(ds_in, i).success.tolist()
    return got


def test_v21_state_model_round_trip_resume_and_stats(tmp_path):
    src = tmp_path / "koch_v21"
    write_v21(src)
    # LeRobot's v2.1 parquet files carry the Hugging Face datasets schema record: it must list the new columns
    p0 = src / "data/chunk-000/episode_000000.parquet"
    t0 = pq.read_table(p0)
    hf = {"info": {"features": {"action": {"feature": {"dtype": "float32", "_type": "Value"}, "length": 6,
                                           "_type": "Sequence"}}}}
    pq.write_table(t0.replace_schema_metadata({b"huggingface": json.dumps(hf).encode()}), p0)
    run, _ = make_run(tmp_path / "r")
    model = RewardModel.load(run)
    before = tree_digest(src)
    out = tmp_path / "annotated"
    # a killed run: one episode done, then interrupted; a half-written temporary file left behind
    with pytest.raises(KeyboardInterrupt):
        annotate(str(src), model, str(out), instruction=INSTRUCTION, success_bonus=10.0, stop_after=1,
                 progress=False)
    done = sorted(os.listdir(out / ".annotate" / "episodes"))
    assert done == ["episode_000000.npy"]
    (out / ".annotate" / "episodes" / ".tmp_x.npy").write_bytes(b"\x93NUMPY half")
    assert not (out / "meta" / "info.json").exists()
    with pytest.raises(AnnotateError, match=r"started with other \['instruction'\]"):
        annotate(str(src), model, str(out), instruction=TASKS["push-cube"][0], progress=False)
    rep = annotate(str(src), model, str(out), instruction=INSTRUCTION, success_bonus=10.0, progress=True)
    assert (rep["computed"], rep["reused"], rep["version"]) == (2, 1, "v2.1")
    assert tree_digest(src) == before  # the input was never written
    assert not (out / ".annotate").exists()
    fe = load_frame_encoder("state", state_dim=6, width=TINY.frame_dim)
    got = check_output(str(src), str(out), model, fe, "observation.state", 10.0, {0: True, 1: True, 2: True})
    # videos and image cells copied as they were
    assert (out / "videos/chunk-000/observation.images.top/episode_000001.mp4").read_bytes() == \
        (src / "videos/chunk-000/observation.images.top/episode_000001.mp4").read_bytes()
    ds = lerobot.open_lerobot(out)
    ep = lerobot.read_episode(ds, 0)
    np.testing.assert_array_equal(ep.frames["wrist"], lerobot.read_episode(lerobot.open_lerobot(src), 0).frames["wrist"])
    # v2.1 statistics: one line per episode in meta/episodes_stats.jsonl, LeRobot's keys and shapes
    lines = [json.loads(x) for x in open(out / "meta" / "episodes_stats.jsonl")]
    assert [x["episode_index"] for x in lines] == [0, 1, 2]
    for x in lines:
        p, r = got[x["episode_index"]]
        s = x["stats"]["next.reward"]
        assert sorted(s) == ["count", "max", "mean", "min", "std"] and s["count"] == [len(r)]
        np.testing.assert_allclose([s["min"][0], s["max"][0], s["mean"][0], s["std"][0]],
                                   [r.min(), r.max(), r.mean(), r.std()], rtol=1e-6)
        assert x["stats"]["observation.progress"]["max"][0] == pytest.approx(float(p.max()))
    assert not (out / "meta" / "stats.json").exists()  # v2.1 keeps per-episode stats only (as its input)
    # each episode against its own task string (both are in this model's instruction set)
    from tests.data.test_lerobot import TASKS as LR_TASKS

    run2, _ = make_run(tmp_path / "r2", tasks={"pick": [LR_TASKS[0]], "drawer": [LR_TASKS[1]]})
    m2 = RewardModel.load(run2)
    rep = annotate(str(src), m2, str(tmp_path / "per_task"), instruction_from_task=True, progress=False)
    assert rep["computed"] == 3
    ds2, ds_in = lerobot.open_lerobot(tmp_path / "per_task"), lerobot.open_lerobot(src)
    for i in range(3):
        want = m2.progress(np.asarray(fe(lerobot.episode_column(ds_in, i, "observation.state"))),
                           m2.instruction_embedding(LR_TASKS[i % 2]))
        np.testing.assert_array_equal(lerobot.episode_column(ds2, i, "observation.progress")[:, 0], want)
    meta = json.loads(pq.read_schema(out / "data/chunk-000/episode_000000.parquet").metadata[b"huggingface"])
    assert meta["info"]["features"]["next.reward"] == {"dtype": "float32", "_type": "Value"}
    assert meta["info"]["features"]["observation.progress"] == {"dtype": "float32", "_type": "Value"}
    assert meta["info"]["features"]["action"] == hf["info"]["features"]["action"]


def test_v30_dinov2_model_cli_round_trip(tmp_path, capsys):
    from rewind_jax.export import main as export_main
    from rewind_jax.reward.model import RewardModelConfig

    src = tmp_path / "set_v30"
    write_v30(src)
    stats = {"action": {"min": [0.0] * 6, "max": [1.0] * 6, "mean": [0.5] * 6, "std": [0.1] * 6, "count": [28],
                        "q01": [0.0] * 6, "q10": [0.1] * 6, "q50": [0.5] * 6, "q90": [0.9] * 6, "q99": [1.0] * 6}}
    (src / "meta" / "stats.json").write_text(json.dumps(stats))
    ck = _tiny_dinov2(tmp_path / "dino")
    fe = load_frame_encoder("dinov2", str(ck), crop=28)
    cfg = RewardModelConfig(**{**TINY.__dict__, "frame_dim": fe.dim})
    run, _ = make_run(tmp_path / "r", cfg, frame_encoder=fe)
    folder = tmp_path / "models" / "dino"
    assert export_main(["--ckpt", run, "--out", str(folder)]) == 0
    before = tree_digest(src)
    out = tmp_path / "annotated"
    args = ["--lerobot", str(src), "--model", str(folder), "--instruction", INSTRUCTION, "--out", str(out),
            "--camera", "top", "--success-bonus", "5", "--quiet"]
    assert main(args) == 0
    assert "3 episodes (3 computed, 0 from an earlier run)" in capsys.readouterr().err
    assert tree_digest(src) == before
    model = RewardModel.from_pretrained(str(folder))
    # episode 0 ends in next.success, the others record failure: only episode 0 gets the bonus
    got = check_output(str(src), str(out), model, fe, "observation.images.top", 5.0, {0: True, 1: False, 2: False})
    assert got[0][1][-1] > 5.0 and got[1][1][-1] < 1.0
    # v3.0 statistics: stats/<feature>/<stat> columns per episode, with quantiles like the input's
    t = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet")
    assert t.column("episode_index").to_pylist() == [0, 1, 2]
    for stat in ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"):
        assert f"stats/next.reward/{stat}" in t.column_names and f"stats/observation.progress/{stat}" in t.column_names
    assert t.column("stats/next.reward/count").to_pylist() == [[n] for n in LENGTHS]
    assert t.column("stats/action/mean").to_pylist() == [[0.0] * 6] * 3  # the input's own columns kept
    np.testing.assert_allclose(np.array(t.column("stats/next.reward/max").to_pylist())[:, 0],
                               [got[i][1].max() for i in range(3)], rtol=1e-6)
    # LeRobot's quantile estimate of each episode's rewards (not np.quantile's), and the stats columns before
    # LeRobot's meta/episodes/ columns, as it orders them
    for stat, q in (("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)):
        assert [v[0] for v in t.column(f"stats/next.reward/{stat}").to_pylist()] == \
            [histogram_quantile(got[i][1].astype(np.float32), q) for i in range(3)]
    names = t.column_names
    assert max(names.index(c) for c in names if c.startswith("stats/")) < names.index("meta/episodes/chunk_index")
    # meta/stats.json: aggregated from the episodes' stats as LeRobot does (count-weighted, pooled std)
    total = json.load(open(out / "meta" / "stats.json"))
    assert total["action"] == stats["action"]
    every = np.concatenate([got[i][1] for i in range(3)])
    assert total["next.reward"]["count"] == [len(every)]
    np.testing.assert_allclose([total["next.reward"][k][0] for k in ("min", "max", "mean")],
                               [every.min(), every.max(), every.mean()], rtol=1e-6)
    np.testing.assert_allclose(total["next.reward"]["std"][0], every.std(), rtol=1e-4)  # E[x^2]-E[x]^2 in float32
    q50 = np.array([v[0] for v in t.column("stats/next.reward/q50").to_pylist()])
    np.testing.assert_allclose(total["next.reward"]["q50"][0], (q50 * np.array(LENGTHS)).sum() / sum(LENGTHS), rtol=1e-12)
    # two episodes share data file-000: one parquet row group per episode, as LeRobot writes v3.0
    assert pq.ParquetFile(out / "data/chunk-000/file-000.parquet").num_row_groups == 2
    # refusals: a finished output, an output inside the input, an unknown camera, several cameras
    assert main(args) == 2
    assert "already an annotated dataset (pass --overwrite" in capsys.readouterr().err
    base = args[:6]  # --lerobot, --model, --instruction
    assert main(base + ["--out", str(src / "inside"), "--quiet"]) == 2
    assert "must be outside the input dataset" in capsys.readouterr().err
    assert main(base + ["--camera", "side", "--out", str(tmp_path / "o2"), "--quiet"]) == 2
    assert "no camera 'side' (has ['top'])" in capsys.readouterr().err
    assert main(["--lerobot", str(src), "--model", str(folder), "--out", str(tmp_path / "o3"), "--quiet"]) == 2
    assert "give exactly one of --instruction" in capsys.readouterr().err


def test_statistics_follow_lerobots_estimators():
    """The stats an annotation writes are those LeRobot computes when it records (lerobot.datasets.compute_stats):
    known answers of its histogram quantile, its small-episode rule and its aggregation."""
    # 7 frames, six 0 and one 5: q90's target count 6.3 falls in the last of 5000 bins over [-1e-10, 5 + 1e-10],
    # 0.3 of the way in (np.quantile's linear interpolation would say 2.0)
    x = np.array([0, 0, 0, 0, 0, 0, 5], np.float32)
    assert histogram_quantile(x, 0.9) == pytest.approx(5 - 0.7 * 5 / 5000, abs=1e-6)  # float32 edges
    # a target inside the first bin (q50: 3.5 of the six 0s) gives that bin's lower edge, as LeRobot's
    assert histogram_quantile(x, 0.5) == pytest.approx(-1e-10, abs=1e-12)
    assert histogram_quantile(x, 1.0) == pytest.approx(5.0, abs=1e-6)  # all of the last bin: its upper edge
    # many frames: within one bin of the exact quantile
    y = np.random.default_rng(0).normal(size=20000).astype(np.float32)
    for q in (0.01, 0.1, 0.5, 0.9, 0.99):
        assert abs(histogram_quantile(y, q) - np.quantile(y, q)) <= (y.max() - y.min()) / 5000 + 1e-6
    # with quantiles (v3.0): std from float32 moments; one frame: quantiles are the mean, std 0
    s = feature_stats(np.array([0.25, 0.5, 1.0], np.float32), quantiles=True)
    assert s["count"] == [3] and s["mean"] == [pytest.approx(1.75 / 3)]
    assert s["std"][0] == pytest.approx(np.std([0.25, 0.5, 1.0]), rel=1e-6)
    one = feature_stats(np.array([0.7], np.float32), quantiles=True)
    assert one["std"] == [0.0] and all(one[k] == one["mean"] for k in ("q01", "q10", "q50", "q90", "q99"))
    assert sorted(feature_stats(x, quantiles=False)) == ["count", "max", "mean", "min", "std"]  # v2.1
    # aggregation: count-weighted mean and quantiles, pooled std = the std of all frames
    a, b = np.array([0, 1, 2, 3], np.float32), np.array([10, 12], np.float32)
    tot = aggregate_stats([feature_stats(a, True), feature_stats(b, True)])
    both = np.concatenate([a, b])
    assert tot["count"] == [6] and tot["min"] == [0.0] and tot["max"] == [12.0]
    assert tot["mean"][0] == pytest.approx(both.mean()) and tot["std"][0] == pytest.approx(both.std(), rel=1e-6)
    assert tot["q50"][0] == pytest.approx((4 * histogram_quantile(a, 0.5) + 2 * histogram_quantile(b, 0.5)) / 6)


def test_a_reward_the_input_already_has_is_replaced_in_its_place(tmp_path):
    """A dataset with its own next.reward (LeRobot records one for some robots): the column and its feature keep
    their places (feature order = column order, as LeRobot writes and later appends), and the values are ours."""
    src = tmp_path / "with_reward"
    write_v21(src)
    info_path = src / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    names = list(info["features"])
    info["features"] = {names[0]: info["features"][names[0]], "next.reward": {"dtype": "float32", "shape": [1],
                        "names": None}, **{k: info["features"][k] for k in names[1:]}}
    info_path.write_text(json.dumps(info))
    for p in sorted((src / "data").rglob("*.parquet")):
        t = pq.read_table(p)
        pq.write_table(t.add_column(1, "next.reward", pa.array(np.full(len(t), -3.0, np.float32))), p)
    run, _ = make_run(tmp_path / "r")
    model = RewardModel.load(run)
    out = tmp_path / "annotated"
    annotate(str(src), model, str(out), instruction=INSTRUCTION, progress=False)
    feats = list(json.loads((out / "meta" / "info.json").read_text())["features"])
    assert feats.index("next.reward") == 1 and feats[-1] == "observation.progress"
    ds = lerobot.open_lerobot(out)
    for i in sorted(ds.episodes):
        t = lerobot.episode_table(ds, i)
        assert t.column_names.index("next.reward") == 1
        assert (lerobot.episode_column(ds, i, "next.reward", t) != -3.0).all()
