"""RewardModel handle + export: run folder == model folder bit for bit, Hub ids, refusals, release .pth in torch."""

import argparse
import json
import os
import stat
import subprocess
import sys

import jax
import numpy as np
import pytest

from rewind_jax.checkpoint import RunCheckpoints, config_to_json
from rewind_jax.data.store import TrajectoryStore
from rewind_jax.encoders import EncoderMismatchError, load_frame_encoder
from rewind_jax.export import main as export_main
from rewind_jax.reward.handle import ModelFolderError, RewardModel, rewards_from_progress
from rewind_jax.reward.model import RewardModelConfig

TINY = RewardModelConfig(frame_dim=24, text_dim=12, d_model=32, num_heads=4, num_layers=2, ff_dim=64, head_dim=16,
                         num_frames=8)
MINILM = {"name": "minilm-l6-meanpool", "kind": "minilm", "source": None, "normalize": False}
TASKS = {"open-drawer": ["open the drawer", "pull the drawer open"], "push-cube": ["push the cube to the goal"]}


def make_run(root, cfg=TINY, *, frame_encoder=None, text_encoder=MINILM, tasks=TASKS, seed=0, steps=(40, 50),
             text_embeddings=None):
    """A reward run folder as train.py writes it (config.json + orbax 'best' and 'last' train states with
    perturbed parameters), trained on a TrajectoryStore saved beside it. Returns (run_dir, store)."""
    from rewind_jax.reward.handle import expected_shapes, unflatten_params
    from rewind_jax.reward.trainer import RewardTrainConfig, RewardTrainState, make_optimizer

    root = str(root)
    os.makedirs(root, exist_ok=True)
    fe = frame_encoder or load_frame_encoder("state", state_dim=6, width=cfg.frame_dim)
    rng = np.random.default_rng(seed)
    names = list(tasks)
    trajs = [rng.normal(size=(n, cfg.frame_dim)).astype(np.float32) for n in (9, 14, 11, 20)]
    emb = text_embeddings or {t: rng.normal(size=(len(v), cfg.text_dim)).astype(np.float32) for t, v in tasks.items()}
    te = {**text_encoder, "dim": cfg.text_dim}
    store = TrajectoryStore.build(trajs, [names[k % len(names)] for k in range(4)], emb, instruction_texts=tasks,
                                  metadata={"frame_encoder": fe.name, "frame_encoder_info": fe.metadata,
                                            "text_encoder": te["name"], "text_encoder_info": te, "source": "test"})
    store_path = os.path.join(root, "train_demos.emb.h5")
    store.save(store_path)
    run = os.path.join(root, "run")
    train_cfg = RewardTrainConfig(steps=steps[1])
    conf = {"model": config_to_json(cfg), "reward": config_to_json(train_cfg), "data": {"train": store_path},
            "data_metadata": {"frame_encoder": fe.name, "text_encoder": te["name"], "source": "test"}}
    ckpt = RunCheckpoints(run, conf)
    for i, step in enumerate(steps):  # best (earlier, one set of weights), then last (another)
        r = np.random.default_rng(seed * 10 + i)
        params = unflatten_params({k: (r.normal(size=v) / np.sqrt(v[0] if len(v) > 1 else 4.0)).astype(np.float32)
                                   + (1.0 if k.endswith("scale") else 0.0) for k, v in expected_shapes(cfg).items()})
        s = RewardTrainState(step=np.int32(step), params=params, opt_state=make_optimizer(train_cfg).init(params),
                             rng=np.asarray(jax.random.key_data(jax.random.PRNGKey(i))))
        if i == 0:
            ckpt.maybe_save_best(step, s, 0.5)
        ckpt.save_last(step, s)
    ckpt.close()
    return run, store


def _saved_state(run):
    """A target with the structure make_run saved (what train_reward saves: a RewardTrainState)."""
    from rewind_jax.reward.handle import expected_shapes, unflatten_params
    from rewind_jax.reward.trainer import RewardTrainConfig, RewardTrainState, make_optimizer

    params = unflatten_params({k: np.zeros(v, np.float32) for k, v in expected_shapes(TINY).items()})
    return RewardTrainState(step=np.int32(0), params=params, opt_state=make_optimizer(RewardTrainConfig()).init(params),
                            rng=np.zeros(2, np.uint32))


