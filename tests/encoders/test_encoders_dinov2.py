"""Flax DINOv2 vs transformers' PyTorch Dinov2Model / Dinov2WithRegistersModel (tiny random configs)."""

import jax
import numpy as np
import pytest
import torch

jax.config.update("jax_default_matmul_precision", "highest")

from transformers import Dinov2Config as HFDinov2Config, Dinov2Model, Dinov2WithRegistersConfig, \
    Dinov2WithRegistersModel  # noqa: E402

from rewind_jax.encoders import load_frame_encoder  # noqa: E402
from rewind_jax.encoders.dinov2 import Dinov2, bicubic_matrix, load_dinov2, resample_position_grid  # noqa: E402
from rewind_jax.encoders.preprocess import center_crop, crop_offsets, preprocess_frames  # noqa: E402

TINY = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=4, image_size=70, patch_size=14)


def _randomise(model, seed):
    # transformers' init leaves LayerNorms at 1/0, registers at 0, layerscale constant and position
    # embeddings tiny; perturb everything so each parameter (and the interpolation) shows in the output
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            scale = 1.0 if "position_embeddings" in name or "register" in name or "cls" in name else 0.1
            p.add_(scale * torch.randn(p.shape, generator=g))


@pytest.fixture(scope="module", params=[0, 3], ids=["plain", "registers"])
def checkpoint(request, tmp_path_factory):
    reg = request.param
    torch.manual_seed(reg)
    if reg:
        m = Dinov2WithRegistersModel(Dinov2WithRegistersConfig(num_register_tokens=reg, **TINY))
    else:
        m = Dinov2Model(HFDinov2Config(**TINY))
    _randomise(m, reg)
    m.eval()
    d = tmp_path_factory.mktemp(f"dino{reg}")
    m.save_pretrained(d)
    cfg, params, info = load_dinov2(str(d))
    return m, d, reg, cfg, params, info


# (70, 70): the checkpoint grid (no resampling); (42, 84): 3x6, down- and up-sampled; (100, 73): 7x5 with
# pixels left over that the stride-14 patching drops
@pytest.mark.parametrize("hw", [(70, 70), (42, 84), (100, 73)])
def test_matches_transformers(checkpoint, hw):
    m, d, reg, cfg, params, info = checkpoint
    assert cfg.num_register_tokens == reg and cfg.grid == 5 and cfg.antialias == bool(reg)
    assert info["revision"].startswith("sha256:")
    x = np.random.RandomState(hw[0]).randn(2, *hw, 3).astype(np.float32)
    with torch.no_grad():
        out = m(torch.from_numpy(x).permute(0, 3, 1, 2))
    f = jax.jit(lambda p, x: (Dinov2(cfg).apply(p, x, tokens=True), Dinov2(cfg).apply(p, x),
                              Dinov2(cfg, pooling="patch_mean").apply(p, x),
                              Dinov2(cfg, fuse_qkv=True).apply(p, x)))
    tokens, cls, mean, cls_fused = (np.asarray(a) for a in f(params, x))
    np.testing.assert_allclose(tokens, out.last_hidden_state.numpy(), atol=1e-5, rtol=0)
    np.testing.assert_allclose(cls, out.pooler_output.numpy(), atol=1e-5, rtol=0)
    np.testing.assert_allclose(cls_fused, out.pooler_output.numpy(), atol=1e-5, rtol=0)
    ref_mean = out.last_hidden_state[:, 1 + reg:].mean(1).numpy()
    np.testing.assert_allclose(mean, ref_mean, atol=1e-5, rtol=0)


def test_interpolation_mode_matters(checkpoint):
    # the other resampling kernel must give a visibly different output, so the parity test is sensitive
    m, d, reg, cfg, params, _ = checkpoint
    pos = params["params"]["position_embeddings"][0, 1:]
    for out in [(3, 6), (7, 5)]:
        a = resample_position_grid(pos, cfg.grid, *out, antialias=cfg.antialias)
        b = resample_position_grid(pos, cfg.grid, *out, antialias=not cfg.antialias)
        assert np.abs(np.asarray(a - b)).max() > 1e-2


