"""DINOv2 ViT in Flax linen, loadable from transformers' Dinov2 / Dinov2WithRegisters checkpoints.

Architecture (as transformers' ``Dinov2Model``): non-overlapping patch embedding (patch 14), CLS token,
learned position embeddings resampled bicubically from the checkpoint grid (37x37 for the released
518-px models) to the input grid, optional register tokens inserted after CLS (no position embedding),
pre-LN blocks with LayerScale, final LayerNorm. Output: the final-norm CLS token (the ReWiND release's
choice) or the mean of the final-norm patch tokens.

Position resampling matches ``torch.nn.functional.interpolate(mode="bicubic", align_corners=False)``
exactly: plain Keys cubic (a=-0.75, edge-clamped) for ``Dinov2Model``, and the antialiased variant
(a=-0.5, support scaled by the downsampling factor, truncated and renormalised at the borders) for
``Dinov2WithRegistersModel``, which passes ``antialias=True``. Both are separable, so the resampling is
two small fixed matrices computed once on the host. transformers resamples by output size; the original
torch.hub ``dinov2_vitb14`` that the ReWiND release embedded its frames with resamples by the scale
factor (out + 0.1) / grid (``interpolate_offset=0.1``): ``Dinov2Config.pos_offset``, set by
``load_frame_encoder(..., pos_interpolation="release")``. Its register models use no offset.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn
import numpy as np

from rewind_jax.encoders import weights as W
from rewind_jax.encoders.attention import einsum_attention, flash_attention

SIZE_NAMES = {384: "s", 768: "b", 1024: "l", 1536: "g"}


@dataclasses.dataclass(frozen=True)
class Dinov2Config:
    """Hyper-parameters read from a checkpoint's ``config.json`` (defaults: ViT-B/14, facebook/dinov2-base)."""

    hidden_size: int = 768
    num_layers: int = 12
    num_heads: int = 12
    mlp_ratio: float = 4.0
    patch_size: int = 14
    image_size: int = 518  # the grid of the checkpoint's position embeddings is image_size // patch_size
    num_channels: int = 3
    num_register_tokens: int = 0
    layer_norm_eps: float = 1e-6
    qkv_bias: bool = True
    antialias: bool = False  # Dinov2WithRegistersModel interpolates positions with antialias=True
    pos_offset: float = 0.0
    """0: positions resampled to the input grid by size, as transformers does. 0.1: as the original
    torch.hub models (facebookresearch/dinov2 ``interpolate_offset``, which the ReWiND release ran),
    which pass ``scale_factor=(out + 0.1) / grid`` and so sample the checkpoint grid at slightly other
    points (12% relative change of the resampled embeddings from 37x37 to 16x16)."""

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def mlp_dim(self) -> int:
        return int(self.hidden_size * self.mlp_ratio)

    @property
    def arch_name(self) -> str:
        """e.g. "dinov2-vitb14", "dinov2-vitb14-reg4"; non-standard widths read "dinov2-vit-d32p14"."""
        size = SIZE_NAMES.get(self.hidden_size)
        base = f"dinov2-vit{size}{self.patch_size}" if size else f"dinov2-vit-d{self.hidden_size}p{self.patch_size}"
        return base + (f"-reg{self.num_register_tokens}" if self.num_register_tokens else "")

    @classmethod
    def from_hf(cls, cfg: dict[str, Any], where: str = "config.json") -> "Dinov2Config":
        """From a transformers Dinov2Config / Dinov2WithRegistersConfig dict; refuses unsupported variants."""
        mt = cfg.get("model_type", "dinov2")
        if mt not in ("dinov2", "dinov2_with_registers"):
            raise W.WeightsError(f"{where}: model_type is {mt!r}, expected 'dinov2' or 'dinov2_with_registers'")
        if cfg.get("use_swiglu_ffn", False):
            raise W.WeightsError(f"{where}: use_swiglu_ffn=true (ViT-g) is not supported; use the S/B/L checkpoints")
        if cfg.get("hidden_act", "gelu") != "gelu":
            raise W.WeightsError(f"{where}: hidden_act is {cfg.get('hidden_act')!r}, expected 'gelu'")
        ps, im = cfg.get("patch_size", 14), cfg.get("image_size", 518)
        if isinstance(ps, (list, tuple)) or isinstance(im, (list, tuple)):
            if len(set(ps if isinstance(ps, (list, tuple)) else [ps])) != 1 or \
               len(set(im if isinstance(im, (list, tuple)) else [im])) != 1:
                raise W.WeightsError(f"{where}: non-square patch_size {ps} / image_size {im} are not supported")
            ps = ps[0] if isinstance(ps, (list, tuple)) else ps
            im = im[0] if isinstance(im, (list, tuple)) else im
        return cls(
            hidden_size=int(cfg.get("hidden_size", 768)),
            num_layers=int(cfg.get("num_hidden_layers", 12)),
            num_heads=int(cfg.get("num_attention_heads", 12)),
            mlp_ratio=float(cfg.get("mlp_ratio", 4)),
            patch_size=int(ps),
            image_size=int(im),
            num_channels=int(cfg.get("num_channels", 3)),
            num_register_tokens=int(cfg.get("num_register_tokens", 0)) if mt == "dinov2_with_registers" else 0,
            layer_norm_eps=float(cfg.get("layer_norm_eps", 1e-6)),
            qkv_bias=bool(cfg.get("qkv_bias", True)),
            antialias=(mt == "dinov2_with_registers"),
        )


