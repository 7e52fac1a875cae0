"""The HTTP side of the reward server: the ASGI app uvicorn runs (``RewardApp`` around a FastAPI app,
``create_app``) and the command ``python -m rewind_jax.serve`` (``main``)."""

import argparse
import asyncio
import contextlib
import json
import logging
import sys
import time
import urllib.parse

from rewind_jax.reward.handle import ModelFolderError, RewardModel
from rewind_jax.serve.config import ServeConfig
from rewind_jax.serve.service import RewardService, reward_response


class RewardApp:
    """The ASGI app uvicorn runs: POST /reward is answered here on plain ASGI (the per-request cost of
    FastAPI's middleware and routing is about that of the model call for a 16-frame clip), everything
    else (``/health``, ``/info``, the lifespan, 404s, 405s, docs) by the FastAPI app ``fastapi``."""

    def __init__(self, service: RewardService, fastapi_app):
        self.service, self.fastapi = service, fastapi_app
        self.limit = int(service.cfg.max_body_bytes)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] != "POST" or scope["path"] != "/reward":
            return await self.fastapi(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        try:
            status, media, payload = await self._respond(scope, receive, headers)
        except asyncio.CancelledError:  # a forced shutdown (a second Ctrl-C): tell the client, then stop
            with contextlib.suppress(Exception):
                await _send(send, 503, "application/json", json.dumps({"error": "the server is shutting down"}).encode())
            raise
        if status is None:
            return  # the client went away
        await _send(send, status, media, payload)

    async def _respond(self, scope, receive, headers):
        err = lambda status, msg: (status, "application/json", json.dumps({"error": msg}).encode())  # noqa: E731
        cl = headers.get("content-length")
        if cl is not None:
            if not cl.strip().isdigit():
                return err(400, f"Content-Length {cl!r} is not a number")
            if int(cl) > self.limit:
                return err(413, f"body of {int(cl)} bytes, the limit is {self.limit} (--max-body-mb)")
        chunks, size = [], 0
        while True:
            try:
                msg = await asyncio.wait_for(receive(), self.service.cfg.body_timeout_s)
            except asyncio.TimeoutError:
                return err(408, f"no part of the request body came for {self.service.cfg.body_timeout_s:g} s")
            if msg["type"] == "http.disconnect":
                return None, None, None
            chunk = msg.get("body", b"")
            size += len(chunk)
            if size > self.limit:
                return err(413, f"body over the limit of {self.limit} bytes (--max-body-mb)")
            chunks.append(chunk)
            if not msg.get("more_body", False):
                break
        body = chunks[0] if len(chunks) == 1 else b"".join(chunks)
        try:
            query = dict(urllib.parse.parse_qsl(scope.get("query_string", b"").decode("latin-1"), errors="strict"))
        except UnicodeDecodeError as e:
            return err(400, f"query string: not valid UTF-8 after percent-decoding ({e.reason})")
        return await reward_response(self.service, body, headers.get("content-type", ""), headers.get("accept", ""),
                                     query)


async def _send(send, status: int, media: str, payload: bytes) -> None:
    """One whole ASGI response."""
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", media.encode()), (b"content-length", str(len(payload)).encode())]})
    await send({"type": "http.response.body", "body": payload})


def create_app(service: RewardService) -> RewardApp:
    """The server's ASGI app for ``service``: a RewardApp around a FastAPI app (the batcher starts and
    stops with the FastAPI app's lifespan)."""
    from fastapi import FastAPI, Request
    from fastapi.responses import JSONResponse, Response

    @contextlib.asynccontextmanager
    async def lifespan(app):
        await service.batcher.start()
        try:
            yield
        finally:
            await service.batcher.stop()

    # no /docs or /openapi.json: POST /reward is answered outside FastAPI's routing, so they could not describe it
    app = FastAPI(title="rewind-jax reward server", lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url=None)

    @app.exception_handler(Exception)
    async def _internal(request, exc: Exception):  # a bug, not a bad request: say so, log it, do not crash
        logging.getLogger("uvicorn.error").exception(f"{request.method} {request.url.path}: internal error")
        return JSONResponse({"error": f"internal error: {type(exc).__name__}: {exc}"}, status_code=500)

    @app.get("/health")
    async def health():
        if service.batcher.closing:
            return JSONResponse({"status": "shutting down"}, status_code=503)
        return {"status": "ok", "frame_encoder": service.model.frame_encoder_name,
                "text_encoder": service.model.text_encoder_name}

    @app.get("/info")
    async def info():
        return service.info()

    async def reward(request: Request):  # the same endpoint for a FastAPI app served without RewardApp
        body = await request.body()
        if len(body) > service.cfg.max_body_bytes:
            return JSONResponse({"error": f"body over the limit of {service.cfg.max_body_bytes} bytes"}, 413)
        status, media, payload = await reward_response(service, body, request.headers.get("content-type", ""),
                                                       request.headers.get("accept", ""), dict(request.query_params))
        return Response(payload, status_code=status, media_type=media)

    app.add_route("/reward", reward, methods=["POST"])
    return RewardApp(service, app)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m rewind_jax.serve", description="Serve a ReWiND reward model over HTTP.")
    p.add_argument("--model", required=True, help="model folder (python -m rewind_jax.export) or Hub id")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--max-batch", type=int, default=ServeConfig.max_batch, help="model rows per device call")
    p.add_argument("--max-wait-ms", type=float, default=ServeConfig.max_wait_ms,
                   help="how long a call waits for more rows after the first")
    p.add_argument("--no-batching", action="store_true", help="one device call per request")
    p.add_argument("--max-body-mb", type=float, default=ServeConfig.max_body_bytes / (1 << 20))
    p.add_argument("--max-frames", type=int, default=ServeConfig.max_frames)
    p.add_argument("--body-timeout-s", type=float, default=ServeConfig.body_timeout_s,
                   help="408 for a request whose body stalls this long")
    p.add_argument("--text-encoder", default="auto", help="'auto' (the model's, if available here), 'none', or a "
                   "checkpoint folder / Hub id")
    p.add_argument("--frame-weights", default=None, help="DINOv2 weights for image inputs, if not where recorded")
    p.add_argument("--no-warmup", action="store_true", help="compile batch sizes on first use")
    p.add_argument("--log-level", default="info")
    a = p.parse_args(argv)
    cfg = ServeConfig(max_batch=a.max_batch, max_wait_ms=a.max_wait_ms, batching=not a.no_batching,
                      max_body_bytes=int(a.max_body_mb * (1 << 20)), max_frames=a.max_frames, body_timeout_s=a.body_timeout_s,
                      warmup=not a.no_warmup)
    try:
        model = RewardModel.from_pretrained(a.model)
        service = RewardService(model, cfg, text_encoder=a.text_encoder, frame_weights=a.frame_weights)
    except (ModelFolderError, ValueError, OSError) as e:
        print(f"serve: error: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    service.warmup()
    print(f"serve: {model} ready (batch sizes {service.batcher.buckets} compiled in {time.perf_counter() - t0:.1f}s; "
          f"batching {'on' if cfg.batching else 'off'}; text encoder "
          f"{'yes' if service.text_encoder else 'no: ' + str(service.text_encoder_error)}) on http://{a.host}:{a.port}",
          file=sys.stderr, flush=True)
    import signal

    import uvicorn

    config = uvicorn.Config(create_app(service), host=a.host, port=a.port, log_level=a.log_level, access_log=False,
                            timeout_graceful_shutdown=60, backlog=2048)

    def _stopped(sig, frame):  # uvicorn re-raises the signal it shut down on: end here, not by the signal
        raise _Stopped()

    signal.signal(signal.SIGTERM, _stopped)
    try:
        uvicorn.Server(config).run()
    except (KeyboardInterrupt, _Stopped):
        pass
    print(f"serve: stopped ({service.batcher.stats['requests']} requests in {service.batcher.stats['calls']} device "
          "calls)", file=sys.stderr, flush=True)
    return 0


class _Stopped(Exception):
    """SIGTERM after uvicorn's graceful shutdown."""