@pytest.mark.parametrize("antialias", [False, True])
@pytest.mark.parametrize("sizes", [(37, 16), (5, 3), (5, 8), (16, 37), (4, 4), (6, 1)])
def test_bicubic_matrix_matches_torch(antialias, sizes):
    i, o = sizes
    x = torch.randn(1, 2, i, i + 1, dtype=torch.float64)
    y = torch.nn.functional.interpolate(x, size=(o, o + 2), mode="bicubic", align_corners=False,
                                        antialias=antialias).numpy()
    z = np.einsum("hi,wj,cij->chw", bicubic_matrix(i, o, antialias), bicubic_matrix(i + 1, o + 2, antialias), x[0].numpy())
    np.testing.assert_allclose(z, y[0], atol=1e-10)


@pytest.mark.parametrize("checkpoint", [3], indirect=True, ids=["registers"])
def test_frame_encoder_end_to_end(checkpoint):
    # uint8 frames -> centre crop -> [-1, 1] -> CLS, same as torch on the cropped, scaled image; batching
    # and bucket padding must not change results
    m, d, reg, *_ = checkpoint
    fe = load_frame_encoder("dinov2", str(d), crop=56, batch_size=4)
    assert fe.dim == 32 and fe.name == f"dinov2-vit-d32p14{'-reg3' if reg else ''}-crop56"
    assert fe.metadata["preprocessing"]["normalization"] == "release"
    frames = np.random.RandomState(0).randint(0, 256, (5, 60, 80, 3)).astype(np.uint8)
    emb = np.asarray(fe(frames))
    assert emb.shape == (5, 32) and emb.dtype == np.float32
    top, left = crop_offsets(60, 80, 56)
    x = frames[:, top:top + 56, left:left + 56].astype(np.float32) / 127.5 - 1.0
    with torch.no_grad():
        ref = m(torch.from_numpy(x).permute(0, 3, 1, 2)).pooler_output.numpy()
    np.testing.assert_allclose(emb, ref, atol=1e-5, rtol=0)
    np.testing.assert_allclose(np.asarray(fe(frames[2:3])), ref[2:3], atol=1e-5, rtol=0)
    np.testing.assert_allclose(np.asarray(fe(jax.numpy.asarray(frames))), emb, atol=1e-6, rtol=0)
    bf = load_frame_encoder("dinov2", str(d), "bfloat16", crop=56)
    e16 = np.asarray(bf(frames[:4]))
    assert e16.dtype == np.float32 and np.abs(e16 - ref[:4]).max() < 0.1 * np.abs(ref).max()
    # 'auto' attention is cuDNN only for 16-bit compute on a GPU; these CPU runs take the einsum path
    assert bf.metadata["attention"] == ("cudnn" if jax.default_backend() == "gpu" else "xla")
    assert fe.metadata["attention"] == "xla"


def test_compute_params_casts_once_with_identical_outputs(checkpoint):
    """16-bit weights cast once at load give bit-identical embeddings to float32 weights cast per call."""
    from rewind_jax.encoders.dinov2 import compute_params
    m, d, reg, cfg, params, info = checkpoint
    bf = jax.numpy.bfloat16
    pc = compute_params(params, bf)
    assert compute_params(params, jax.numpy.float32) is params
    dtypes = {jax.tree_util.keystr(k): v.dtype for k, v in jax.tree_util.tree_leaves_with_path(pc)}
    assert dtypes["['params']['layer_0']['fc1']['kernel']"] == bf
    assert dtypes["['params']['layer_0']['attention']['query']['bias']"] == bf
    assert dtypes["['params']['layer_1']['layer_scale2']"] == bf
    assert dtypes["['params']['layer_0']['norm1']['bias']"] == np.float32  # LayerNorm stays float32
    assert dtypes["['params']['position_embeddings']"] == np.float32
    x = np.random.RandomState(0).uniform(-1, 1, (2, 42, 84, 3)).astype(bf)
    for kw in ({}, {"fuse_qkv": True}, {"pooling": "patch_mean"}):
        f = jax.jit(Dinov2(cfg, dtype=bf, **kw).apply)
        np.testing.assert_array_equal(np.asarray(f(pc, x)), np.asarray(f(params, x)))


