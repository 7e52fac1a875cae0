"""The reward server, run for real: a subprocess on 127.0.0.1 hit by httpx clients."""

import base64
import concurrent.futures
import io
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import httpx
import numpy as np
import pytest

from rewind_jax.encoders import load_frame_encoder, load_text_encoder
from rewind_jax.export import main as export_main
from rewind_jax.reward.handle import RewardModel
from rewind_jax.reward.model import RewardModelConfig
from tests.test_export import TASKS, TINY, make_run

CFG = RewardModelConfig(**{**TINY.__dict__, "text_dim": 384})  # MiniLM-wide text, 8 frames, 24-D state frames
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(folder, log_path, *args):
    port = free_port()
    log = open(log_path, "w")
    # the servers of this file share a compilation cache: the second one loads what the first compiled
    cache = {"JAX_COMPILATION_CACHE_DIR": os.path.join(os.path.dirname(str(log_path)), "jax_cache"),
             "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}
    proc = subprocess.Popen([sys.executable, "-m", "rewind_jax.serve", "--model", str(folder), "--port", str(port),
                             "--log-level", "warning", *args], stdout=log, stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONPATH": ROOT, **cache}, cwd=ROOT)
    url = f"http://127.0.0.1:{port}"
    deadline = time.time() + 180
    while time.time() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}: {open(log_path).read()[-3000:]}")
        try:
            if httpx.get(url + "/health", timeout=1.0).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError(f"server did not come up: {open(log_path).read()[-3000:]}")


def stop(proc):
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    root = tmp_path_factory.mktemp("serve")
    run, _ = make_run(root, CFG)
    folder = root / "model"
    assert export_main(["--ckpt", run, "--out", str(folder)]) == 0
    proc, url = start_server(folder, root / "server.log", "--max-batch", "8", "--max-wait-ms", "5",
                             "--max-body-mb", "1", "--max-frames", "64", "--body-timeout-s", "2")
    try:
        yield url, folder, RewardModel.from_pretrained(str(folder)), root
    finally:
        stop(proc)


def npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def bomb() -> bytes:
    """A small compressed .npz that unpacks to 8 MB."""
    buf = io.BytesIO()
    np.savez_compressed(buf, frame_embeddings=np.zeros((1000, 1000), np.float64))
    return buf.getvalue()


def lying_bomb(rows: int = 2000) -> bytes:
    """An .npz whose member inflates to rows x 1 kB but whose headers declare 1,000 bytes (a bomb that passes
    a check of the declared sizes)."""
    import struct

    buf = io.BytesIO()
    np.savez_compressed(buf, frame_embeddings=np.zeros((rows, 125), np.float64))
    b = bytearray(buf.getvalue())
    for sig, off in ((b"PK\x03\x04", 22), (b"PK\x01\x02", 24)):  # uncompressed size: local, central header
        i = b.find(sig)
        b[i + off:i + off + 4] = struct.pack("<I", 1000)
    return bytes(b)


def png_header(width: int, height: int) -> str:
    """A 33-byte PNG that claims width x height pixels (a decompression bomb's header), base64."""
    import struct
    import zlib

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return base64.b64encode(b"\x89PNG\r\n\x1a\n" + chunk).decode()


def npy(a) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def post(url, body, ctype, **kw):
    return httpx.post(url + "/reward", content=body, headers={"content-type": ctype, **kw.pop("headers", {})},
                      timeout=60, **kw)


def test_rewards_equal_the_library_call(served):
    url, folder, model, _ = served
    rng = np.random.default_rng(0)
    text = model.instruction_embedding(TASKS["open-drawer"][1])
    for n in (1, 5, 8, 20):  # shorter than, equal to and longer than the 8-frame clip
        frames = rng.normal(size=(n, CFG.frame_dim)).astype(np.float32)
        want = model.progress(frames, text)
        r = post(url, json.dumps({"instruction": TASKS["open-drawer"][1], "frame_embeddings": frames.tolist()}),
                 "application/json")
        assert r.status_code == 200, r.text
        got = r.json()
        assert got["num_frames"] == n and got["mode"] == "all"
        np.testing.assert_allclose(got["progress"], want, atol=1e-6, rtol=0)
        assert got["reward"] == pytest.approx(float(want[-1]), abs=1e-6)
        r = post(url, npz(frame_embeddings=frames, instruction_embedding=text, mode=np.array("last")),
                 "application/x-npz")
        assert r.status_code == 200, r.text
        assert "progress" not in r.json() and r.json()["reward"] == pytest.approx(float(want[-1]), abs=1e-6)
    # .npy body, instruction in the query (a task name means its canonical instruction), .npy answer
    frames = rng.normal(size=(13, CFG.frame_dim)).astype(np.float32)
    r = post(url, npy(frames.astype(np.float16)), "application/x-npy", params={"instruction": "push-cube"},
             headers={"accept": "application/x-npy"})
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-npy"
    want = model.progress(frames.astype(np.float16).astype(np.float32), model.instruction_embedding("push-cube"))
    np.testing.assert_allclose(np.load(io.BytesIO(r.content)), want, atol=1e-6, rtol=0)
    # raw states through the model's own state encoder
    states = rng.normal(size=(11, 6)).astype(np.float32)
    fe = load_frame_encoder("state", state_dim=6, width=CFG.frame_dim)
    r = post(url, json.dumps({"instruction": "open-drawer", "states": states.tolist()}), "application/json")
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(r.json()["progress"], model.progress(np.asarray(fe(states)),
                                                                    model.instruction_embedding("open-drawer")),
                               atol=1e-6, rtol=0)
    # a new instruction goes through the real all-MiniLM-L6-v2
    te = load_text_encoder()
    assert te.name == model.text_encoder_name
    frames = rng.normal(size=(6, CFG.frame_dim)).astype(np.float32)
    r = post(url, json.dumps({"instruction": "wipe the table", "frame_embeddings": frames.tolist()}), "application/json")
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(r.json()["progress"], model.progress(frames, np.asarray(te(["wipe the table"]))[0]),
                               atol=1e-5, rtol=0)
    info = httpx.get(url + "/info").json()
    assert info["num_frames"] == 8 and info["frame_encoder"]["name"] == "state-pad-24"
    assert info["text_encoder"] == {"name": "minilm-l6-meanpool", "dim": 384, "available": True, "error": None}
    assert info["instructions"] == TASKS and info["limits"]["batch_sizes"] == [1, 2, 4, 8]
    assert httpx.get(url + "/health").json()["status"] == "ok"


def test_32_concurrent_clients_each_get_their_own_answer(served):
    url, _, model, _ = served
    rng = np.random.default_rng(1)
    texts = [t for v in TASKS.values() for t in v]
    jobs = []
    for i in range(96):
        n = int(rng.integers(1, 30))
        jobs.append((rng.normal(size=(n, CFG.frame_dim)).astype(np.float32), texts[i % len(texts)]))
    want = [model.progress(f, model.instruction_embedding(t)) for f, t in jobs]
    calls0 = httpx.get(url + "/info").json()["stats"]
    barrier = threading.Barrier(32)

    def client(c):
        out = {}
        with httpx.Client(timeout=60) as cl:
            barrier.wait()
            for i in range(c, len(jobs), 32):
                f, t = jobs[i]
                r = cl.post(url + "/reward", content=npz(frame_embeddings=f, instruction=np.array(t)),
                            headers={"content-type": "application/x-npz"})
                out[i] = (r.status_code, r.json())
        return out

    with concurrent.futures.ThreadPoolExecutor(32) as ex:
        results = {}
        for part in ex.map(client, range(32)):
            results.update(part)
    assert sorted(results) == list(range(len(jobs)))
    for i, (status, body) in results.items():
        assert status == 200, body
        assert body["num_frames"] == len(jobs[i][0])
        np.testing.assert_allclose(body["progress"], want[i], atol=1e-6, rtol=0)
    stats = httpx.get(url + "/info").json()["stats"]
    reqs, calls = stats["requests"] - calls0["requests"], stats["calls"] - calls0["calls"]
    pieces = sum(-(-(1 if len(f) <= 8 else len(f) - 7) // 8) for f, _ in jobs)  # rows in pieces of <= 8
    assert reqs == len(jobs) and calls < pieces  # requests were gathered into shared device calls
    assert stats["compiled_batch_shapes"] == 4  # 1, 2, 4, 8 rows, compiled at start-up; nothing since


def test_bad_inputs_get_a_4xx_with_a_message(served):
    url, _, model, _ = served
    f = np.zeros((4, CFG.frame_dim), np.float32).tolist()
    j = lambda **kw: json.dumps(kw)  # noqa: E731
    png = base64.b64encode(b"\x89PNG not really").decode()
    cases = [
        (b"{not json", "application/json", 400, "not valid JSON"),
        (b"", "application/json", 400, "empty request body"),
        (j(), "application/json", 422, "expected exactly one of ['frame_embeddings', 'images', 'states'], got none"),
        ("[1, 2]", "application/json", 422, "expected a JSON object"),
        (j(instruction="x", frame_embeddings=f, states=f), "application/json", 422, "expected exactly one of"),
        (j(frame_embeddings=f), "application/json", 422, "expected exactly one of instruction / instruction_embedding"),
        (j(instruction="x", frame_embeddings=np.zeros((4, 23)).tolist()), "application/json", 422,
         "frame_embeddings: width 23, expected 24"),
        (j(instruction="x", frame_embeddings=[[0.0] * 24, [0.0] * 3]), "application/json", 422,
         "not a rectangular array"),
        (j(instruction="x", frame_embeddings=[["a"] * 24]), "application/json", 422, "expected numbers"),
        (j(instruction="x", frame_embeddings=[]), "application/json", 422, "expected a 2-D array"),
        ('{"instruction": "x", "frame_embeddings": [[NaN' + ", 0.0" * 23 + "]]}", "application/json", 422,
         "non-finite value"),
        (j(instruction="x", frame_embeddings=np.zeros((65, 24)).tolist()), "application/json", 413,
         "65 frames, expected 1..64"),
        (j(instruction_embedding=[0.0] * 10, frame_embeddings=f), "application/json", 422,
         "instruction_embedding: expected 384 values, got 10"),
        (j(instruction="x", frame_embeddings=f, mode="bogus"), "application/json", 422, "mode: expected 'all' or 'last'"),
        (j(instruction="x", frame_embeddings=f, colour="red"), "application/json", 422, "unknown field(s) ['colour']"),
        (j(instruction="x", images=[png]), "application/json", 400, "images[0]: not a PNG/JPEG image (15 bytes)"),
        (j(instruction="x", images=[png_header(8, 8)]), "application/json", 400, "images[0]: not a decodable PNG/JPEG"),
        (j(instruction="x", images=["%%%"]), "application/json", 400, "images[0]: not valid base64"),
        (npz(instruction=np.array("x"), images=np.zeros((2, 8, 8, 3), np.uint8)), "application/x-npz", 422,
         "images: this server cannot encode them"),
        (b"hello", "text/plain", 415, "expected application/json, application/x-npz or application/x-npy"),
        (b"PK\x03\x04 broken zip", "application/x-npz", 400, "not a readable .npz archive"),
        (npy(np.array([{"a": 1}], dtype=object)), "application/x-npy", 400, "not a readable .npy array"),
        (npz(instruction=np.array(3.0), frame_embeddings=np.zeros((2, 24), np.float32)), "application/x-npz", 422,
         "instruction: expected a 0-d string array"),
        (b"x" * (1 << 20 + 1), "application/json", 413, "the limit is 1048576"),
        (bomb(), "application/x-npz", 413, "the .npz unpacks to 8000128 bytes, the limit is 4194304"),
        (lying_bomb(), "application/x-npz", 400, "Bad CRC-32 for file 'frame_embeddings.npy'"),  # stops at 1,000
        # JSON the parser itself refuses: nesting, integers of over 4300 digits, lone surrogates
        ('{"instruction": "x", "frame_embeddings": ' + "[" * 5000 + "]" * 5000 + "}", "application/json", 400,
         "JSON nested too deeply"),
        ('{"instruction": "x", "frame_embeddings": [[' + "7" * 5000 + "]]}", "application/json", 400,
         "not valid JSON"),
        ('{"instruction": "\\ud800 open", "frame_embeddings": ' + json.dumps(f) + "}", "application/json", 422,
         "instruction: not valid Unicode"),
        (j(instruction="x" * 5000, frame_embeddings=f), "application/json", 413, "5000 characters, the limit is 4096"),
        (j(instruction_embedding=[[1.0, 2.0], [3.0]], frame_embeddings=f), "application/json", 422,
         "instruction_embedding: not a rectangular array"),
        (j(instruction_embedding=np.zeros((2, 192)).tolist(), frame_embeddings=f), "application/json", 422,
         "instruction_embedding: expected a 1-D array of numbers (or one row of them), got shape [2, 192]"),
        (j(instruction="x", frame_embeddings=np.full((3, 24), 1e30).tolist()), "application/json", 422,
         "the model's output is not finite for these values (largest |value| 1e+30)"),
        (npz(frame_embeddings=np.zeros((2, 24), np.float32)), "application/x-npy", 400,
         "this is a zip (.npz) archive, not an .npy array; send it as application/x-npz"),
        (j(instruction="x", images=[png_header(100000, 100000)]), "application/json", 413,
         "decode to more than 4194304 bytes"),
        (j(instruction="x", images=[base64.b64encode(b"BM" + bytes(60)).decode()]), "application/json", 400,
         "images[0]: not a PNG/JPEG image"),
    ]
    for body, ctype, status, needle in cases:
        r = post(url, body if isinstance(body, bytes) else body.encode(), ctype)
        assert r.status_code == status, (needle, r.status_code, r.text)
        assert needle in r.json()["error"], (needle, r.json())
    r = httpx.post(url + "/reward?instruction=%ff", content=npy(np.zeros((2, 24), np.float32)),
                   headers={"content-type": "application/x-npy"})
    assert r.status_code == 400 and "query string: not valid UTF-8" in r.json()["error"]
    # a client that stalls mid-body gets 408 after --body-timeout-s (2 s here), not a connection held forever
    with socket.create_connection(("127.0.0.1", int(url.rsplit(":", 1)[1])), timeout=30) as sock:
        sock.sendall(b"POST /reward HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
                     b"Content-Length: 100\r\n\r\n{\"instr")
        t0 = time.time()
        reply = b""
        while True:  # the headers, then as many body bytes as they announce (they may come in two segments)
            head, _, body = reply.partition(b"\r\n\r\n")
            n = [int(h.split(b":")[1]) for h in head.split(b"\r\n") if h.lower().startswith(b"content-length:")]
            if n and len(body) >= n[0]:
                break
            chunk = sock.recv(4096)
            if not chunk:
                break
            reply += chunk
        reply = reply.decode()
        assert reply.startswith("HTTP/1.1 408") and "no part of the request body came for 2 s" in reply, reply
        assert 1.5 < time.time() - t0 < 20
    assert httpx.get(url + "/reward").status_code == 405
    assert httpx.get(url + "/nothing").status_code == 404
    assert httpx.get(url + "/docs").status_code == 404  # no docs that could not describe /reward
    assert httpx.get(url + "/health").status_code == 200  # still serving
    assert "Traceback" not in open(served[3] / "server.log").read()  # no request above was a bug


def test_shutdown_finishes_requests_in_flight(served):
    _, folder, model, root = served
    proc, url = start_server(folder, root / "server2.log", "--text-encoder", "none", "--max-batch", "16",
                             "--max-wait-ms", "3000", "--no-warmup")
    rng = np.random.default_rng(2)
    text = model.instruction_embedding("open-drawer")
    # one model row each (at most 8 frames): 8 rows wait for the 16-row call's 1.5 s deadline
    jobs = [rng.normal(size=(int(rng.integers(2, 9)), CFG.frame_dim)).astype(np.float32) for _ in range(8)]

    def one(f):
        try:
            r = httpx.post(url + "/reward", content=npz(frame_embeddings=f, instruction_embedding=text),
                           headers={"content-type": "application/x-npz"}, timeout=60)
            return r.status_code, r.json()
        except httpx.HTTPError as e:
            return None, str(e)

    try:
        with concurrent.futures.ThreadPoolExecutor(8) as ex:
            futs = [ex.submit(one, f) for f in jobs]
            deadline = time.time() + 30
            while httpx.get(url + "/info").json()["stats"]["requests"] < 8 and time.time() < deadline:
                time.sleep(0.05)  # until all 8 wait in the batcher
            assert not any(f.done() for f in futs)
            proc.send_signal(signal.SIGTERM)
            results = [f.result() for f in futs]
        proc.wait(60)
    finally:
        stop(proc)  # never leave a server behind when an assertion fails
    assert proc.returncode == 0, open(root / "server2.log").read()[-2000:]
    for f, (status, body) in zip(jobs, results):
        assert status == 200, body
        np.testing.assert_allclose(body["progress"], model.progress(f, text), atol=1e-6, rtol=0)
    with pytest.raises(httpx.ConnectError):
        httpx.get(url + "/health", timeout=2)
    assert "serve: stopped" in open(root / "server2.log").read()


def test_images_through_the_models_dinov2_in_process(tmp_path):
    """Images (JSON base64 PNGs, .npz and .npy uint8 arrays) through the app in this process (no subprocess:
    the request path is the same RewardApp), against the library call on the same frames."""
    import asyncio

    import cv2

    from rewind_jax.serve import RewardService, ServeConfig, create_app
    from tests.encoders.test_encode_step import _tiny_dinov2

    ck = _tiny_dinov2(tmp_path / "dino")
    fe = load_frame_encoder("dinov2", str(ck), crop=28)
    cfg = RewardModelConfig(**{**CFG.__dict__, "frame_dim": fe.dim})
    run, _ = make_run(tmp_path / "r", cfg, frame_encoder=fe)
    folder = tmp_path / "m"
    assert export_main(["--ckpt", run, "--out", str(folder)]) == 0
    model = RewardModel.from_pretrained(str(folder))
    service = RewardService(model, ServeConfig(max_batch=4, warmup=False), text_encoder="none")
    app = create_app(service)
    rng = np.random.default_rng(4)
    images = (rng.random((10, 30, 36, 3)) * 255).astype(np.uint8)
    text = model.instruction_embedding("open-drawer")
    want = model.progress(np.asarray(fe(images)), text)
    pngs = [base64.b64encode(cv2.imencode(".png", cv2.cvtColor(im, cv2.COLOR_RGB2BGR))[1].tobytes()).decode()
            for im in images]

    async def go():
        await service.batcher.start()
        try:
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as c:
                out = [await c.post("/reward", content=json.dumps({"instruction": "open-drawer", "images": pngs}),
                                    headers={"content-type": "application/json"}),
                       await c.post("/reward", content=npz(images=images, instruction=np.array("open-drawer")),
                                    headers={"content-type": "application/x-npz"}),
                       await c.post("/reward", content=npy(images), params={"instruction": "open-drawer"},
                                    headers={"content-type": "application/x-npy"}),
                       await c.post("/reward", content=npz(images=images[:, :20], instruction=np.array("open-drawer")),
                                    headers={"content-type": "application/x-npz"}),
                       await c.get("/info")]
        finally:
            await service.batcher.stop()
        return out

    *answers, small, info = asyncio.run(go())
    for r in answers:
        assert r.status_code == 200, r.text
        np.testing.assert_allclose(r.json()["progress"], want, atol=1e-6, rtol=0)
    assert small.status_code == 422 and "20x36 pixels, smaller than the encoder's 28x28 centre crop" in small.json()["error"]
    assert info.json()["frame_encoder"]["available"] and info.json()["frame_encoder"]["name"] == "dinov2-vit-d8p14-crop28"


def test_internal_errors_are_logged_and_a_forced_stop_answers_503(served, caplog):
    """A bug in answering a request is a 500 with its message and a traceback in the server's log; a request
    cancelled by a forced shutdown gets 503, not a dropped connection."""
    import asyncio
    import logging

    from rewind_jax.serve import RewardService, ServeConfig, create_app
    from rewind_jax.serve.service import reward_response

    _, folder, model, _ = served
    service = RewardService(model, ServeConfig(warmup=False), text_encoder="none")

    async def broken(req):
        raise RuntimeError("a bug")

    service.reward = broken
    body = json.dumps({"instruction": "open-drawer", "frame_embeddings": [[0.0] * 24]}).encode()
    with caplog.at_level(logging.ERROR, logger="uvicorn.error"):
        status, _, payload = asyncio.run(reward_response(service, body, "application/json", "", {}))
    assert status == 500 and json.loads(payload) == {"error": "internal error: RuntimeError: a bug"}
    assert "POST /reward: internal error" in caplog.text and "RuntimeError: a bug" in caplog.text

    app = create_app(RewardService(model, ServeConfig(warmup=False), text_encoder="none"))
    sent = []

    async def go():
        async def receive():  # the body never comes
            await asyncio.sleep(3600)

        async def send(msg):
            sent.append(msg)

        scope = {"type": "http", "method": "POST", "path": "/reward", "headers": [], "query_string": b""}
        task = asyncio.ensure_future(app(scope, receive, send))
        await asyncio.sleep(0.05)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(go())
    assert sent[0]["status"] == 503 and json.loads(sent[1]["body"]) == {"error": "the server is shutting down"}


def test_an_npz_member_is_never_inflated_past_its_declared_size():
    """The declared sizes are checked against the limit; a member that lies about its size is read only to it."""
    import tracemalloc

    from rewind_jax.serve.config import ApiError
    from rewind_jax.serve.parsing import load_npz

    body = lying_bomb(rows=100_000)  # 100 MB of zeros in a ~100 kB body
    tracemalloc.start()
    try:
        with pytest.raises(Exception) as e:
            load_npz(body, max_unpacked=1 << 20)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert not isinstance(e.value, ApiError) or "declares" in e.value.message
    assert "CRC" in str(e.value) or "declares" in str(e.value)
    assert peak < 8 << 20, peak  # not the 100 MB it inflates to


def test_image_sizes_are_read_from_png_and_jpeg_headers():
    import cv2

    from rewind_jax.serve.parsing import image_size

    im = np.zeros((37, 53, 3), np.uint8)
    for ext, params in ((".png", []), (".jpg", []), (".jpg", [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])):
        assert image_size(cv2.imencode(ext, im, params)[1].tobytes()) == (53, 37), (ext, params)
    assert image_size(cv2.imencode(".bmp", im)[1].tobytes()) is None
    assert image_size(b"\xff\xd8\xff\xe0\x00") is None  # a JPEG cut inside its first segment
    assert image_size(base64.b64decode(png_header(100000, 7))) == (100000, 7)
