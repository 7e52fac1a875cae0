"""BERT encoder in Flax linen for sentence-transformers' all-MiniLM-L6/L12-v2, plus its tokenizer.

The sentence embedding is the attention-masked mean of the last hidden states (sentence-transformers'
``Pooling(mean)``), with **no** L2 normalisation by default (ReWiND's release uses the raw mean).
Tokenisation uses the checkpoint's own ``tokenizer.json`` through the ``tokenizers`` library (no torch),
truncated to ``max_seq_length`` from ``sentence_bert_config.json`` (256 for all-MiniLM-L6-v2).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import flax.linen as nn
import numpy as np

from rewind_jax.encoders import weights as W


@dataclasses.dataclass(frozen=True)
class BertConfig:
    """Hyper-parameters read from a BERT checkpoint's ``config.json`` (defaults: all-MiniLM-L6-v2)."""

    vocab_size: int = 30522
    hidden_size: int = 384
    num_layers: int = 6
    num_heads: int = 12
    intermediate_size: int = 1536
    max_position_embeddings: int = 512
    type_vocab_size: int = 2
    layer_norm_eps: float = 1e-12

    @classmethod
    def from_hf(cls, cfg: dict[str, Any], where: str = "config.json") -> "BertConfig":
        if cfg.get("model_type", "bert") != "bert":
            raise W.WeightsError(f"{where}: model_type is {cfg.get('model_type')!r}, expected 'bert'")
        if cfg.get("hidden_act", "gelu") != "gelu":
            raise W.WeightsError(f"{where}: hidden_act is {cfg.get('hidden_act')!r}, expected 'gelu'")
        if cfg.get("position_embedding_type", "absolute") != "absolute":
            raise W.WeightsError(f"{where}: position_embedding_type is {cfg.get('position_embedding_type')!r}, "
                                 "expected 'absolute'")
        return cls(
            vocab_size=int(cfg["vocab_size"]),
            hidden_size=int(cfg["hidden_size"]),
            num_layers=int(cfg["num_hidden_layers"]),
            num_heads=int(cfg["num_attention_heads"]),
            intermediate_size=int(cfg["intermediate_size"]),
            max_position_embeddings=int(cfg.get("max_position_embeddings", 512)),
            type_vocab_size=int(cfg.get("type_vocab_size", 2)),
            layer_norm_eps=float(cfg.get("layer_norm_eps", 1e-12)),
        )


class _Layer(nn.Module):
    cfg: BertConfig
    dtype: Any

    @nn.compact
    def __call__(self, x, bias):
        c = self.cfg
        b, n, d = x.shape
        hd = d // c.num_heads
        dense = lambda size, name: nn.Dense(size, dtype=self.dtype, name=name)
        ln = lambda name: nn.LayerNorm(epsilon=c.layer_norm_eps, dtype=self.dtype, name=name)
        q = dense(d, "query")(x).reshape(b, n, c.num_heads, hd)
        k = dense(d, "key")(x).reshape(b, n, c.num_heads, hd)
        v = dense(d, "value")(x).reshape(b, n, c.num_heads, hd)
        s = jnp.einsum("bqhd,bkhd->bhqk", q, k).astype(jnp.float32) * (hd ** -0.5) + bias
        p = jax.nn.softmax(s, axis=-1).astype(self.dtype)
        o = jnp.einsum("bhqk,bkhd->bqhd", p, v).reshape(b, n, d)
        x = ln("attn_norm")(x + dense(d, "attn_out")(o))
        h = nn.gelu(dense(c.intermediate_size, "intermediate")(x), approximate=False)
        return ln("out_norm")(x + dense(d, "out")(h))


class BertEncoder(nn.Module):
    """``__call__(input_ids (B, L) int, attention_mask (B, L) 0/1) -> last hidden states (B, L, hidden)``."""

    cfg: BertConfig = BertConfig()
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, input_ids, attention_mask, token_type_ids=None):
        c = self.cfg
        b, n = input_ids.shape
        if token_type_ids is None:
            token_type_ids = jnp.zeros_like(input_ids)
        emb = lambda num, name: nn.Embed(num, c.hidden_size, dtype=self.dtype, name=name)
        x = (emb(c.vocab_size, "word_embeddings")(input_ids)
             + emb(c.max_position_embeddings, "position_embeddings")(jnp.arange(n)[None])
             + emb(c.type_vocab_size, "token_type_embeddings")(token_type_ids))
        x = nn.LayerNorm(epsilon=c.layer_norm_eps, dtype=self.dtype, name="embeddings_norm")(x)
        # additive mask: padded keys get the most negative float, as transformers does
        bias = jnp.where(attention_mask[:, None, None, :] > 0, 0.0, jnp.finfo(jnp.float32).min)
        for i in range(c.num_layers):
            x = _Layer(c, self.dtype, name=f"layer_{i}")(x, bias)
        return x.astype(jnp.float32)