def store_inputs(store):
    frames, lengths = store.padded()
    return frames, lengths, store.instructions[store.instr_start[store.traj_task]]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    run, store = make_run(root)
    os.makedirs(os.path.join(run, "eval"))
    with open(os.path.join(run, "eval", "metrics.json"), "w") as f:
        json.dump({"schema": "rewind-reward-eval/1", "splits": {"eval": {
            "demo_alignment": {"pearson": 0.91, "spearman": 0.88},
            "confusion": {"summary": {"margin": 0.4, "n_tasks": 2, "video_to_instruction_accuracy": 1.0}}}}}, f)
    out = os.path.join(root, "models", "tiny")
    assert export_main(["--ckpt", run, "--out", out]) == 0
    return run, store, out


def test_run_folder_and_model_folder_give_the_same_rewards_bit_for_bit(exported):
    from rewind_jax.reward import model as M

    run, store, out = exported
    a, b = RewardModel.load(run, "best"), RewardModel.from_pretrained(out)
    frames, lengths, text = store_inputs(store)
    ra, rb = a.prefix_rewards(frames, lengths, text), b.prefix_rewards(frames, lengths, text)
    np.testing.assert_array_equal(ra, rb)
    assert ra.std() > 0.01 and np.all(ra[np.arange(len(lengths)), lengths - 1] > 0)
    # the parameters are those of a full restore of the train state (what the trainer's loader reads)
    ckpt = RunCheckpoints(run)
    full = ckpt.restore(_saved_state(run), which="best")
    ckpt.close()
    jax.tree_util.tree_map(np.testing.assert_array_equal, jax.device_get(full.params), jax.device_get(b.params))
    # and the rewards those of the library call (same padded shapes as the handle's: one compile, same bits)
    fp = np.zeros((4, 32, TINY.frame_dim), np.float32)
    fp[:, :frames.shape[1]] = frames
    lib = np.asarray(M.prefix_rewards(full.params, fp, lengths, text, cfg=TINY))[:, :frames.shape[1]]
    np.testing.assert_array_equal(ra, lib)
    # 'last' is other weights; the folder records which checkpoint it holds
    c = RewardModel.load(run, "last")
    assert c.info["source"]["step"] == 50 and a.info["source"]["step"] == 40
    assert np.abs(c.prefix_rewards(frames, lengths, text) - ra).max() > 1e-3
    # what the folder says about itself
    assert (b.frame_encoder_name, b.text_encoder_name, b.num_frames) == ("state-pad-24", "minilm-l6-meanpool", 8)
    assert b.frame_encoder["kind"] == "state" and b.frame_encoder["preprocessing"]["state_dim"] == 6
    assert b.instructions == TASKS and b.config == TINY
    np.testing.assert_array_equal(b.instruction_embedding("pull the drawer open"), store.task_instructions("open-drawer")[1])
    np.testing.assert_array_equal(b.instruction_embedding("push-cube"), store.task_instructions("push-cube")[0])
    assert b.instruction_embedding("dance") is None
    conf = json.load(open(os.path.join(out, "config.json")))
    assert conf["format"] == "rewind-jax-reward-model" and conf["format_version"] == 1
    assert conf["training"]["checkpoint"] == "best" and conf["training"]["step"] == 40
    card = open(os.path.join(out, "README.md")).read()
    assert "python -m rewind_jax.export --ckpt" in card and "demo_alignment_spearman | 0.880" in card
    assert "layer_1.self_attn.in_proj.kernel` [32, 96]" in card and "open the drawer" in card
    assert sorted(os.listdir(os.path.dirname(out))) == ["tiny"]  # no temporary folder left behind
    # labelling: action t gets the progress after it, the bonus on the last action of a success
    k = 1
    f = store.trajectory(k)
    lab = b.label_episode(f, text[k], success=True, bonus=200.0)
    np.testing.assert_allclose(lab[:-1], ra[k, 1:lengths[k] - 1], atol=1e-6)
    assert lab[-1] == pytest.approx(ra[k, lengths[k] - 1] + 200.0, abs=1e-4)
    np.testing.assert_array_equal(rewards_from_progress(ra[k, :lengths[k]], False), ra[k, 1:lengths[k]])
    # checks against stores and encoders
    b.check_store(store)
    b.check_encoder(load_frame_encoder("state", state_dim=6, width=24))
    with pytest.raises(EncoderMismatchError, match="frame_encoder: this reward model reads 'state-pad-24'"):
        b.check_encoder(load_frame_encoder("state", state_dim=6, width=24, mode="linear"))
    assert b.build_frame_encoder().name == "state-pad-24"