# -- bicubic resampling of the position grid ------------------------------------------------------
def _cubic(x: np.ndarray, a: float) -> np.ndarray:
    x = np.abs(x)
    near = ((a + 2) * x - (a + 3)) * x * x + 1
    far = ((a * x - 5 * a) * x + 8 * a) * x - 4 * a
    return np.where(x < 1, near, np.where(x < 2, far, 0.0))


def bicubic_matrix(in_size: int, out_size: int, antialias: bool = False, offset: float = 0.0) -> np.ndarray:
    """(out_size, in_size) float64 matrix M with ``M @ v`` == torch bicubic resize of v (align_corners=False):
    by size, or with ``offset`` > 0 by ``scale_factor=(out_size + offset) / in_size`` (torch then maps output
    pixel i to source (i + 0.5) / scale_factor - 0.5, not the size ratio)."""
    m = np.zeros((out_size, in_size), np.float64)
    if offset and antialias:
        raise ValueError("bicubic_matrix: an offset scale factor with antialias is not a torch.hub DINOv2 setting")
    scale = in_size / (out_size + offset) if offset else in_size / out_size
    if not antialias:
        for i in range(out_size):
            src = scale * (i + 0.5) - 0.5
            x0 = math.floor(src)
            t = src - x0
            w = _cubic(np.array([t + 1, t, 1 - t, 2 - t]), -0.75)
            for k, wk in zip(range(x0 - 1, x0 + 3), w):
                m[i, min(max(k, 0), in_size - 1)] += wk
        return m
    # torch's separable antialiased kernel (the PIL algorithm): widened support when downsampling
    support = 2.0 * scale if scale >= 1.0 else 2.0
    inv = 1.0 / scale if scale >= 1.0 else 1.0
    for i in range(out_size):
        center = scale * (i + 0.5)
        xmin = max(int(center - support + 0.5), 0)
        xmax = min(int(center + support + 0.5), in_size)
        j = np.arange(xmin, xmax)
        w = _cubic((j - center + 0.5) * inv, -0.5)
        if w.sum() != 0:
            w = w / w.sum()
        m[i, xmin:xmax] = w
    return m


def resample_position_grid(pos: jnp.ndarray, grid: int, out_h: int, out_w: int, antialias: bool,
                           offset: float = 0.0) -> jnp.ndarray:
    """(grid*grid, D) patch position embeddings -> (out_h*out_w, D), in float32 (``offset``: Dinov2Config.pos_offset)."""
    if (out_h, out_w) == (grid, grid):
        return pos.astype(jnp.float32)
    mh = jnp.asarray(bicubic_matrix(grid, out_h, antialias, offset), jnp.float32)
    mw = jnp.asarray(bicubic_matrix(grid, out_w, antialias, offset), jnp.float32)
    g = pos.astype(jnp.float32).reshape(grid, grid, -1)
    out = jnp.einsum("hi,wj,ijd->hwd", mh, mw, g, precision=jax.lax.Precision.HIGHEST)
    return out.reshape(out_h * out_w, -1)


# -- the network ----------------------------------------------------------------------------------
ATTENTIONS = ("auto", "xla", "xla_tf32x3", "cudnn", "flash")
AUTO_FLOAT32_GPU = "xla"
"""What attention='auto' picks for float32 on a GPU (bench/encoders.py measures the choices)."""