def mean_pool(hidden: jnp.ndarray, attention_mask: jnp.ndarray) -> jnp.ndarray:
    """(B, L, D), (B, L) -> (B, D): mean over real tokens (sentence-transformers' clamp at 1e-9)."""
    m = attention_mask.astype(hidden.dtype)[..., None]
    return (hidden * m).sum(axis=1) / jnp.maximum(m.sum(axis=1), 1e-9)


def hf_mapping(cfg: BertConfig) -> W.Mapping_:
    """transformers BertModel checkpoint names -> (param path, transform)."""
    I, T = W.identity, W.linear_t
    m: W.Mapping_ = {
        "embeddings.word_embeddings.weight": (("word_embeddings", "embedding"), I),
        "embeddings.position_embeddings.weight": (("position_embeddings", "embedding"), I),
        "embeddings.token_type_embeddings.weight": (("token_type_embeddings", "embedding"), I),
        "embeddings.LayerNorm.weight": (("embeddings_norm", "scale"), I),
        "embeddings.LayerNorm.bias": (("embeddings_norm", "bias"), I),
    }
    for i in range(cfg.num_layers):
        src, dst = f"encoder.layer.{i}.", f"layer_{i}"
        pairs = [("attention.self.query", "query"), ("attention.self.key", "key"), ("attention.self.value", "value"),
                 ("attention.output.dense", "attn_out"), ("intermediate.dense", "intermediate"),
                 ("output.dense", "out")]
        for s, d in pairs:
            m[src + s + ".weight"] = ((dst, d, "kernel"), T)
            m[src + s + ".bias"] = ((dst, d, "bias"), I)
        for s, d in (("attention.output.LayerNorm", "attn_norm"), ("output.LayerNorm", "out_norm")):
            m[src + s + ".weight"] = ((dst, d, "scale"), I)
            m[src + s + ".bias"] = ((dst, d, "bias"), I)
    return m


_IGNORE = (r"embeddings\.position_ids", r"pooler\..*")


def load_bert(path_or_id: str, revision: str | None = None) -> tuple[BertConfig, dict, dict, Path]:
    """(config, params, info, checkpoint_dir) from a BERT checkpoint directory or Hub id."""
    d, rev = W.resolve_checkpoint(path_or_id, revision)
    cfg = BertConfig.from_hf(W.read_config(d), where=str(d / "config.json"))
    mapping = hf_mapping(cfg)
    state = W.strip_prefix(W.load_state_dict(d), mapping, ["bert.", "model.", "0.auto_model."])
    ids = jnp.zeros((1, 2), jnp.int32)
    template = jax.eval_shape(BertEncoder(cfg).init, jax.random.key(0), ids, ids)["params"]
    params = W.assign_params(template, mapping, state, where=str(d), ignore=_IGNORE)
    info = {"source": str(path_or_id), "revision": rev if rev != "local" else "sha256:" + W.fingerprint(d)}
    return cfg, {"params": jax.tree_util.tree_map(jnp.asarray, params)}, info, d


class Tokenizer:
    """The checkpoint's ``tokenizer.json`` (BERT WordPiece), returning fixed-bucket numpy batches.

    ``__call__(texts) -> (input_ids (B, L) int32, attention_mask (B, L) int32)`` where L is the longest
    text rounded up to a multiple of ``pad_multiple`` (bounds the number of compiled shapes), at most
    ``max_length``.
    """

    def __init__(self, checkpoint_dir: Path, max_length: int | None = None, pad_multiple: int = 16):
        from tokenizers import Tokenizer as HFTokenizer

        d = Path(checkpoint_dir)
        f = d / "tokenizer.json"
        if not f.exists():
            raise W.WeightsError(f"{d}: missing tokenizer.json (expected the model's fast tokenizer file)")
        if max_length is None:
            sb = d / "sentence_bert_config.json"
            max_length = int(json.loads(sb.read_text()).get("max_seq_length", 256)) if sb.exists() else 256
        self.max_length = int(max_length)
        self.pad_multiple = int(pad_multiple)
        self._tok = HFTokenizer.from_file(str(f))
        self._tok.no_padding()
        self._tok.enable_truncation(self.max_length)
        self.pad_id = int(self._tok.token_to_id("[PAD]") or 0)

    def __call__(self, texts: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        if isinstance(texts, str) or not all(isinstance(t, str) for t in texts):
            raise TypeError(f"Tokenizer expects a list of str, got {type(texts).__name__}")
        enc = self._tok.encode_batch(list(texts))
        longest = max((len(e.ids) for e in enc), default=1)
        n = min(-(-longest // self.pad_multiple) * self.pad_multiple, self.max_length)
        ids = np.full((len(enc), n), self.pad_id, np.int32)
        mask = np.zeros((len(enc), n), np.int32)
        for i, e in enumerate(enc):
            ids[i, : len(e.ids)] = e.ids
            mask[i, : len(e.ids)] = 1
        return ids, mask
