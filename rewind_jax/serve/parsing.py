"""A POST /reward body (JSON, .npz or .npy) -> the request's fields, every bad input an ApiError naming the
field; and a clip of n frames -> the model rows that answer it (``plan_rows``)."""

import base64
import binascii
import io
import json
import re
from typing import Any

import numpy as np

from rewind_jax.reward.handle import clip_index_table
from rewind_jax.serve.config import ApiError

_NPY_MAGIC, _NPZ_MAGIC = b"\x93NUMPY", b"PK\x03\x04"
CLIP_FIELDS = ("frame_embeddings", "images", "states")


MAX_INSTRUCTION_CHARS = 4096  # far past what the text encoder reads (MiniLM: 256 tokens)


def _float_array(value, field: str, *, ndim: int, shape_hint: str | None = None) -> np.ndarray:
    try:
        a = np.asarray(value)
    except (ValueError, TypeError) as e:
        raise ApiError(422, f"{field}: not a rectangular array of numbers ({e})") from e
    if a.dtype == object or a.dtype.kind not in "fiu" or a.dtype == np.bool_:
        raise ApiError(422, f"{field}: expected numbers, got dtype {a.dtype}")
    if a.ndim != ndim:
        raise ApiError(422, f"{field}: expected {shape_hint or f'a {ndim}-D array'}, got shape {list(a.shape)}")
    a = a.astype(np.float32)
    if not np.all(np.isfinite(a)):
        raise ApiError(422, f"{field}: non-finite value (NaN or inf)")
    return a