def test_a_store_from_other_encoders_does_not_describe_the_run(exported, tmp_path, capsys):
    run, store, _ = exported
    other = TrajectoryStore.build([store.trajectory(0)], ["t"], {"t": store.instructions[:1]},
                                  metadata={"frame_encoder": "dinov2-vitb14", "text_encoder": "minilm-l6-meanpool"})
    other.save(tmp_path / "other.h5")
    with pytest.raises(ModelFolderError, match=r"other.h5: metadata frame_encoder is 'dinov2-vitb14', but the run .* "
                                               r"was trained on 'state-pad-24' \(config.json data_metadata.frame_encoder\)"):
        RewardModel.load(run, data=str(tmp_path / "other.h5"))
    assert export_main(["--ckpt", run, "--data", str(tmp_path / "other.h5"), "--out", str(tmp_path / "m")]) == 2
    assert "metadata frame_encoder is 'dinov2-vitb14'" in capsys.readouterr().err and not (tmp_path / "m").exists()


def test_export_refuses_to_replace_and_overwrites_atomically(exported, capsys):
    run, _, out = exported
    assert export_main(["--ckpt", run, "--out", out]) == 2
    assert "already exists (pass --overwrite" in capsys.readouterr().err
    before = open(os.path.join(out, "model.safetensors"), "rb").read()
    assert export_main(["--ckpt", run, "--which", "last", "--out", out, "--overwrite"]) == 0
    assert open(os.path.join(out, "model.safetensors"), "rb").read() != before
    assert RewardModel.from_pretrained(out).info["training"]["step"] == 50
    assert sorted(os.listdir(os.path.dirname(out))) == ["tiny"]
    assert export_main(["--ckpt", run, "--out", out, "--overwrite"]) == 0  # back to 'best' for the other tests
    # readable by others as mkdir / open would make them (umask 022 here), not the temp folder's 0o700
    mask = os.umask(0o022)
    os.umask(mask)
    assert stat.S_IMODE(os.stat(out).st_mode) == 0o777 & ~mask
    for f in os.listdir(out):
        assert stat.S_IMODE(os.stat(os.path.join(out, f)).st_mode) == 0o666 & ~mask, f


def test_device_rewards_are_the_trainer_loaders_numbers(exported):
    """rm.device_prefix_rewards / device_final_rewards at the caller's shapes = reward.model's functions on the
    parameters of reward.trainer.load_reward_checkpoint (which the callers outside rl/ used), bit for bit."""
    import jax.numpy as jnp

    from rewind_jax.reward import model as M
    from rewind_jax.reward.handle import describe_reward_checkpoint
    from rewind_jax.reward.trainer import describe_reward_checkpoint as old_describe, load_reward_checkpoint

    run, store, _ = exported
    frames, lengths, text = (jnp.asarray(x) for x in store_inputs(store))
    for which in ("best", "last"):
        rm = RewardModel.load(run, which)
        params, cfg, _ = load_reward_checkpoint(run, which)
        assert rm.config == cfg
        np.testing.assert_array_equal(rm.device_prefix_rewards(frames, lengths, text),
                                      M.prefix_rewards(params, frames, lengths, text, cfg=cfg))
        np.testing.assert_array_equal(rm.device_final_rewards(frames, lengths, text),
                                      M.final_rewards(params, frames, lengths, text, cfg=cfg))
        assert describe_reward_checkpoint(run, which)["step"] == rm.info["source"]["step"]
    assert old_describe is describe_reward_checkpoint  # the trainer's name still works