def resolve_attention(attention: str, dtype) -> str:
    """'auto' -> 'cudnn' (fused flash attention) for 16-bit compute on a GPU, AUTO_FLOAT32_GPU for float32
    on a GPU, else 'xla' (plain einsums)."""
    if attention not in ATTENTIONS:
        raise ValueError(f"attention is {attention!r}, expected one of {', '.join(map(repr, ATTENTIONS))}")
    if attention == "auto":
        if jax.default_backend() != "gpu":
            return "xla"
        return "cudnn" if _is_half(dtype) else AUTO_FLOAT32_GPU
    return attention


def _is_half(dtype) -> bool:
    return jnp.dtype(dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))


class _DenseParams(nn.Module):
    """The kernel (and bias) of an ``nn.Dense(features)`` under the same names, returned unapplied."""

    features: int
    use_bias: bool = True

    @nn.compact
    def __call__(self, in_features: int):
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (in_features, self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32) if self.use_bias else None
        return kernel, bias


class _Attention(nn.Module):
    cfg: Dinov2Config
    dtype: Any
    attention: str = "xla"
    fuse_qkv: bool = False
    flash_blocks: tuple[int, int] = (64, 64)

    @nn.compact
    def __call__(self, x):
        c = self.cfg
        b, n, d = x.shape
        hd = d // c.num_heads
        dense = lambda name, bias=True: nn.Dense(d, use_bias=bias, dtype=self.dtype, name=name)
        if self.fuse_qkv:  # one (d, 3d) matmul over the same three parameter sets
            ps = [_DenseParams(d, c.qkv_bias, name=a)(d) for a in ("query", "key", "value")]
            y = x @ jnp.concatenate([k for k, _ in ps], axis=1).astype(self.dtype)
            if c.qkv_bias:
                y = y + jnp.concatenate([bb for _, bb in ps]).astype(self.dtype)
            q, k, v = (t.reshape(b, n, c.num_heads, hd) for t in jnp.split(y, 3, axis=-1))
        else:
            q = dense("query", c.qkv_bias)(x).reshape(b, n, c.num_heads, hd)
            k = dense("key", c.qkv_bias)(x).reshape(b, n, c.num_heads, hd)
            v = dense("value", c.qkv_bias)(x).reshape(b, n, c.num_heads, hd)
        return dense("out")(self._attend(q, k, v, hd ** -0.5).reshape(b, n, d))

    def _attend(self, q, k, v, scale: float):
        """(B, N, H, hd) q, k, v -> softmax(q k^T * scale) v by the kernel ``self.attention`` names."""
        if self.attention == "cudnn":  # cuDNN's fused attention (16-bit inputs, NVIDIA GPUs)
            return jax.nn.dot_product_attention(q, k, v, scale=scale, implementation="cudnn")
        gpu = jax.default_backend() == "gpu"
        if self.attention == "flash":  # our Pallas kernel; float32 as 3xTF32 on a GPU, like PyTorch's SDPA
            return flash_attention(q, k, v, scale=scale, interpret=not gpu, block_q=self.flash_blocks[0],
                                   block_k=self.flash_blocks[1],
                                   precision="native" if _is_half(self.dtype) else ("tf32x3" if gpu else "ieee"))
        precision = None
        if self.attention == "xla_tf32x3":  # the einsums with 3xTF32 products (GPU only)
            if not gpu:
                raise ValueError("attention='xla_tf32x3' needs a GPU (XLA's CPU dots have no 3xTF32)")
            precision = jax.lax.DotAlgorithmPreset.TF32_TF32_F32_X3 if not _is_half(self.dtype) else None
        return einsum_attention(q, k, v, scale=scale, precision=precision)


class _Block(nn.Module):
    cfg: Dinov2Config
    dtype: Any
    attention: str = "xla"
    fuse_qkv: bool = False
    flash_blocks: tuple[int, int] = (64, 64)

    @nn.compact
    def __call__(self, x):
        c = self.cfg
        ln = lambda name: nn.LayerNorm(epsilon=c.layer_norm_eps, dtype=self.dtype, name=name)
        ls = lambda name: self.param(name, nn.initializers.ones, (c.hidden_size,), jnp.float32)
        h = _Attention(c, self.dtype, self.attention, self.fuse_qkv, self.flash_blocks, name="attention")(ln("norm1")(x))
        x = x + h * ls("layer_scale1").astype(self.dtype)
        h = nn.Dense(c.mlp_dim, dtype=self.dtype, name="fc1")(ln("norm2")(x))
        h = nn.Dense(c.hidden_size, dtype=self.dtype, name="fc2")(nn.gelu(h, approximate=False))
        return x + h * ls("layer_scale2").astype(self.dtype)


