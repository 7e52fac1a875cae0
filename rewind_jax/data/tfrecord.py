"""TensorFlow-free TFRecord files and ``tf.train.Example`` messages (numpy + pure Python).

TFRecord framing, per record (all little-endian)::

    uint64 length | uint32 masked_crc32c(length bytes) | data[length] | uint32 masked_crc32c(data)

with ``masked(c) = ((c >> 15) | (c << 17)) + 0xa282ead8 (mod 2**32)`` and CRC-32C (Castagnoli).

``tf.train.Example`` wire format (proto3), decoded by hand so no protobuf schema is needed::

    Example  { Features features = 1; }
    Features { map<string, Feature> feature = 1; }        # entries: key = 1, value = 2
    Feature  { oneof { BytesList bytes_list = 1; FloatList float_list = 2; Int64List int64_list = 3; } }
    BytesList { repeated bytes value = 1; }  FloatList { repeated float value = 1 [packed]; }
    Int64List { repeated int64 value = 1 [packed]; }

Decoded features are ``list[bytes]`` (bytes_list), ``(n,) float32`` or ``(n,) int64`` arrays.
"""

from __future__ import annotations

import os
import struct
from functools import lru_cache
from typing import Callable, Iterable, Iterator

import numpy as np

Feature = "list[bytes] | np.ndarray"
_MASK_DELTA = 0xA282EAD8
_POLY = 0x82F63B78  # CRC-32C, reflected


class TFRecordError(ValueError):
    """A corrupt or truncated TFRecord file or a malformed Example; the message names file and offset."""

    def __init__(self, message: str, offset: int = -1):
        super().__init__(message)
        self.offset = offset


# -- CRC-32C ------------------------------------------------------------------------------------
def _make_table() -> np.ndarray:
    t = np.arange(256, dtype=np.uint32)
    for _ in range(8):
        t = np.where(t & 1, (t >> 1) ^ np.uint32(_POLY), t >> 1).astype(np.uint32)
    return t


_TABLE = _make_table()
_TABLE_LIST = _TABLE.tolist()


