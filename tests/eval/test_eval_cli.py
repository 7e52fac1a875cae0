"""eval.py end to end: a tiny trained reward run, stores on disk, the three subcommands."""

import json
import math
import os
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest

from rewind_jax.reward.sampler import ClipSamplerConfig
from rewind_jax.data.store import TrajectoryStore
from rewind_jax.data.synthetic import synthetic_store
from rewind_jax.reward.model import RewardModelConfig, prefix_rewards
from rewind_jax.reward.trainer import RewardTrainConfig, train_reward

from tests.paths import ROOT  # noqa: E402  (the repo root)
sys.path.insert(0, ROOT)
import eval as eval_cli  # noqa: E402  (the repo-root script)

SYN = dict(frame_dim=8, text_dim=4, num_tasks=3, demos_per_task=2, min_length=5, max_length=12)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def rollouts_from(store: TrajectoryStore) -> TrajectoryStore:
    """Per task: a success (a whole demo), a near-success (70% of it, then holding still) and a failure
    (25%, then holding still), all as long as the demo."""
    trajs, tasks, outs = [], [], []
    for j, name in enumerate(store.task_names):
        demo = store.trajectory(int(store.trajectories_of(j)[0]))
        L = len(demo)
        for outcome, frac in (("failure", 0.25), ("near-success", 0.7), ("success", 1.0)):
            n = max(1, int(frac * L))
            trajs.append(np.concatenate([demo[:n], np.repeat(demo[n - 1:n], L - n, 0)]))
            tasks.append(name), outs.append(outcome)
    return TrajectoryStore.build(trajs, tasks, {n: store.task_instructions(n) for n in store.task_names},
                                 outcomes=outs, task_order=store.task_names, metadata=dict(store.metadata))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("evalcli")
    train = synthetic_store(**SYN)
    held = synthetic_store(**SYN, demo_seed=777)
    model_cfg = RewardModelConfig(frame_dim=8, text_dim=4, d_model=16, num_heads=2, num_layers=1, ff_dim=32,
                                  head_dim=8)
    run = str(root / "run")
    train_reward(model_cfg, ClipSamplerConfig(batch_size=16),
                 RewardTrainConfig(steps=4, eval_every=2, log_every=2, steps_per_call=2), train, run,
                 progress=False)  # no eval_store; 'best' is chosen on one held-out demo per task (validation)
    data = root / "data"
    train.save(data / "train_demos.emb.h5")
    held.save(data / "eval_demos.emb.h5")
    rollouts_from(held).save(data / "eval_rollouts.emb.h5")
    bad = synthetic_store(**{**SYN, "frame_dim": 6})
    bad.save(root / "bad.emb.h5")
    return {"root": root, "run": run, "data": str(data), "bad": str(root / "bad.emb.h5")}