def test_attention_choice():
    from rewind_jax.encoders.dinov2 import resolve_attention
    assert resolve_attention("xla", jax.numpy.bfloat16) == "xla"
    assert resolve_attention("cudnn", jax.numpy.float32) == "cudnn"
    assert resolve_attention("flash", jax.numpy.float32) == "flash"
    assert resolve_attention("auto", jax.numpy.float32) == "xla"  # on a CPU
    assert resolve_attention("auto", jax.numpy.bfloat16) == "xla"
    with pytest.raises(ValueError, match="attention is 'pallas', expected one of 'auto', 'xla', 'xla_tf32x3', "
                                         "'cudnn', 'flash'"):
        resolve_attention("pallas", jax.numpy.float32)


def test_flash_attention_matches_transformers(tmp_path):
    """attention='flash' (the Pallas kernel, interpreted on the CPU) on a model with 16-wide heads and a
    26-token sequence (not a multiple of the kernel's blocks) matches PyTorch like the einsums do."""
    torch.manual_seed(5)
    m = Dinov2Model(HFDinov2Config(**{**TINY, "hidden_size": 64}))
    _randomise(m, 5)
    m.eval().save_pretrained(tmp_path)
    cfg, params, _ = load_dinov2(str(tmp_path))
    x = np.random.RandomState(1).randn(2, 70, 70, 3).astype(np.float32)
    with torch.no_grad():
        ref = m(torch.from_numpy(x).permute(0, 3, 1, 2)).last_hidden_state.numpy()
    out = np.asarray(jax.jit(lambda p, x: Dinov2(cfg, attention="flash").apply(p, x, tokens=True))(params, x))
    assert out.shape == ref.shape == (2, 26, 64)
    np.testing.assert_allclose(out, ref, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="head dim 8, expected a power of 2 >= 16"):  # TINY: 32 / 4 heads
        tcfg, tparams, _ = load_dinov2(str(_tiny_dir(tmp_path / "t8")))
        Dinov2(tcfg, attention="flash").apply(tparams, x)


def _tiny_dir(d):
    torch.manual_seed(0)
    Dinov2Model(HFDinov2Config(**TINY)).save_pretrained(d)
    return d


def test_preprocess():
    f = np.arange(2 * 480 * 640 * 3, dtype=np.int64).reshape(2, 480, 640, 3) % 256
    f = f.astype(np.uint8)
    assert crop_offsets(480, 640, 224) == (128, 208)
    c = center_crop(f, 224)
    np.testing.assert_array_equal(c, f[:, 128:352, 208:432])
    x = np.asarray(preprocess_frames(f, 224, "release"))
    np.testing.assert_allclose(x, c / 127.5 - 1.0, atol=1e-6)
    assert x.min() >= -1 and x.max() <= 1
    y = np.asarray(preprocess_frames(f, 224, "imagenet"))
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    np.testing.assert_allclose(y, (c / 255.0 - mean) / std, atol=1e-5)
    with pytest.raises(ValueError, match="smaller than the 224x224"):
        preprocess_frames(f[:, :100], 224)
    with pytest.raises(ValueError, match="uint8"):
        preprocess_frames(f.astype(np.float32), 224)


@pytest.mark.parametrize("sizes", [(37, 16), (5, 3), (5, 8), (5, 7)])
def test_bicubic_matrix_with_the_hub_offset_matches_torch_scale_factor(sizes):
    """offset 0.1 == torch bicubic by scale_factor (out + 0.1) / in, as torch.hub DINOv2 resamples."""
    i, o = sizes
    x = torch.randn(1, 2, i, i, dtype=torch.float64)
    sf = (o + 0.1) / i
    y = torch.nn.functional.interpolate(x, scale_factor=(sf, sf), mode="bicubic", align_corners=False).numpy()
    m = bicubic_matrix(i, o, offset=0.1)
    np.testing.assert_allclose(np.einsum("hi,wj,cij->chw", m, m, x[0].numpy()), y[0], atol=1e-10)
    assert np.abs(m - bicubic_matrix(i, o)).max() > 1e-3  # not the by-size matrix
    with pytest.raises(ValueError, match="antialias"):
        bicubic_matrix(i, o, antialias=True, offset=0.1)


