"""The reward service: the model, its encoders and the batcher; one request's instruction and frames ->
its rewards (``RewardService.reward``), and one POST /reward body -> its HTTP answer (``reward_response``)."""

import asyncio
import collections
import dataclasses
import io
import json
import logging

import numpy as np

from rewind_jax.reward import handle as _handle
from rewind_jax.reward.handle import RewardModel
from rewind_jax.serve.batching import Batcher
from rewind_jax.serve.config import ApiError, ServeConfig
from rewind_jax.serve.parsing import parse_request, plan_rows


class RewardService:
    """The model, its encoders, and the batcher; the FastAPI app calls ``reward``."""

    def __init__(self, model: RewardModel, cfg: ServeConfig = ServeConfig(), *, text_encoder: str = "auto",
                 frame_weights: str | None = None, log=print):
        self.model, self.cfg, self.log = model, cfg, log
        self.batcher = Batcher(model.clip_outputs, model.num_frames, model.frame_dim, model.text_dim, cfg)
        self.text_encoder = None
        self.text_encoder_error = "disabled (--text-encoder none)"
        if text_encoder != "none":
            try:
                self.text_encoder = model.build_text_encoder(None if text_encoder == "auto" else text_encoder)
                self.text_encoder_error = None
            except Exception as e:  # noqa: BLE001 - the server still serves embeddings and known instructions
                self.text_encoder_error = f"{type(e).__name__}: {e}"
                if text_encoder != "auto":
                    raise
        self.frame_encoder = None
        self.frame_encoder_error = None
        kind = model.frame_encoder.get("kind")
        if kind in ("state", "dinov2"):
            try:
                self.frame_encoder = model.build_frame_encoder(frame_weights)
            except Exception as e:  # noqa: BLE001
                self.frame_encoder_error = f"{type(e).__name__}: {e}"
        else:
            self.frame_encoder_error = f"frame encoder kind {kind!r} cannot be rebuilt here"
        self._text_cache: collections.OrderedDict[str, np.ndarray] = collections.OrderedDict()

    def warmup(self) -> None:
        if self.cfg.warmup:
            self.batcher.warmup()

    def info(self) -> dict:
        m = self.model
        return {"format": "rewind-jax-reward-model", "format_version": m.info.get("format_version"),
                "model": dataclasses.asdict(m.config), "num_frames": m.num_frames,
                "frame_encoder": {"name": m.frame_encoder_name, "dim": m.frame_dim, "kind": m.frame_encoder.get("kind"),
                                  "available": self.frame_encoder is not None, "error": self.frame_encoder_error},
                "text_encoder": {"name": m.text_encoder_name, "dim": m.text_dim,
                                 "available": self.text_encoder is not None, "error": self.text_encoder_error},
                "instructions": m.instructions, "training": m.info.get("training"), "metrics": m.info.get("metrics"),
                "source": m.info.get("source"),
                "limits": {"max_body_bytes": self.cfg.max_body_bytes, "max_frames": self.cfg.max_frames,
                           "max_batch": self.cfg.max_batch, "max_wait_ms": self.cfg.max_wait_ms,
                           "batching": self.cfg.batching, "batch_sizes": self.batcher.buckets},
                "stats": {**self.batcher.stats, "compiled_batch_shapes": _compiled_shapes()}}

    async def _in_device_thread(self, fn, *args):
        return await asyncio.get_running_loop().run_in_executor(self.batcher.executor, fn, *args)

    async def instruction(self, req: dict) -> np.ndarray:
        e = self.model.text_dim
        if req["instruction_embedding"] is not None:
            v = req["instruction_embedding"]
            if v.shape != (e,):
                raise ApiError(422, f"instruction_embedding: expected {e} values, got {v.size}")
            return v
        text = req["instruction"]
        v = self.model.instruction_embedding(text)
        if v is not None:
            return v
        if text in self._text_cache:
            self._text_cache.move_to_end(text)
            return self._text_cache[text]
        if self.text_encoder is None:
            shown = repr(text) if len(text) <= 120 else repr(text[:120]) + f" (+{len(text) - 120} characters)"
            raise ApiError(422, f"instruction {shown} is not one of the model's training instructions and this server "
                                f"has no text encoder ({self.text_encoder_error}); send instruction_embedding "
                                f"({e} floats, {self.model.text_encoder_name})")
        v = np.asarray(await self._in_device_thread(lambda: np.asarray(self.text_encoder([text]))), np.float32)[0]
        self._text_cache[text] = v
        while len(self._text_cache) > 4096:
            self._text_cache.popitem(last=False)
        return v

    async def frames(self, req: dict) -> np.ndarray:
        kind, clip = req["clip_kind"], req["clip"]
        n = len(clip)
        if n < 1 or n > self.cfg.max_frames:
            raise ApiError(422 if n < 1 else 413, f"{kind}: {n} frames, expected 1..{self.cfg.max_frames}")
        if kind == "frame_embeddings":
            if clip.shape[1] != self.model.frame_dim:
                raise ApiError(422, f"frame_embeddings: width {clip.shape[1]}, expected {self.model.frame_dim} "
                                    f"({self.model.frame_encoder_name})")
            return clip
        fe = self.frame_encoder
        want = "frames" if kind == "images" else "state"
        if fe is None or fe.input_kind != want:
            why = self.frame_encoder_error or f"the model's frame encoder {self.model.frame_encoder_name!r} takes " \
                                              f"{fe.input_kind if fe else '?'} inputs"
            raise ApiError(422, f"{kind}: this server cannot encode them ({why}); send frame_embeddings "
                                f"({self.model.frame_dim}-D)")
        if kind == "states" and clip.shape[1:] != fe.input_shape:
            raise ApiError(422, f"states: width {clip.shape[1]}, expected {fe.input_shape[0]}")
        if kind == "images":
            crop = int((self.model.frame_encoder.get("preprocessing") or {}).get("crop", 0))
            if clip.shape[1] < crop or clip.shape[2] < crop:
                raise ApiError(422, f"images: {clip.shape[1]}x{clip.shape[2]} pixels, smaller than the encoder's "
                                    f"{crop}x{crop} centre crop")
        return np.asarray(await self._in_device_thread(lambda: np.asarray(fe(clip))), np.float32)

    async def reward(self, req: dict) -> dict:
        text = await self.instruction(req)
        frames = await self.frames(req)
        n = len(frames)
        idx, row_of, pos = plan_rows(n, self.model.num_frames, req["mode"])
        out = await self.batcher.submit(frames, text, idx)
        vals = out[row_of, pos].astype(np.float32)
        if not np.all(np.isfinite(vals)):  # finite inputs too large for float32 arithmetic (|x| ~ 1e20 and up)
            raise ApiError(422, f"{req['clip_kind']}: the model's output is not finite for these values (largest "
                                f"|value| {float(np.max(np.abs(req['clip']))):.3g}); send the encoder's embeddings")
        res = {"reward": float(vals[-1]), "num_frames": n, "mode": req["mode"]}
        if req["mode"] == "all":
            res["progress"] = vals
        return res