def finite_numbers(obj, path=""):
    """(path, value) of every number in a JSON tree; the caller checks they are finite."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from finite_numbers(v, f"{path}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from finite_numbers(v, f"{path}[{i}]")
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        yield path, obj


def check_png(path):
    with open(path, "rb") as f:
        assert f.read(8) == PNG_MAGIC, path
    img = iio.imread(path)
    assert img.ndim == 3 and img.shape[0] > 50 and img.shape[1] > 50 and img.shape[2] in (3, 4), (path, img.shape)


def test_reward_folder_both_splits_one_compile(setup, tmp_path, capsys):
    out = str(tmp_path / "ev")
    before = prefix_rewards._cache_size()
    res = eval_cli.main(["reward", "--ckpt", setup["run"], "--data", setup["data"], "--out", out,
                         "--which", "last", "--chunk-size", "16"])
    # Both splits (P=39 and P=30 pairs, T padded to 16) go through one (16, 16, 8) shape: at most one
    # compile (none if another test file already compiled that shape in this session).
    assert prefix_rewards._cache_size() - before <= 1
    printed = capsys.readouterr().out
    assert "(a) demo reward alignment" in printed and "eval (3 tasks)" in printed and "train (3 tasks)" in printed

    with open(os.path.join(out, "metrics.json")) as f:
        m = json.load(f)
    assert m["schema"] == eval_cli.METRICS_SCHEMA
    ck = m["checkpoint"]
    assert (ck["run_dir"], ck["requested"], ck["which"], ck["step"]) == (setup["run"], "last", "last", 4)
    assert ck["short"] == "last step 4" and ck["selected_on"] is None and not ck["test_set_selected"]
    assert printed.startswith("checkpoint: last (step 4)")
    assert m["data"]["eval"] == {"demos": os.path.join(setup["data"], "eval_demos.emb.h5"),
                                 "rollouts": os.path.join(setup["data"], "eval_rollouts.emb.h5"),
                                 "frame_dtype": {"demos": "float32", "rollouts": "float32"}}  # 8-D: float32
    assert m["data"]["train"]["demos"].endswith("train_demos.emb.h5")
    assert set(m["splits"]) == {"eval", "train"}
    ev, tr = m["splits"]["eval"], m["splits"]["train"]
    for split in (ev, tr):
        assert {"schema", "tasks", "n_demos", "demo_alignment", "confusion", "rollout_ranking",
                "input_robustness", "settings"} <= set(split)
        assert "reward_curves" not in split
        assert split["n_demos"] == 6 and len(split["confusion"]["matrix"]) == 3
        assert split["input_robustness"] is not None
        assert split["settings"]["chunk_size"] == 16
    assert ev["rollout_ranking"] is not None and tr["rollout_ranking"] is None  # train demos only
    assert ev["settings"]["pairs"] == 6 * 3 + 6 * 2 + 9 and ev["settings"]["reward_calls"] == 3
    for name, v in [*finite_numbers(ev["demo_alignment"]), *finite_numbers(ev["confusion"]),
                    *finite_numbers(ev["rollout_ranking"]), *finite_numbers(ev["input_robustness"]),
                    *finite_numbers(tr["demo_alignment"])]:
        assert math.isfinite(v), name
    assert -1 <= ev["rollout_ranking"]["order_spearman"] <= 1

    with open(os.path.join(out, "reward_curves.json")) as f:
        curves = json.load(f)
    assert len(curves["eval"]["demo"]) == 6 and len(curves["eval"]["rollout"]) == 9
    assert {c["outcome"] for c in curves["eval"]["rollout"]} == {"failure", "near-success", "success"}
    figs = res["files"]["figures"]
    assert sorted(os.path.basename(p) for p in figs) == sorted(
        ["eval_confusion.png", "eval_demo_reward_curves.png", "eval_rollout_reward_curves.png",
         "train_confusion.png", "train_demo_reward_curves.png"])
    for p in figs:
        check_png(p)


def test_reward_command_line_default_out(setup):
    """The real command line, files given one by one, output in the run folder."""
    d = setup["data"]
    proc = subprocess.run(
        [sys.executable, os.path.join(ROOT, "eval.py"), "reward", "--ckpt", setup["run"],
         "--data", os.path.join(d, "eval_demos.emb.h5"), "--rollouts", os.path.join(d, "eval_rollouts.emb.h5")],
        capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "rew. order rho" in proc.stdout
    out = os.path.join(setup["run"], "eval")
    with open(os.path.join(out, "metrics.json")) as f:
        m = json.load(f)
    assert list(m["splits"]) == ["eval"] and m["checkpoint"]["which"] == "best"
    best = json.load(open(os.path.join(setup["run"], "checkpoints", "best.json")))
    assert m["checkpoint"]["selected_on"] == "validation" and m["checkpoint"]["step"] == best["step"]
    assert proc.stdout.startswith(f"checkpoint: best on validation (val/demo_spearman {best['value']:.3f}")
    assert m["splits"]["eval"]["rollout_ranking"]["order_spearman"] is not None
    for p in ("eval_confusion.png", "eval_demo_reward_curves.png", "eval_rollout_reward_curves.png"):
        check_png(os.path.join(out, p))


def test_reward_release_protocol_flag(setup, tmp_path):
    """--protocol release scores one clip per video and says so in the report."""
    out = str(tmp_path / "rel")
    res = eval_cli.main(["reward", "--ckpt", setup["run"], "--data", setup["data"], "--out", out,
                         "--protocol", "release"])
    m = json.load(open(os.path.join(out, "metrics.json")))
    for split in res["splits"]:
        st = m["splits"][split]["settings"]
        assert st["protocol"] == "release" and st["drop_first_prefix"] is True
    curves = json.load(open(os.path.join(out, "reward_curves.json")))
    from rewind_jax.reward.handle import RewardModel

    nf = RewardModel.load(setup["run"]).num_frames
    assert {len(c["rewards"]) for c in curves["eval"]["demo"]} == {nf}  # every video one clip of the model's frames


def test_reward_dims_mismatch_and_bad_inputs(setup, tmp_path):
    with pytest.raises(eval_cli.EvalError, match=r"--data .*bad\.emb\.h5.*frame_dim=6.*expects frame_dim=8"):
        eval_cli.main(["reward", "--ckpt", setup["run"], "--data", setup["bad"], "--out", str(tmp_path)])
    with pytest.raises(eval_cli.EvalError, match=r"--rollouts .*frame_dim=6"):
        eval_cli.main(["reward", "--ckpt", setup["run"], "--data", os.path.join(setup["data"], "eval_demos.emb.h5"),
                       "--rollouts", setup["bad"], "--out", str(tmp_path)])
    raw = tmp_path / "raw"
    raw.mkdir()
    (raw / "eval_demos.h5").write_bytes(b"")
    with pytest.raises(eval_cli.EvalError, match=r"without eval_demos\.emb\.h5.*rewind_jax\.encoders\.encode"):
        eval_cli.main(["reward", "--ckpt", setup["run"], "--data", str(raw)])
    assert os.listdir(raw) == ["eval_demos.h5"]  # nothing written beside the raw file
    with pytest.raises(SystemExit):  # tyro rejects a bad choice
        eval_cli.main(["reward", "--ckpt", setup["run"], "--data", setup["data"], "--which", "first"])


def test_cli_prints_user_errors_without_traceback(setup, capsys):
    assert eval_cli.cli(["reward", "--ckpt", setup["run"], "--data", setup["bad"]]) == 2
    err = capsys.readouterr().err
    assert err.startswith("eval.py: error: --data ") and "frame_dim=6" in err and "Traceback" not in err
    assert eval_cli.cli(["reward", "--ckpt", str(setup["root"] / "nope"), "--data", setup["data"]]) == 2
    assert "no config.json" in capsys.readouterr().err


def test_cli_reraises_bugs(monkeypatch):
    def broken(argv):
        raise RuntimeError("a bug")
    monkeypatch.setattr(eval_cli, "main", broken)
    with pytest.raises(RuntimeError, match="a bug"):  # a bug keeps its traceback
        eval_cli.cli(["curves", "--runs", "x"])


def write_run(folder, task, seed, points, extra=()):
    os.makedirs(folder)
    with open(os.path.join(folder, "metrics.jsonl"), "w") as f:
        f.write(json.dumps({"step": 1, "phase": "reward", "train/loss": 0.3}) + "\n")
        for step, s in points:
            f.write(json.dumps({"step": step, "phase": "online", "env_step": step, "eval/success": s,
                                "task": task, "seed": seed}) + "\n")
        for line in extra:
            f.write(line + "\n")


def test_curves(tmp_path, capsys):
    runs = tmp_path / "runs"
    write_run(runs / "a0", "door-open", 0, [(100, 0.0), (200, 0.5), (300, 1.0)])
    write_run(runs / "a1", "door-open", 1, [(100, 0.0), (200, 0.25), (300, 0.75)])
    write_run(runs / "b0", "reach", 0, [(100, 0.5), (250, 1.0), (300, 1.0)])
    args = ["curves", "--runs", str(runs / "a0"), str(runs / "a1"), str(runs / "b0"), "--reps", "200"]
    res = eval_cli.main(args)
    printed = capsys.readouterr().out
    out = runs / "curves"  # default: the runs' common parent
    assert res["files"] == {"metrics": str(out / "metrics.json"), "table": str(out / "table.json"),
                            "iqm_figure": str(out / "iqm_by_method.png"), "figure": str(out / "learning_curves.png")}
    with open(out / "metrics.json") as f:
        m = json.load(f)
    rw = m["methods"]["rewind"]
    assert rw["final"]["env_step"] == 300
    assert rw["final"]["per_task_mean"] == {"door-open": 0.875, "reach": 1.0}
    assert rw["aggregate"]["n_runs"] == 3 and m["settings"]["reps"] == 200
    assert rw["per_task"]["door-open"]["steps"] == [100, 200, 250, 300]
    assert "IQM success at 100000 env steps" in printed and "(3 runs, step 300)" in printed
    check_png(out / "learning_curves.png")
    check_png(out / "iqm_by_method.png")

    one = eval_cli.main(["curves", "--runs", str(runs / "b0"), "--out", str(tmp_path / "o"), "--reps", "50"])
    assert one["methods"]["rewind"]["final"]["per_task_mean"] == {"reach": 1.0}
    assert eval_cli.default_curves_out([str(runs / "b0")]) == str(runs / "b0" / "curves")

    with pytest.raises(eval_cli.EvalError, match="not folders"):
        eval_cli.main(["curves", "--runs", str(tmp_path / "nope")])
    write_run(runs / "bad", "reach", 2, [], extra=['{"phase": "online", "eval/success": 0.5, "task": "reach"}'])
    with pytest.raises(ValueError, match=r"lacks field\(s\) \['env_step', 'seed'\]"):
        eval_cli.main(["curves", "--runs", str(runs / "bad"), "--reps", "10"])


def test_policy_forwarded(tmp_path, monkeypatch, capsys):
    argv = ["policy", "--ckpt", str(tmp_path / "o1"), "--task", "window-close", "--episodes", "3", "--video"]
    a = eval_cli.parse(argv)
    assert a == eval_cli.PolicyArgs(ckpt=str(tmp_path / "o1"), task="window-close", episodes=3, video=True)

    calls = []

    def evaluate_policy(run_dir, task, episodes, *, which, seed, video, out_dir, instruction_store):
        calls.append((run_dir, task, episodes, which, seed, video, out_dir, instruction_store))
        return {"success_rate": 0.5, "mean_length": 120.0, "episodes": episodes}

    from rewind_jax.eval import policy_eval
    monkeypatch.setattr(policy_eval, "evaluate_policy", evaluate_policy)
    res = eval_cli.main(argv)
    out = str(tmp_path / "o1" / "eval" / "window-close")
    assert calls == [(str(tmp_path / "o1"), "window-close", 3, "best", 0, True, out, None)]
    with open(os.path.join(out, "metrics.json")) as f:
        assert json.load(f) == {"success_rate": 0.5, "mean_length": 120.0, "episodes": 3}
    assert res["files"]["metrics"] == os.path.join(out, "metrics.json")
    assert "success_rate" in capsys.readouterr().out
    with pytest.raises(eval_cli.EvalError, match="--episodes: expected at least 1"):
        eval_cli.main(["policy", "--ckpt", "x", "--task", "t", "--episodes", "0"])


def test_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit) as e:
        eval_cli.main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert all(s in text for s in ("reward", "curves", "policy"))


def test_reward_refuses_a_best_checkpoint_selected_on_eval(setup, tmp_path):
    """A run made before the validation split chose 'best' on its --data.eval: scoring it is refused."""
    import shutil
    old = tmp_path / "old"
    shutil.copytree(setup["run"], old)
    cfg = json.load(open(old / "config.json"))
    cfg["reward"]["best_metric"] = "eval/demo_spearman"
    json.dump(cfg, open(old / "config.json", "w"))
    with pytest.raises(eval_cli.EvalError, match="selected on 'eval/demo_spearman'.*test-set selection.*--which last"):
        eval_cli.main(["reward", "--ckpt", str(old), "--data", setup["data"], "--out", str(tmp_path / "e")])
    res = eval_cli.main(["reward", "--ckpt", str(old), "--data", setup["data"], "--out", str(tmp_path / "e"),
                         "--which", "last"])
    assert res["checkpoint"]["which"] == "last" and res["checkpoint"]["short"] == "last step 4"


def test_reward_frame_dtype_of_a_release_file(tmp_path):
    """--frame-dtype float32 scores a release .h5's wide (DINOv2-like) frames unrounded: equal to scoring the
    file converted with `python -m rewind_jax.data.release h5 --frame-dtype float32`; the default ('auto')
    equals the float16 conversion; the two differ, and the report says which dtype each split was scored in."""
    import h5py

    from rewind_jax.data.release import main as release_main

    fd, td = 256, 384  # the release layout holds MiniLM (384-D) instructions
    r = np.random.default_rng(5)
    path = str(tmp_path / "metaworld_eval.h5")
    with h5py.File(path, "w") as f:
        for j, task in enumerate(("reach", "push", "soccer")):
            g = f.create_group(task)
            g.create_dataset("minilm_lang_embedding", data=r.standard_normal((1, td)).astype(np.float32))
            for i in range(2):  # smooth frames with fine detail that float16 rounds
                t = np.linspace(0, 1, 9 + 3 * i + j)[:, None]
                g.create_dataset(str(i), data=(t * r.standard_normal(fd) + 1.3 + 1e-3 * r.standard_normal(
                    (len(t), fd))).astype(np.float32))
    run = str(tmp_path / "run")
    train_reward(RewardModelConfig(frame_dim=fd, text_dim=td, d_model=16, num_heads=2, num_layers=1, ff_dim=32,
                                   head_dim=8), ClipSamplerConfig(batch_size=8),
                 RewardTrainConfig(steps=2, eval_every=2, log_every=2, steps_per_call=2),
                 synthetic_store(**{**SYN, "frame_dim": fd, "text_dim": td}), run, progress=False)

    def score(data, *flags):
        out = str(tmp_path / f"out{len(os.listdir(tmp_path))}")
        res = eval_cli.main(["reward", "--ckpt", run, "--data", data, "--out", out, "--which", "last", *flags])
        curves = [np.asarray(c["rewards"]) for c in res["reward_curves"]["eval"]["demo"]]
        return res, curves

    for dtype in ("float32", "float16"):
        release_main(["h5", path, str(tmp_path / f"{dtype}.emb.h5"), "--frame-dtype", dtype])
    res32, c32 = score(path, "--frame-dtype", "float32")
    res16, c16 = score(path)
    _, ref32 = score(str(tmp_path / "float32.emb.h5"))
    _, ref16 = score(str(tmp_path / "float16.emb.h5"))
    assert res32["data"]["eval"]["frame_dtype"] == {"demos": "float32", "rollouts": None}
    assert res16["data"]["eval"]["frame_dtype"] == {"demos": "float16", "rollouts": None}
    assert len(c32) == 6
    for a, b in zip(c32, ref32):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(c16, ref16):
        np.testing.assert_array_equal(a, b)
    assert max(np.abs(a - b).max() for a, b in zip(c32, c16)) > 1e-6  # float16 rounding moves the rewards