def test_handle_needs_no_optax_or_trainer(exported):
    run, _, out = exported
    code = ("import sys\nfrom rewind_jax.reward.handle import RewardModel\n"
            f"a = RewardModel.load({run!r}); b = RewardModel.from_pretrained({out!r})\n"
            "bad = [m for m in ('optax', 'rewind_jax.reward.trainer', 'torch') if m in sys.modules]\n"
            "print('LOADED', a.num_frames, b.num_frames, bad)")
    env = {**os.environ, "PYTHONPATH": os.path.dirname(os.path.dirname(os.path.abspath(__file__)))}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "LOADED 8 8 []" in r.stdout


def test_hub_id_goes_through_snapshot_download(exported, monkeypatch):
    import huggingface_hub

    _, store, out = exported
    calls = []

    def fake(repo_id, revision=None, cache_dir=None, allow_patterns=None, **kw):
        calls.append((repo_id, revision, tuple(allow_patterns)))
        return out

    monkeypatch.setattr(huggingface_hub, "snapshot_download", fake)
    m = RewardModel.from_pretrained("someone/rewind-tiny", revision="v1")
    assert calls == [("someone/rewind-tiny", "v1", ("config.json", "model.safetensors", "instructions.safetensors",
                                                    "README.md"))]
    frames, lengths, text = store_inputs(store)
    np.testing.assert_array_equal(m.prefix_rewards(frames, lengths, text),
                                  RewardModel.from_pretrained(out).prefix_rewards(frames, lengths, text))

    def offline(**kw):
        raise OSError("no network")

    monkeypatch.setattr(huggingface_hub, "snapshot_download", offline)
    with pytest.raises(ModelFolderError, match=r"someone/gone: not a local folder, and fetching it .* no network"):
        RewardModel.from_pretrained("someone/gone")
    with pytest.raises(ModelFolderError, match="not a Hugging Face Hub id"):
        RewardModel.from_pretrained("./no/such/folder")


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return str(dst)


def test_folder_for_other_encoders_or_frame_count_is_refused(exported, tmp_path):
    _, _, out = exported
    with pytest.raises(ModelFolderError) as e:
        RewardModel.from_pretrained(out, frame_encoder="dinov2-vitb14", text_encoder="minilm-l12-meanpool",
                                    num_frames=16)
    msg = str(e.value)
    assert "config.json: this model folder does not fit" in msg
    for needle in ("frame_encoder is 'state-pad-24', expected 'dinov2-vitb14'",
                   "text_encoder is 'minilm-l6-meanpool', expected 'minilm-l12-meanpool'",
                   "num_frames is 8, expected 16"):
        assert needle in msg
    with pytest.raises(ModelFolderError, match=r"^[^;]*num_frames is 8, expected 16$"):
        RewardModel.from_pretrained(out, frame_encoder="state-pad-24", num_frames=16)
    # a config.json that contradicts itself
    bad = _copy(out, tmp_path / "bad")
    conf = json.load(open(os.path.join(bad, "config.json")))
    conf["num_frames"] = 16
    json.dump(conf, open(os.path.join(bad, "config.json"), "w"))
    with pytest.raises(ModelFolderError, match="config.json: num_frames is 16 but model.num_frames is 8"):
        RewardModel.from_pretrained(bad)
    conf["num_frames"], conf["frame_encoder"]["dim"] = 8, 768
    json.dump(conf, open(os.path.join(bad, "config.json"), "w"))
    with pytest.raises(ModelFolderError, match="frame_encoder.dim is 768 but model.frame_dim is 24"):
        RewardModel.from_pretrained(bad)
    conf["frame_encoder"]["dim"], conf["format"] = 24, "something-else"
    json.dump(conf, open(os.path.join(bad, "config.json"), "w"))
    with pytest.raises(ModelFolderError, match="format is 'something-else', expected 'rewind-jax-reward-model'"):
        RewardModel.from_pretrained(bad)