class Dinov2(nn.Module):
    """DINOv2 ViT. ``__call__(pixels)``: (B, H, W, C) normalised float images -> (B, hidden) float32.

    H and W need not be multiples of the patch size (the remainder is dropped, as a stride-p conv does).
    pooling: "cls" (final-norm CLS token) or "patch_mean" (mean of final-norm patch tokens).
    ``tokens=True`` returns the whole final-norm sequence (B, 1 + registers + patches, hidden) instead.
    attention: "xla" (einsums, softmax in float32), "xla_tf32x3" (the same with 3xTF32 products, GPU only),
    "cudnn" (jax.nn.dot_product_attention's cuDNN kernel, 16-bit dtypes on NVIDIA GPUs only), "flash" (our
    Pallas kernel, encoders/attention.py: 3xTF32 products in float32 on a GPU; interpreted on a CPU, slowly),
    or "auto" (cudnn for bfloat16/float16 on a GPU, AUTO_FLOAT32_GPU for float32 on a GPU, else xla).
    """

    cfg: Dinov2Config = Dinov2Config()
    dtype: Any = jnp.float32
    pooling: str = "cls"
    attention: str = "auto"
    fuse_qkv: bool = False
    """One (hidden, 3 x hidden) matmul for query, key and value (same parameters, same tree)."""
    flash_blocks: tuple[int, int] = (64, 64)
    """(query, key) block sizes of attention='flash' (powers of 2 >= 16)."""

    @nn.compact
    def __call__(self, pixels: jnp.ndarray, tokens: bool = False) -> jnp.ndarray:
        c = self.cfg
        b, h, w, ch = pixels.shape
        p = c.patch_size
        gh, gw = h // p, w // p
        if gh == 0 or gw == 0 or ch != c.num_channels:
            raise ValueError(f"Dinov2: input (B, H, W, C)={pixels.shape} needs H, W >= {p} and C = {c.num_channels}")
        x = pixels[:, : gh * p, : gw * p].astype(self.dtype)
        x = x.reshape(b, gh, p, gw, p, ch).transpose(0, 1, 3, 2, 4, 5).reshape(b, gh * gw, p * p * ch)
        x = nn.Dense(c.hidden_size, dtype=self.dtype, name="patch_embed")(x)  # == conv, kernel (p*p*C, D)
        cls = self.param("cls_token", nn.initializers.normal(0.02), (1, 1, c.hidden_size), jnp.float32)
        pos = self.param("position_embeddings", nn.initializers.normal(0.02), (1, c.grid * c.grid + 1, c.hidden_size),
                         jnp.float32)
        patch_pos = resample_position_grid(pos[0, 1:], c.grid, gh, gw, c.antialias, c.pos_offset)
        x = x + patch_pos[None].astype(self.dtype)
        cls_tok = (cls + pos[:, :1]).astype(self.dtype)
        parts = [jnp.broadcast_to(cls_tok, (b, 1, c.hidden_size))]
        if c.num_register_tokens:
            reg = self.param("register_tokens", nn.initializers.zeros, (1, c.num_register_tokens, c.hidden_size),
                             jnp.float32)
            parts.append(jnp.broadcast_to(reg.astype(self.dtype), (b, c.num_register_tokens, c.hidden_size)))
        x = jnp.concatenate(parts + [x], axis=1)
        attention = resolve_attention(self.attention, self.dtype)
        for i in range(c.num_layers):
            x = _Block(c, self.dtype, attention, self.fuse_qkv, self.flash_blocks, name=f"layer_{i}")(x)
        x = nn.LayerNorm(epsilon=c.layer_norm_eps, dtype=self.dtype, name="layernorm")(x)
        if tokens:
            return x.astype(jnp.float32)
        if self.pooling == "cls":
            return x[:, 0].astype(jnp.float32)
        if self.pooling == "patch_mean":
            return x[:, 1 + c.num_register_tokens:].astype(jnp.float32).mean(axis=1)
        raise ValueError(f"Dinov2.pooling is {self.pooling!r}, expected 'cls' or 'patch_mean'")


_DENSE = ("patch_embed", "query", "key", "value", "out", "fc1", "fc2")


