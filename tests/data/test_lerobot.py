"""LeRobot v2.1 and v3.0 readers, on datasets written here with pyarrow (parquet) and PyAV (mp4)."""

import json
import os
from fractions import Fraction

import av
import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from rewind_jax.data import lerobot
from rewind_jax.data.episodes import EpisodeStore

H, W, FPS = 32, 48, 10


def frames_for(n: int, seed: int) -> np.ndarray:
    """(n, H, W, 3): a colour per episode, a bright block that moves one column per frame."""
    out = np.zeros((n, H, W, 3), np.uint8)
    out[..., 0] = (40 + 50 * seed) % 256
    out[..., 2] = np.linspace(0, 200, W, dtype=np.uint8)[None, None, :]
    for t in range(n):
        out[t, 8:24, (2 * t) % (W - 6):(2 * t) % (W - 6) + 6, 1] = 250
    return out


def write_mp4(path, frames, lossless: bool):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264rgb" if lossless else "libx264", rate=FPS)
        s.width, s.height = W, H
        s.pix_fmt = "rgb24" if lossless else "yuv420p"
        s.options = {"crf": "0" if lossless else "20", "preset": "ultrafast", "g": "4"}
        for i, f in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(f, format="rgb24")
            vf.pts, vf.time_base = i, Fraction(1, FPS)
            for p in s.encode(vf):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def png(img) -> bytes:
    return cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))[1].tobytes()


def episode_data(n: int, seed: int):
    rng = np.random.default_rng(seed)
    return dict(top=frames_for(n, seed), wrist=frames_for(n, seed + 3)[:, ::-1].copy(),
                action=rng.normal(size=(n, 6)).astype(np.float32), state=rng.normal(size=(n, 6)).astype(np.float32))


def table_for(ep, index: int, start: int, task_index: int, with_wrist: bool, success=None) -> pa.Table:
    n = len(ep["action"])
    cols = {
        "action": pa.array(list(ep["action"]), pa.list_(pa.float32(), 6)),
        "observation.state": pa.array(list(ep["state"]), pa.list_(pa.float32())),
        "timestamp": pa.array((np.arange(n) / FPS).astype(np.float32)),
        "frame_index": pa.array(np.arange(n)), "episode_index": pa.array(np.full(n, index)),
        "index": pa.array(start + np.arange(n)), "task_index": pa.array(np.full(n, task_index)),
        "next.done": pa.array(np.arange(n) == n - 1),
    }
    if with_wrist:
        cols["observation.images.wrist"] = pa.array([{"bytes": png(f), "path": None} for f in ep["wrist"]],
                                                    pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
    if success is not None:
        cols["next.success"] = pa.array(success)
    return pa.table(cols)


def features(with_wrist: bool) -> dict:
    f = {"action": {"dtype": "float32", "shape": [6]}, "observation.state": {"dtype": "float32", "shape": [6]},
         "observation.images.top": {"dtype": "video", "shape": [H, W, 3]}}
    if with_wrist:
        f["observation.images.wrist"] = {"dtype": "image", "shape": [H, W, 3]}
    return f


TASKS = ["pick up the red cube", "open the drawer"]
LENGTHS = [12, 7, 9]


def write_v21(root):
    """3 episodes, one parquet + one lossless mp4 each, and a PNG image camera in the parquet."""
    eps, start = [], 0
    os.makedirs(root / "meta")
    for i, n in enumerate(LENGTHS):
        ep = episode_data(n, i)
        eps.append(ep)
        pq.write_table(table_for(ep, i, start, i % 2, True), _mk(root / f"data/chunk-000/episode_{i:06d}.parquet"))
        write_mp4(root / f"videos/chunk-000/observation.images.top/episode_{i:06d}.mp4", ep["top"], lossless=True)
        start += n
    info = {"codebase_version": "v2.1", "fps": FPS, "chunks_size": 1000, "total_episodes": 3, "features": features(True),
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"}
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(TASKS)))
    (root / "meta/episodes.jsonl").write_text("".join(
        json.dumps({"episode_index": i, "tasks": [TASKS[i % 2]], "length": n}) + "\n" for i, n in enumerate(LENGTHS)))
    return eps