_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def image_size(raw: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR or a JPEG's frame header, read without decoding; None for anything
    else (or a header too short to say)."""
    if raw[:8] == b"\x89PNG\r\n\x1a\n" and len(raw) >= 24 and raw[12:16] == b"IHDR":
        return int.from_bytes(raw[16:20], "big"), int.from_bytes(raw[20:24], "big")
    if raw[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 4 <= len(raw):
        if raw[i] != 0xFF:
            return None
        marker = raw[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, 0xD0, 0xD1, 0xD2, 0xD3, 0xD4, 0xD5, 0xD6, 0xD7):  # no length field
            i += 2
            continue
        seg = int.from_bytes(raw[i + 2:i + 4], "big")
        if marker in _SOF:
            if i + 9 > len(raw):
                return None
            return int.from_bytes(raw[i + 7:i + 9], "big"), int.from_bytes(raw[i + 5:i + 7], "big")
        if marker == 0xDA or seg < 2:  # image data before any frame header, or a broken segment
            return None
        i += 2 + seg
    return None


def _decode_images(values, field: str = "images", max_pixel_bytes: int = 1 << 28) -> np.ndarray:
    """Base64 PNG/JPEG strings -> uint8 (n, H, W, 3). Their sizes are read from the headers first and the
    request refused (413) if the decoded pixels would pass ``max_pixel_bytes``, so a small body that claims a
    huge image is never decoded."""
    import cv2

    if not isinstance(values, list) or not values:
        raise ApiError(422, f"{field}: expected a non-empty list of base64 PNG/JPEG strings")
    raws, total = [], 0
    for i, v in enumerate(values):
        if not isinstance(v, str):
            raise ApiError(422, f"{field}[{i}]: expected a base64 string, got {type(v).__name__}")
        try:
            raw = base64.b64decode(v.split(",", 1)[-1] if v.startswith("data:") else v, validate=True)
        except (binascii.Error, ValueError) as e:
            raise ApiError(400, f"{field}[{i}]: not valid base64 ({e})") from e
        size = image_size(raw)
        if size is None:
            raise ApiError(400, f"{field}[{i}]: not a PNG/JPEG image ({len(raw)} bytes)")
        total += size[0] * size[1] * 3
        if total > max_pixel_bytes:
            raise ApiError(413, f"{field}: images 0..{i} decode to more than {max_pixel_bytes} bytes, the limit "
                                f"({field}[{i}] is {size[0]}x{size[1]} pixels)")
        raws.append(raw)
    out = []
    for i, raw in enumerate(raws):
        try:
            img = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR)
        except cv2.error as e:
            raise ApiError(400, f"{field}[{i}]: not a decodable PNG/JPEG image ({len(raw)} bytes: "
                                f"{str(e).strip()[-200:]})") from e
        if img is None:
            raise ApiError(400, f"{field}[{i}]: not a decodable PNG/JPEG image ({len(raw)} bytes)")
        out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    shapes = {im.shape for im in out}
    if len(shapes) != 1:
        raise ApiError(422, f"{field}: images of different sizes {sorted(shapes)[:3]}")
    return np.stack(out)


def _text_field(v, field: str) -> str:
    if isinstance(v, np.ndarray):
        if v.ndim != 0 or v.dtype.kind not in "US":
            raise ApiError(422, f"{field}: expected a 0-d string array, got dtype {v.dtype} shape {list(v.shape)}")
        v = v.item()
        v = v.decode("utf-8", "replace") if isinstance(v, bytes) else v
    if not isinstance(v, str) or not v.strip():
        raise ApiError(422, f"{field}: expected a non-empty string")
    if len(v) > MAX_INSTRUCTION_CHARS:
        raise ApiError(413, f"{field}: {len(v)} characters, the limit is {MAX_INSTRUCTION_CHARS}")
    try:
        v.encode("utf-8")
    except UnicodeEncodeError as e:
        raise ApiError(422, f"{field}: not valid Unicode ({e.reason} at character {e.start})") from e
    return v


_NPY_HEADER = re.compile(r"""^\{'descr': '([<>|=]?[a-zA-Z]\d*)', 'fortran_order': (True|False), 'shape': \(((?:\d+, )*\d+,?|)\), *\} *\n?$""")


def load_npy(buf: bytes) -> np.ndarray:
    """An .npy array without pickles; the common header is parsed directly (numpy's reader parses it with
    ast.literal_eval, which costs more than the model on small requests), anything else goes to np.load."""
    if buf[:4] == _NPZ_MAGIC:
        raise ApiError(400, "body: this is a zip (.npz) archive, not an .npy array; send it as application/x-npz")
    if buf[:6] == _NPY_MAGIC and len(buf) >= 10 and buf[6] in (1, 2, 3):
        hl, start = (int.from_bytes(buf[8:10], "little"), 10) if buf[6] == 1 else \
            (int.from_bytes(buf[8:12], "little"), 12)
        m = _NPY_HEADER.match(buf[start:start + hl].decode("latin-1"))
        if m is not None and m.group(2) == "False":
            dt = np.dtype(m.group(1))
            shape = tuple(int(x) for x in m.group(3).replace(" ", "").split(",") if x)
            n = int(np.prod(shape)) if shape else 1
            data = memoryview(buf)[start + hl:]
            if dt.kind not in "OV" and len(data) == n * dt.itemsize:
                return np.frombuffer(data, dt).reshape(shape)
    a = np.load(io.BytesIO(buf), allow_pickle=False)
    if not isinstance(a, np.ndarray):
        raise ApiError(400, f"body: not an .npy array ({type(a).__name__})")
    return a


def load_npz(buf: bytes, max_unpacked: int = 1 << 28) -> dict[str, np.ndarray]:
    """The arrays of an .npz archive (names without the .npy suffix), never unpickling; an archive that
    unpacks to more than ``max_unpacked`` bytes (a compressed bomb) is refused before it is unpacked."""
    import zipfile

    with zipfile.ZipFile(io.BytesIO(buf)) as z:
        members = z.infolist()
        size = sum(i.file_size for i in members)
        if size > max_unpacked:
            raise ApiError(413, f"body: the .npz unpacks to {size} bytes, the limit is {max_unpacked}")
        out = {}
        for info in members:
            with z.open(info) as f:  # inflated in steps: a member that lies about its size stops at size + 1
                data = f.read(info.file_size + 1)
            if len(data) != info.file_size:
                raise ApiError(400, f"body: .npz member {info.filename[:100]!r} unpacks to more than the "
                                    f"{info.file_size} bytes its archive declares")
            out[info.filename[:-4] if info.filename.endswith(".npy") else info.filename] = load_npy(data)
        return out


def parse_request(body: bytes, content_type: str, query: dict, max_unpacked: int = 1 << 28) -> dict:
    """-> {"clip_kind": 'frame_embeddings'|'images'|'states', "clip": array, "instruction": str|None,
    "instruction_embedding": array|None, "mode": str} (types checked; sizes are checked by the server)."""
    ct = (content_type or "").split(";")[0].strip().lower()
    if not body:
        raise ApiError(400, "empty request body")
    fields: dict[str, Any]
    if ct in ("application/json", "text/json") or (ct == "" and body[:1] in (b"{", b"[")):
        try:
            fields = json.loads(body)
        except RecursionError as e:
            raise ApiError(400, "body: JSON nested too deeply") from e
        except ValueError as e:  # JSONDecodeError, UnicodeDecodeError, an integer of over 4300 digits
            raise ApiError(400, f"body: not valid JSON ({str(e)[:200]})") from e
        if not isinstance(fields, dict):
            raise ApiError(422, f"body: expected a JSON object, got {type(fields).__name__}")
        if "images" in fields:
            fields["images"] = _decode_images(fields["images"], max_pixel_bytes=max_unpacked)
    elif ct in ("application/x-npz", "application/npz") or (ct == "application/octet-stream"
                                                           and body.startswith(_NPZ_MAGIC)):
        try:
            fields = load_npz(body, max_unpacked)
        except ApiError:
            raise
        except Exception as e:  # noqa: BLE001 - zipfile/numpy raise many kinds for a corrupt archive
            raise ApiError(400, f"body: not a readable .npz archive ({type(e).__name__}: {e})") from e
        fields.update({k: v for k, v in query.items() if k in ("instruction", "mode") and k not in fields})
    elif ct in ("application/x-npy", "application/npy") or (ct == "application/octet-stream"
                                                           and body.startswith(_NPY_MAGIC)):
        try:
            arr = load_npy(body)
        except ApiError:
            raise
        except Exception as e:  # noqa: BLE001
            raise ApiError(400, f"body: not a readable .npy array ({type(e).__name__}: {e})") from e
        kind = query.get("input") or ("images" if arr.dtype == np.uint8 and arr.ndim == 4 else "frame_embeddings")
        fields = {kind: arr, **{k: v for k, v in query.items() if k in ("instruction", "mode")}}
    else:
        raise ApiError(415, f"Content-Type {content_type!r}: expected application/json, application/x-npz or "
                            "application/x-npy")
    unknown = sorted(set(fields) - set(CLIP_FIELDS) - {"instruction", "instruction_embedding", "mode", "task"})
    if unknown:
        shown = unknown[:10] + ([f"... {len(unknown) - 10} more"] if len(unknown) > 10 else [])
        raise ApiError(422, f"unknown field(s) {[str(k)[:100] for k in shown]}; expected one of {list(CLIP_FIELDS)}, "
                            "and instruction (or its alias task) or instruction_embedding, and optionally mode")
    clips = [k for k in CLIP_FIELDS if k in fields]
    if len(clips) != 1:
        raise ApiError(422, f"expected exactly one of {list(CLIP_FIELDS)}, got {clips or 'none'}")
    kind = clips[0]
    if kind == "images":
        clip = fields["images"]
        if not isinstance(clip, np.ndarray) or clip.dtype != np.uint8 or clip.ndim != 4 or clip.shape[-1] != 3:
            raise ApiError(422, f"images: expected uint8 (n, H, W, 3), got "
                                f"{getattr(clip, 'dtype', type(clip).__name__)} {list(getattr(clip, 'shape', []))}")
    else:
        clip = _float_array(fields[kind], kind, ndim=2)
    text_fields = [k for k in ("instruction", "instruction_embedding", "task") if k in fields]
    if len(text_fields) != 1:
        raise ApiError(422, f"expected exactly one of instruction / instruction_embedding, got {text_fields or 'none'}")
    instr, emb = None, None
    if text_fields[0] == "instruction_embedding":
        emb = fields["instruction_embedding"]
        try:
            one_row = np.ndim(emb) == 2 and len(emb) == 1
        except ValueError:  # ragged: _float_array says so
            one_row = False
        emb = _float_array(emb[0] if one_row else emb, "instruction_embedding", ndim=1,
                           shape_hint="a 1-D array of numbers (or one row of them)")
    else:
        instr = _text_field(fields[text_fields[0]], text_fields[0])
    mode = fields.get("mode", "all")
    mode = _text_field(mode, "mode") if isinstance(mode, np.ndarray) else mode
    if mode not in ("all", "last"):
        raise ApiError(422, f"mode: expected 'all' or 'last', got {mode!r}")
    return {"clip_kind": kind, "clip": clip, "instruction": instr, "instruction_embedding": emb, "mode": mode}


def plan_rows(n: int, num_frames: int, mode: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Model rows for a clip of n frames: idx (r, num_frames) frame indices per row, and for each output
    value its (row, position). mode 'all': n <= num_frames is one row (the clip, its last frame repeated);
    longer: the first num_frames frames (prefixes 1..num_frames) then one row per longer prefix, resampled
    as in training. 'last': one row, the whole clip resampled."""
    nf = num_frames
    if mode == "last":
        return clip_index_table(n, nf)[None], np.zeros(1, np.int64), np.array([min(n, nf) - 1])
    if n <= nf:
        return clip_index_table(n, nf)[None], np.zeros(n, np.int64), np.arange(n)
    rows = [np.arange(nf)] + [clip_index_table(L, nf) for L in range(nf + 1, n + 1)]
    row_of = np.concatenate([np.zeros(nf, np.int64), np.arange(1, n - nf + 1)])
    pos = np.concatenate([np.arange(nf), np.full(n - nf, nf - 1)])
    return np.stack(rows), row_of, pos