def _hub_interpolate_pos_encoding(self, embeddings, height, width):
    """facebookresearch/dinov2 DinoVisionTransformer.interpolate_pos_encoding (interpolate_offset=0.1,
    interpolate_antialias=False: its dinov2_vit*14 hub models, which the ReWiND release ran), on
    transformers' Dinov2Embeddings: the patch grid resampled with scale_factor (grid' + 0.1) / M."""
    npatch, n = embeddings.shape[1] - 1, self.position_embeddings.shape[1] - 1
    if npatch == n and height == width:
        return self.position_embeddings
    pos = self.position_embeddings.float()
    dim, p = embeddings.shape[-1], self.patch_embeddings.patch_size[0]
    h0, w0, M = height // p, width // p, int(n ** 0.5)
    patch = torch.nn.functional.interpolate(pos[:, 1:].reshape(1, M, M, dim).permute(0, 3, 1, 2),
                                            scale_factor=((h0 + 0.1) / M, (w0 + 0.1) / M), mode="bicubic",
                                            antialias=False)
    assert patch.shape[-2:] == (h0, w0)
    return torch.cat((pos[:, :1], patch.permute(0, 2, 3, 1).reshape(1, -1, dim)), dim=1)


def test_release_pos_interpolation_matches_the_torch_hub_models(checkpoint, monkeypatch):
    """pos_interpolation='release' gives the torch.hub model's embeddings (a transformers model with the hub's
    position resampling); plain models get the '-hubpos' name, register models are unchanged (the hub's
    register models use no offset); the online phase rebuilds the variant its embeddings were made with."""
    from transformers.models.dinov2 import modeling_dinov2

    from rewind_jax.encoders.resolve import frame_encoder_for

    m, d, reg, *_ = checkpoint
    frames = np.random.RandomState(1).randint(0, 256, (3, 60, 80, 3)).astype(np.uint8)
    hf = load_frame_encoder("dinov2", str(d), crop=56)
    hub = load_frame_encoder("dinov2", str(d), crop=56, pos_interpolation="release")
    top, left = crop_offsets(60, 80, 56)
    x = torch.from_numpy(frames[:, top:top + 56, left:left + 56].astype(np.float32) / 127.5 - 1.0).permute(0, 3, 1, 2)
    if reg:
        assert hub.name == hf.name and "hubpos" not in hub.name
        np.testing.assert_array_equal(np.asarray(hub(frames)), np.asarray(hf(frames)))
        return
    assert hub.name == hf.name + "-hubpos" and hub.metadata["pos_interpolation"] == "release"
    assert hf.metadata["pos_interpolation"] == "transformers"
    monkeypatch.setattr(modeling_dinov2.Dinov2Embeddings, "interpolate_pos_encoding", _hub_interpolate_pos_encoding)
    with torch.no_grad():
        ref = m(x).pooler_output.numpy()
    np.testing.assert_allclose(np.asarray(hub(frames)), ref, atol=1e-5, rtol=0)
    assert np.abs(np.asarray(hf(frames)) - ref).max() > 1e-3  # the transformers resampling is not the hub's
    with pytest.raises(ValueError, match="pos_interpolation.*'transformers', 'release'"):
        load_frame_encoder("dinov2", str(d), pos_interpolation="hub")
    # a store of '-hubpos' embeddings: the online phase builds that variant (crop 224 here: the default name)
    want = load_frame_encoder("dinov2", str(d), pos_interpolation="release").name
    assert frame_encoder_for("dinov2", want, 32, path=str(d)).name == want
    assert frame_encoder_for("dinov2", want[:-len("-hubpos")], 32, path=str(d)).metadata["pos_interpolation"] \
        == "transformers"
    # a reward model trained on '-hubpos' embeddings rebuilds that encoder from its recorded description
    from rewind_jax.reward.handle import RewardModel
    from rewind_jax.reward.model import RewardModelConfig, init_params

    rcfg = RewardModelConfig(frame_dim=32, text_dim=4, d_model=16, num_heads=2, num_layers=1, ff_dim=32, head_dim=8)
    rm = RewardModel.from_params(init_params(jax.random.PRNGKey(0), rcfg), rcfg, frame_encoder=hub.metadata)
    rebuilt = rm.build_frame_encoder()
    assert rebuilt.name == hub.name
    np.testing.assert_array_equal(np.asarray(rebuilt(frames)), np.asarray(hub(frames)))