def write_v30(root):
    """Episodes 0, 1 share data/file-000 and one concatenated lossy mp4; episode 2 is in file-001."""
    eps = [episode_data(n, i) for i, n in enumerate(LENGTHS)]
    files = [[0, 1], [2]]
    rows, start = [], 0
    for fi, members in enumerate(files):
        tables, vid, t_off = [], [], 0.0
        for i in members:
            n = LENGTHS[i]
            succ = np.arange(n) == n - 1 if i == 0 else np.zeros(n, bool)
            tables.append(table_for(eps[i], i, start, i % 2, False, success=succ))
            rows.append({"episode_index": i, "tasks": [TASKS[i % 2]], "length": n, "data/chunk_index": 0,
                         "data/file_index": fi, "dataset_from_index": start, "dataset_to_index": start + n,
                         "videos/observation.images.top/chunk_index": 0, "videos/observation.images.top/file_index": fi,
                         "videos/observation.images.top/from_timestamp": t_off,
                         "videos/observation.images.top/to_timestamp": t_off + n / FPS,
                         "stats/action/mean": [0.0] * 6, "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
            vid.append(eps[i]["top"])
            t_off += n / FPS
            start += n
        pq.write_table(pa.concat_tables(tables), _mk(root / f"data/chunk-000/file-{fi:03d}.parquet"))
        write_mp4(root / f"videos/observation.images.top/chunk-000/file-{fi:03d}.mp4", np.concatenate(vid), lossless=False)
    pq.write_table(pa.Table.from_pylist(rows), _mk(root / "meta/episodes/chunk-000/file-000.parquet"))
    pq.write_table(pa.table({"task_index": [0, 1], "__index_level_0__": TASKS}), root / "meta/tasks.parquet")
    info = {"codebase_version": "v3.0", "fps": FPS, "chunks_size": 1000, "total_episodes": 3, "features": features(False),
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"}
    (root / "meta/info.json").write_text(json.dumps(info))
    return eps


def _mk(path):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    return path


def test_v21_reads_back_frame_exact_with_tasks_and_lengths(tmp_path):
    root = tmp_path / "koch_pick"
    eps = write_v21(root)
    out = tmp_path / "demos.h5"
    rep = lerobot.import_lerobot(root, out, progress=False)
    assert (rep.written, rep.existing, rep.errors) == (3, 0, [])
    with EpisodeStore(out) as st:
        assert st.keys() == [f"koch_pick/episode_{i:06d}" for i in range(3)]
        for i, key in enumerate(st.keys()):
            ep, want = st.read(key), eps[i]
            n = LENGTHS[i]
            assert ep.length == n - 1 and sorted(ep.frames) == ["top", "wrist"]
            np.testing.assert_array_equal(ep.frames["top"], want["top"])  # lossless h264 rgb: exact
            np.testing.assert_array_equal(ep.frames["wrist"], want["wrist"])  # PNG in the parquet
            np.testing.assert_array_equal(ep.actions, want["action"][:-1])
            np.testing.assert_array_equal(ep.proprio, want["state"])
            assert ep.success.tolist() == [False] * (n - 1) + [True]  # no success column: demo ends in success
            assert ep.task == ep.instruction == TASKS[i % 2]
            assert ep.info["version"] == "v2.1" and ep.info["fps"] == FPS and ep.info["episode_index"] == i
    # one camera by short name, renamed task, downsampled
    ds = lerobot.open_lerobot(root)
    ep = lerobot.read_episode(ds, 0, cameras=["top"], num_frames=4, task_names={TASKS[0]: "pick-cube"})
    kept = np.round(np.linspace(0, 11, 4)).astype(int)
    assert list(ep.frames) == ["top"] and ep.info["frame_indices"] == kept.tolist()
    np.testing.assert_array_equal(ep.frames["top"], eps[0]["top"][kept])
    np.testing.assert_array_equal(ep.actions, eps[0]["action"][kept[:-1]])
    assert ep.task == "pick-cube" and ep.instruction == TASKS[0]
    with pytest.raises(lerobot.LeRobotError, match=r"no camera 'side' \(has \['top', 'wrist'\]\)"):
        lerobot.read_episode(ds, 0, cameras=["side"])


def test_v30_shared_files_episode_boundaries_and_lossy_video(tmp_path):
    root = tmp_path / "v3set"
    eps = write_v30(root)
    ds = lerobot.open_lerobot(root)
    assert ds.version == "v3.0" and ds.tasks == {0: TASKS[0], 1: TASKS[1]} and sorted(ds.episodes) == [0, 1, 2]
    assert ds.episodes[1].videos["observation.images.top"][1] == pytest.approx(1.2)
    out = tmp_path / "v3.h5"
    rep = lerobot.import_lerobot(root, out, num_frames=8, progress=False)
    assert (rep.written, rep.errors) == (3, [])
    every = np.concatenate([e["top"] for e in eps]).astype(float)  # all frames of all episodes
    offsets = np.cumsum([0] + LENGTHS[:-1])
    with EpisodeStore(out) as st:
        for i in range(3):
            ep = st.read(f"v3set/episode_{i:06d}")
            n = LENGTHS[i]
            kept = np.round(np.linspace(0, n - 1, min(8, n))).astype(int)
            assert ep.info["frame_indices"] == kept.tolist() and ep.length == len(kept) - 1
            got = ep.frames["top"].astype(float)
            err = np.abs(got[:, None] - every[None]).mean(axis=(2, 3, 4))  # (k, all frames)
            # lossy: close to its own frame, and nearest to exactly that frame of that episode
            assert np.all(err[np.arange(len(kept)), offsets[i] + kept] < 3.0)
            assert err.argmin(axis=1).tolist() == (offsets[i] + kept).tolist()
            np.testing.assert_array_equal(ep.actions, eps[i]["action"][kept[:-1]])
            np.testing.assert_array_equal(ep.proprio, eps[i]["state"][kept])
            assert ep.success.tolist() == ([False] * (len(kept) - 1) + [True] if i == 0 else [False] * len(kept))
            assert ep.instruction == TASKS[i % 2]


def test_missing_or_corrupt_files_are_named_and_the_rest_imports(tmp_path):
    root = tmp_path / "broken"
    write_v21(root)
    os.remove(root / "videos/chunk-000/observation.images.top/episode_000001.mp4")
    (root / "data/chunk-000/episode_000002.parquet").write_bytes(b"PAR1 this is not parquet")
    out = tmp_path / "b.h5"
    rep = lerobot.import_lerobot(root, out, workers=2, progress=False)
    assert rep.written == 1 and len(rep.errors) == 2
    assert "broken/episode_000001" in rep.errors[0] and "episode_000001.mp4: video file not found" in rep.errors[0]
    assert "episode_000002.parquet: not a readable parquet file" in rep.errors[1]
    # resume after repair: only the missing episodes are decoded
    write_v21(tmp_path / "fixed")
    for rel in ("videos/chunk-000/observation.images.top/episode_000001.mp4", "data/chunk-000/episode_000002.parquet"):
        os.replace(tmp_path / "fixed" / rel, root / rel)
    rep2 = lerobot.import_lerobot(root, out, progress=False)
    assert (rep2.written, rep2.existing, rep2.errors) == (2, 1, [])
    # a truncated video: the frames past its end are reported, not invented
    ds = lerobot.open_lerobot(root)
    vpath = ds.episodes[0].videos["observation.images.top"][0]
    with pytest.raises(lerobot.LeRobotError, match="no frame within 0.0500s of timestamps"):
        lerobot.decode_video_frames(vpath, [0.0, 5.0], FPS)
    # metadata problems
    os.remove(root / "meta/tasks.jsonl")
    with pytest.raises(lerobot.LeRobotError, match=r"meta/tasks.jsonl: file not found"):
        lerobot.open_lerobot(root)
    with pytest.raises(lerobot.LeRobotError, match="meta/info.json: file not found"):
        lerobot.open_lerobot(tmp_path / "nothing")