async def reward_response(service: RewardService, body: bytes, content_type: str, accept: str,
                          query: dict) -> tuple[int, str, bytes]:
    """(status, media type, body) of one POST /reward; every bad input becomes a 4xx with a message."""
    try:
        unpacked = 4 * service.cfg.max_body_bytes
        req = parse_request(body, content_type, query, unpacked) if len(body) < (1 << 16) else \
            await asyncio.to_thread(parse_request, body, content_type, query, unpacked)
        res = await service.reward(req)
        if "application/x-npy" in accept:
            buf = io.BytesIO()
            np.save(buf, np.asarray(res.get("progress", [res["reward"]]), np.float32))
            return 200, "application/x-npy", buf.getvalue()
        if "progress" in res:
            res["progress"] = res["progress"].tolist()
        return 200, "application/json", json.dumps(res, allow_nan=False).encode()
    except ApiError as e:
        return e.status, "application/json", json.dumps({"error": e.message}).encode()
    except Exception as e:  # noqa: BLE001 - a bug, not a bad request: say so, log it, do not crash
        logging.getLogger("uvicorn.error").exception("POST /reward: internal error")
        return 500, "application/json", json.dumps({"error": f"internal error: {type(e).__name__}: {e}"}).encode()


def _compiled_shapes() -> int | None:
    """How many shapes the model call has compiled in this process (fixed buckets: at most their number)."""
    size = getattr(_handle._clip_outputs, "_cache_size", None)
    return int(size()) if callable(size) else None