def compute_params(params: dict, dtype) -> dict:
    """``params`` with every matmul weight and bias (and the LayerScale vectors) cast to ``dtype`` once,
    for a frozen encoder: ``Dinov2(cfg, dtype)`` casts exactly these to ``dtype`` in every call otherwise
    (a pass over all ~86M ViT-B weights per batch), so the outputs are bit-identical. LayerNorm
    parameters, the CLS/register tokens and the position embeddings stay float32 (they enter the
    computation in float32). float32 returns ``params`` unchanged."""
    if jnp.dtype(dtype) == jnp.dtype(jnp.float32):
        return params

    def cast(path, x):
        names = [getattr(k, "key", None) for k in path]
        parent = names[-2] if len(names) > 1 else None
        hit = parent in _DENSE or (names[-1] or "").startswith("layer_scale")
        return x.astype(dtype) if hit else x

    return jax.tree_util.tree_map_with_path(cast, params)


# -- checkpoint names -> params -------------------------------------------------------------------
def _patch_kernel(w: np.ndarray) -> np.ndarray:
    # conv weight (D, C, p, p) -> Dense kernel over patches flattened as (p_row, p_col, C)
    d = w.shape[0]
    return np.ascontiguousarray(w.transpose(2, 3, 1, 0).reshape(-1, d))


def hf_mapping(cfg: Dinov2Config) -> W.Mapping_:
    """transformers Dinov2(WithRegisters)Model checkpoint names -> (param path, transform)."""
    I, T = W.identity, W.linear_t
    m: W.Mapping_ = {
        "embeddings.cls_token": (("cls_token",), I),
        "embeddings.position_embeddings": (("position_embeddings",), I),
        "embeddings.patch_embeddings.projection.weight": (("patch_embed", "kernel"), _patch_kernel),
        "embeddings.patch_embeddings.projection.bias": (("patch_embed", "bias"), I),
        "layernorm.weight": (("layernorm", "scale"), I),
        "layernorm.bias": (("layernorm", "bias"), I),
    }
    if cfg.num_register_tokens:
        m["embeddings.register_tokens"] = (("register_tokens",), I)
    for i in range(cfg.num_layers):
        src, dst = f"encoder.layer.{i}.", f"layer_{i}"
        for a in ("query", "key", "value"):
            m[src + f"attention.attention.{a}.weight"] = ((dst, "attention", a, "kernel"), T)
            if cfg.qkv_bias:
                m[src + f"attention.attention.{a}.bias"] = ((dst, "attention", a, "bias"), I)
        m[src + "attention.output.dense.weight"] = ((dst, "attention", "out", "kernel"), T)
        m[src + "attention.output.dense.bias"] = ((dst, "attention", "out", "bias"), I)
        for n in ("norm1", "norm2"):
            m[src + f"{n}.weight"] = ((dst, n, "scale"), I)
            m[src + f"{n}.bias"] = ((dst, n, "bias"), I)
        for f in ("fc1", "fc2"):
            m[src + f"mlp.{f}.weight"] = ((dst, f, "kernel"), T)
            m[src + f"mlp.{f}.bias"] = ((dst, f, "bias"), I)
        m[src + "layer_scale1.lambda1"] = ((dst, "layer_scale1"), I)
        m[src + "layer_scale2.lambda1"] = ((dst, "layer_scale2"), I)
    return m


_IGNORE = (r"embeddings\.mask_token", r"classifier\..*")


def load_dinov2(path_or_id: str, revision: str | None = None) -> tuple[Dinov2Config, dict, dict]:
    """(config, params, info) from a checkpoint directory or Hub id; info has source/revision/fingerprint."""
    d, rev = W.resolve_checkpoint(path_or_id, revision)
    cfg = Dinov2Config.from_hf(W.read_config(d), where=str(d / "config.json"))
    state = W.load_state_dict(d)
    mapping = hf_mapping(cfg)
    state = W.strip_prefix(state, mapping, ["dinov2.", "dinov2_with_registers.", "model."])
    model = Dinov2(cfg)
    dummy = jnp.zeros((1, cfg.patch_size, cfg.patch_size, cfg.num_channels), jnp.float32)
    template = jax.eval_shape(model.init, jax.random.key(0), dummy)["params"]
    params = W.assign_params(template, mapping, state, where=str(d), ignore=_IGNORE)
    info = {"source": str(path_or_id), "revision": rev if rev != "local" else "sha256:" + W.fingerprint(d)}
    return cfg, {"params": jax.tree_util.tree_map(jnp.asarray, params)}, info