def test_truncated_or_foreign_safetensors_is_refused(exported, tmp_path):
    from safetensors.numpy import save_file

    _, _, out = exported
    d = _copy(out, tmp_path / "m")
    w = os.path.join(d, "model.safetensors")
    data = open(w, "rb").read()
    open(w, "wb").write(data[: len(data) // 2])
    with pytest.raises(ModelFolderError, match=r"model.safetensors: sha256 .* does not match config.json weights.sha256"):
        RewardModel.from_pretrained(d)
    conf = json.load(open(os.path.join(d, "config.json")))
    del conf["weights"]["sha256"]  # without the checksum, the safetensors reader itself must notice
    json.dump(conf, open(os.path.join(d, "config.json"), "w"))
    with pytest.raises(ModelFolderError, match="model.safetensors: not a readable safetensors file, truncated or corrupt"):
        RewardModel.from_pretrained(d)
    open(w, "wb").write(b"\x00" * 64)
    with pytest.raises(ModelFolderError, match="not a readable safetensors file"):
        RewardModel.from_pretrained(d)
    # a foreign file (e.g. an encoder's weights) in its place
    save_file({"embeddings.patch_embeddings.projection.weight": np.zeros((4, 3, 2, 2), np.float32)}, w)
    with pytest.raises(ModelFolderError, match=r"metadata format is None, expected 'rewind-jax-reward': a foreign "
                                               r"safetensors file \(its tensors: \['embeddings.patch"):
        RewardModel.from_pretrained(d)
    # our format, another model's tensors
    other = RewardModel.from_pretrained(out)
    from rewind_jax.reward.handle import flatten_params

    flat = flatten_params(other.params)
    flat["head_4.kernel"] = np.zeros((16, 2), np.float32)
    del flat["layer_1.norm2.bias"]
    save_file(flat, w, metadata={"format": "rewind-jax-reward", "format_version": "1"})
    with pytest.raises(ModelFolderError) as e:
        RewardModel.from_pretrained(d)
    assert "missing tensors ['layer_1.norm2.bias']" in str(e.value)
    assert "head_4.kernel: (16, 2) (expected (16, 1))" in str(e.value)


def test_release_pth_loads_into_a_torch_model_of_the_release_layout(exported, tmp_path):
    import torch

    from rewind_jax.reward.release_weights import load_release_checkpoint
    from tests.data.test_release import TorchReWiND, jax_apply

    jax.config.update("jax_default_matmul_precision", "highest")
    run, _, _ = exported
    path = str(tmp_path / "rewind.pth")
    assert export_main(["--ckpt", run, "--format", "release", "--out", path]) == 0
    with torch.serialization.safe_globals([argparse.Namespace]):
        ckpt = torch.load(path, weights_only=True)
    assert sorted(ckpt) == ["args", "epoch", "model_state_dict", "optimizer_state_dict", "scheduler_state_dict"]
    args = ckpt["args"]
    assert (args.max_length, args.num_heads, args.hidden_dim) == (8, 4, 32)
    assert args.subsample_video is True  # the release's online reward wrapper reads it (AttributeError without)
    m = TorchReWiND(TINY.frame_dim, TINY.text_dim, TINY.d_model, args.num_heads, TINY.num_layers, TINY.ff_dim,
                    TINY.head_dim)
    m.load_state_dict(ckpt["model_state_dict"], strict=True)
    m.eval()
    rng = np.random.default_rng(3)
    frames = rng.standard_normal((4, 8, TINY.frame_dim)).astype(np.float32)
    text = rng.standard_normal((4, TINY.text_dim)).astype(np.float32)
    with torch.no_grad():
        ref = m(torch.from_numpy(frames), torch.from_numpy(text)).numpy()
    rm = RewardModel.load(run, "best")
    ours = np.asarray(jax_apply(TINY)(rm.params, frames, text))
    assert ref.std() > 0.01
    np.testing.assert_allclose(ours, ref, atol=1e-5, rtol=0)
    # and the importer reads it back to the same parameters
    params, cfg, info = load_release_checkpoint(path)
    assert cfg == TINY and info["config_source"]["num_heads"] == "args.num_heads"
    jax.tree_util.tree_map(np.testing.assert_array_equal, jax.device_get(params), jax.device_get(rm.params))