def _crc_scalar(crc: int, buf) -> int:
    """Raw (no pre/post inversion) CRC update over a short buffer, one byte at a time."""
    t = _TABLE_LIST
    for b in bytes(buf):
        crc = t[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc


def _crc_lanes(lanes: np.ndarray) -> np.ndarray:
    """Raw CRC from state 0 of each row of (K, m) uint8, vectorised over rows: (K,) uint32."""
    cols = np.ascontiguousarray(lanes.T)  # (m, K): one contiguous row per byte position
    c = np.zeros(lanes.shape[0], np.uint32)
    for j in range(cols.shape[0]):
        c = _TABLE[(c ^ cols[j]) & 0xFF] ^ (c >> 8)
    return c


@lru_cache(maxsize=8)
def _shift_tables(m: int) -> tuple[list[int], list[int], list[int], list[int]]:
    """Byte tables of the linear map s -> rawcrc(s, m zero bytes), so it costs 4 lookups."""
    basis = (np.uint32(1) << np.arange(32, dtype=np.uint32)).astype(np.uint32)
    for _ in range(m):
        basis = _TABLE[basis & 0xFF] ^ (basis >> 8)
    v = np.arange(256)
    bits = ((v[:, None] >> np.arange(8)) & 1).astype(bool)  # (256, 8)
    out = []
    for k in range(4):
        sel = np.where(bits, basis[8 * k: 8 * k + 8][None, :], np.uint32(0))
        out.append(np.bitwise_xor.reduce(sel, axis=1).astype(np.uint32).tolist())
    return tuple(out)  # type: ignore[return-value]


def crc32c(data: bytes | bytearray | memoryview | np.ndarray) -> int:
    """CRC-32C (Castagnoli) of ``data`` as an unsigned 32-bit int; crc32c(b"123456789") == 0xE3069283.

    Long buffers are cut into equal lanes whose CRCs are computed together in numpy and then
    chained with the zero-extension operator (CRC is linear), ~100 MB/s without a C extension.
    """
    buf = np.frombuffer(memoryview(data).cast("B"), np.uint8) if not isinstance(data, np.ndarray) \
        else np.ascontiguousarray(data, np.uint8).reshape(-1)
    n = buf.shape[0]
    crc = 0xFFFFFFFF
    if n < 2048:
        return _crc_scalar(crc, buf) ^ 0xFFFFFFFF
    m = 256 if n < (1 << 20) else 4096
    r = n % m
    crc = _crc_scalar(crc, buf[:r])
    lane_crcs = _crc_lanes(buf[r:].reshape(-1, m)).tolist()
    t0, t1, t2, t3 = _shift_tables(m)
    for c in lane_crcs:
        crc = t0[crc & 0xFF] ^ t1[(crc >> 8) & 0xFF] ^ t2[(crc >> 16) & 0xFF] ^ t3[crc >> 24] ^ c
    return crc ^ 0xFFFFFFFF


def masked_crc32c(data) -> int:
    """The TFRecord checksum: CRC-32C rotated right by 15 bits plus 0xa282ead8, mod 2**32."""
    c = crc32c(data)
    return ((((c >> 15) | (c << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


# -- TFRecord framing ---------------------------------------------------------------------------
def iter_records(path: str | os.PathLike, verify_crc: bool = True,
                 on_corrupt: Callable[[TFRecordError], None] | None = None) -> Iterator[tuple[int, bytes]]:
    """Yield (byte offset, payload) of each record of one uncompressed TFRecord file.

    A bad length CRC or a truncated record raises TFRecordError (the framing after it cannot be
    trusted). A bad data CRC raises too, unless ``on_corrupt`` is given: then it is called with the
    error and reading goes on with the next record (the length was verified, so framing is intact).
    """
    path = os.fspath(path)
    with open(path, "rb") as f:
        offset = 0
        while True:
            head = f.read(12)
            if not head:
                return
            if len(head) < 12:
                raise TFRecordError(f"{path}: truncated record header at byte {offset} "
                                    f"({len(head)} of 12 bytes)", offset)
            (length,) = struct.unpack("<Q", head[:8])
            (len_crc,) = struct.unpack("<I", head[8:12])
            if verify_crc and masked_crc32c(head[:8]) != len_crc:
                raise TFRecordError(f"{path}: length checksum mismatch at byte {offset} "
                                    f"(not a TFRecord file, or corrupt; compressed files are not supported)", offset)
            data = f.read(length)
            tail = f.read(4)
            if len(data) < length or len(tail) < 4:
                raise TFRecordError(f"{path}: truncated record at byte {offset}: expected {length} data bytes "
                                    f"+ 4 CRC bytes, file ends after {len(data) + len(tail)}", offset)
            if verify_crc and masked_crc32c(data) != struct.unpack("<I", tail)[0]:
                err = TFRecordError(f"{path}: data checksum mismatch in record at byte {offset} ({length} bytes)",
                                    offset)
                if on_corrupt is None:
                    raise err
                on_corrupt(err)
            else:
                yield offset, data
            offset += 16 + length


def write_records(path: str | os.PathLike, payloads: Iterable[bytes]) -> int:
    """Write payloads as an uncompressed TFRecord file; returns the number of records."""
    n = 0
    with open(path, "wb") as f:
        for p in payloads:
            head = struct.pack("<Q", len(p))
            f.write(head + struct.pack("<I", masked_crc32c(head)) + p + struct.pack("<I", masked_crc32c(p)))
            n += 1
    return n


# -- protobuf wire format -----------------------------------------------------------------------
def _varint(buf: memoryview, pos: int, end: int, where: str) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= end:
            raise TFRecordError(f"{where}: varint runs past the end of its message")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7
        if shift >= 70:
            raise TFRecordError(f"{where}: varint longer than 10 bytes")


def _fields(buf: memoryview, pos: int, end: int, where: str) -> Iterator[tuple[int, int, int, int]]:
    """Yield (field number, wire type, value or start, end) for each field of one message."""
    while pos < end:
        tag, pos = _varint(buf, pos, end, where)
        field, wt = tag >> 3, tag & 7
        if wt == 0:
            v, pos = _varint(buf, pos, end, where)
            yield field, wt, v, pos
        elif wt == 2:
            n, pos = _varint(buf, pos, end, where)
            if pos + n > end:
                raise TFRecordError(f"{where}: field {field} length {n} runs past the end of its message")
            yield field, wt, pos, pos + n
            pos += n
        elif wt == 5:
            if pos + 4 > end:
                raise TFRecordError(f"{where}: truncated fixed32 field {field}")
            yield field, wt, pos, pos + 4
            pos += 4
        elif wt == 1:
            if pos + 8 > end:
                raise TFRecordError(f"{where}: truncated fixed64 field {field}")
            yield field, wt, pos, pos + 8
            pos += 8
        else:
            raise TFRecordError(f"{where}: unsupported protobuf wire type {wt} (field {field})")


def _packed_varints(buf: memoryview, a: int, b: int, where: str) -> list[int]:
    raw = np.frombuffer(buf[a:b], np.uint8)
    if not (raw & 0x80).any():  # every value is one byte (flags, small ints): no loop needed
        return raw.astype(np.int64).tolist()
    out, pos = [], a
    while pos < b:
        v, pos = _varint(buf, pos, b, where)
        out.append(v)
    return out


def _signed64(vals: list[int]) -> np.ndarray:
    return np.array([v - (1 << 64) if v >= (1 << 63) else v for v in vals], np.int64)


def _parse_feature(buf: memoryview, a: int, b: int, where: str):
    for kind, wt, s, e in _fields(buf, a, b, where):
        if wt != 2:
            continue
        if kind == 1:
            return [bytes(buf[s2:e2]) for f, w, s2, e2 in _fields(buf, s, e, where) if f == 1 and w == 2]
        if kind == 2:
            parts = []
            for f, w, s2, e2 in _fields(buf, s, e, where):
                if f == 1:  # packed (wt 2) or one unpacked fixed32 (wt 5)
                    parts.append(np.frombuffer(buf[s2:e2], "<f4"))
            return np.concatenate(parts).astype(np.float32) if parts else np.zeros(0, np.float32)
        if kind == 3:
            vals: list[int] = []
            for f, w, s2, e2 in _fields(buf, s, e, where):
                if f == 1 and w == 2:
                    vals.extend(_packed_varints(buf, s2, e2, where))
                elif f == 1 and w == 0:
                    vals.append(s2)
            return _signed64(vals)
    return []  # a Feature with no kind set (tf treats it as empty)


def parse_example(payload: bytes | memoryview, where: str = "example") -> dict[str, list[bytes] | np.ndarray]:
    """Decode a serialized tf.train.Example into {feature name: list[bytes] | float32/int64 array}."""
    buf = memoryview(payload).cast("B")
    out: dict[str, list[bytes] | np.ndarray] = {}
    for f, wt, s, e in _fields(buf, 0, len(buf), where):
        if f != 1 or wt != 2:
            continue
        for f2, wt2, s2, e2 in _fields(buf, s, e, where):
            if f2 != 1 or wt2 != 2:
                continue
            key, val = None, (0, 0)
            for f3, wt3, s3, e3 in _fields(buf, s2, e2, where):
                if f3 == 1 and wt3 == 2:
                    key = bytes(buf[s3:e3]).decode("utf-8", "replace")
                elif f3 == 2 and wt3 == 2:
                    val = (s3, e3)
            if key is None:
                raise TFRecordError(f"{where}: a feature map entry has no key")
            out[key] = _parse_feature(buf, val[0], val[1], f"{where}/{key}")
    return out


def _enc_varint(v: int) -> bytes:
    if v < 0:
        v += 1 << 64
    out = bytearray()
    while v >= 0x80:
        out.append((v & 0x7F) | 0x80)
        v >>= 7
    out.append(v)
    return bytes(out)


def _enc_len(field: int, data: bytes) -> bytes:
    return _enc_varint((field << 3) | 2) + _enc_varint(len(data)) + data


def encode_example(features: dict[str, "list[bytes] | list[str] | np.ndarray | list[float] | list[int]"]) -> bytes:
    """Serialize {name: values} as a tf.train.Example (bytes/str -> bytes_list, floats -> float_list,
    ints/bools -> int64_list), e.g. to write small RLDS shards for tests or conversions."""
    entries = []
    for key, vals in features.items():
        if isinstance(vals, np.ndarray) and vals.dtype.kind in "fiub":
            arr = vals.reshape(-1)
        elif len(vals) and isinstance(vals[0], (bytes, str)):
            arr = None
        else:
            arr = np.asarray(vals).reshape(-1)
            if arr.size == 0:
                arr = arr.astype(np.float32)
        if arr is None:
            blist = b"".join(_enc_len(1, v.encode() if isinstance(v, str) else bytes(v)) for v in vals)
            feat = _enc_len(1, blist)
        elif arr.dtype.kind == "f":
            feat = _enc_len(2, _enc_len(1, arr.astype("<f4").tobytes()))
        else:
            feat = _enc_len(3, _enc_len(1, b"".join(_enc_varint(int(v)) for v in arr.astype(np.int64))))
        entries.append(_enc_len(1, _enc_len(1, key.encode()) + _enc_len(2, feat)))
    return _enc_len(1, b"".join(entries))
