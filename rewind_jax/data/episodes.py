"""Raw episode store: rendered frames, actions and proprio before any encoding, as one HDF5 file.

Every source of robot data (MetaWorld rollouts, Koch recordings, LeRobot / Open-X imports) writes
here, so the encode step and everything after it never care where an episode came from.

Layout (format ``rewind-episodes``, version 1)::

    /                       attrs: format, version, metadata (JSON)
    /episodes/<key>/        one group per episode, key = caller's stable name (e.g. "door-open/seed3/demo")
        frames/<camera>     (T+1, H, W, 3) uint8, chunked one frame per chunk, gzip
        actions             (T, A) float32
        proprio             (T+1, P) float32
        state               (T+1, S) float32              (optional)
        success             (T+1,) bool, success flag after each observation
        extra/<name>        any other per-step array      (optional, e.g. Koch leader actions)
        attrs: task, instruction, instruction_id, seed, outcome, info (JSON)

An episode is written into a temporary group and renamed into place only when complete, so an
interrupted writer never leaves a half episode under a real key; leftovers are removed on the next open
in append mode.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Iterator

import h5py
import numpy as np

FORMAT = "rewind-episodes"
VERSION = 1
_TMP_PREFIX = "_incomplete_"


class EpisodeStoreError(ValueError):
    """A malformed episode file or episode; the message names the file and field."""


@dataclasses.dataclass
class Episode:
    """One episode of T steps (T actions, T+1 observations).

    frames: camera name -> (T+1, H, W, 3) uint8; may be empty for state-only episodes.
    actions: (T, A) float32. proprio: (T+1, P) float32. state: (T+1, S) float32 or None.
    success: (T+1,) bool. extra: name -> array with leading dim T or T+1.
    outcome: a free label; MetaWorld uses "demo", "success", "near-success", "failure".
    """

    frames: dict[str, np.ndarray]
    actions: np.ndarray
    proprio: np.ndarray
    success: np.ndarray
    task: str
    instruction: str = ""
    instruction_id: int = 0
    seed: int = -1
    outcome: str = "demo"
    state: np.ndarray | None = None
    extra: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    info: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def length(self) -> int:
        """Number of actions T."""
        return int(self.actions.shape[0])

    def validate(self, where: str = "episode") -> None:
        """Raise EpisodeStoreError if shapes or dtypes disagree."""
        if not self.frames and self.state is None:
            raise EpisodeStoreError(
                f"{where}: no camera frames and no state (expected frames/<camera> or a state array)")
        t = self.length
        if self.actions.ndim != 2:
            raise EpisodeStoreError(f"{where}/actions: expected (T, A), got shape {self.actions.shape}")
        for cam, fr in self.frames.items():
            if fr.dtype != np.uint8 or fr.ndim != 4 or fr.shape[-1] != 3:
                raise EpisodeStoreError(
                    f"{where}/frames/{cam}: expected (T+1, H, W, 3) uint8, got {fr.shape} {fr.dtype}")
            if fr.shape[0] != t + 1:
                raise EpisodeStoreError(
                    f"{where}/frames/{cam}: expected T+1={t + 1} frames for T={t} actions, got {fr.shape[0]}")
        for name, arr in (("proprio", self.proprio), ("success", self.success), ("state", self.state)):
            if arr is not None and arr.shape[0] != t + 1:
                raise EpisodeStoreError(f"{where}/{name}: expected leading dim T+1={t + 1}, got {arr.shape}")
        for name, arr in self.extra.items():
            if arr.shape[0] not in (t, t + 1):
                raise EpisodeStoreError(f"{where}/extra/{name}: expected leading dim {t} or {t + 1}, got {arr.shape}")
        if not self.task:
            raise EpisodeStoreError(f"{where}: empty task name")


class EpisodeStore:
    """Append-only HDF5 file of episodes. Use as a context manager or call close().

    mode "r" reads, "a" creates or appends. ``metadata`` (JSON-able dict) is merged into the file's
    metadata on open in append mode (e.g. renderer settings, camera, generator version).
    """

    def __init__(self, path: str | os.PathLike, mode: str = "r", metadata: dict | None = None):
        self.path = os.fspath(path)
        if mode not in ("r", "a"):
            raise ValueError(f"EpisodeStore mode must be 'r' or 'a', got {mode!r}")
        if mode == "r" and not os.path.exists(self.path):
            raise FileNotFoundError(f"{self.path}: episode store not found")
        try:
            self._f = h5py.File(self.path, mode)
        except OSError as e:
            raise EpisodeStoreError(f"{self.path}: not a readable HDF5 file ({e})") from e
        self.mode = mode
        f = self._f
        if mode == "a" and "format" not in f.attrs:
            f.attrs["format"] = FORMAT
            f.attrs["version"] = VERSION
            f.attrs["metadata"] = json.dumps({})
            f.create_group("episodes")
        if f.attrs.get("format") != FORMAT:
            self._f.close()
            raise EpisodeStoreError(f"{self.path}: attribute 'format' is {f.attrs.get('format')!r}, expected {FORMAT!r}")
        if int(f.attrs.get("version", -1)) > VERSION:
            self._f.close()
            raise EpisodeStoreError(f"{self.path}: format version {f.attrs['version']} is newer than supported {VERSION}")
        if "episodes" not in f:
            raise EpisodeStoreError(f"{self.path}: missing group 'episodes'")
        if mode == "a":
            for k in [k for k in f["episodes"] if k.startswith(_TMP_PREFIX)]:
                del f["episodes"][k]  # an interrupted write
            if metadata:
                merged = {**self.metadata, **metadata}
                f.attrs["metadata"] = json.dumps(merged, sort_keys=True)
            f.flush()

    # -- file-level -------------------------------------------------------------------------------
    @property
    def metadata(self) -> dict:
        return json.loads(self._f.attrs.get("metadata", "{}"))

    def close(self) -> None:
        if self._f.id.valid:
            self._f.close()

    def __enter__(self) -> "EpisodeStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def keys(self) -> list[str]:
        """Episode keys in insertion-independent (sorted) order."""
        return sorted(_decode_key(k) for k in self._f["episodes"] if not k.startswith(_TMP_PREFIX))

    def __len__(self) -> int:
        return len(self.keys())

    def __contains__(self, key: str) -> bool:
        return _encode_key(key) in self._f["episodes"]

    # -- write ------------------------------------------------------------------------------------
    def append(self, key: str, ep: Episode, compression: str | None = "gzip") -> None:
        """Write one episode under ``key``; refuses an existing key. Atomic per episode."""
        if self.mode != "a":
            raise EpisodeStoreError(f"{self.path}: opened read-only")
        if key in self:
            raise EpisodeStoreError(f"{self.path}: episode {key!r} already exists")
        ep.validate(f"{self.path}:{key}")
        eps = self._f["episodes"]
        tmp = _TMP_PREFIX + _encode_key(key)
        if tmp in eps:
            del eps[tmp]
        g = eps.create_group(tmp)
        fg = g.create_group("frames")
        for cam, fr in ep.frames.items():
            fg.create_dataset(cam, data=fr, chunks=(1, *fr.shape[1:]), compression=compression)
        g.create_dataset("actions", data=np.asarray(ep.actions, np.float32))
        g.create_dataset("proprio", data=np.asarray(ep.proprio, np.float32))
        g.create_dataset("success", data=np.asarray(ep.success, bool))
        if ep.state is not None:
            g.create_dataset("state", data=np.asarray(ep.state, np.float32))
        if ep.extra:
            xg = g.create_group("extra")
            for name, arr in ep.extra.items():
                xg.create_dataset(name, data=np.asarray(arr))
        g.attrs["task"] = ep.task
        g.attrs["instruction"] = ep.instruction
        g.attrs["instruction_id"] = int(ep.instruction_id)
        g.attrs["seed"] = int(ep.seed)
        g.attrs["outcome"] = ep.outcome
        g.attrs["info"] = json.dumps(ep.info, sort_keys=True, default=_json_default)
        self._f.flush()
        eps.move(tmp, _encode_key(key))
        self._f.flush()

    # -- read -------------------------------------------------------------------------------------
    def attrs(self, key: str) -> dict:
        """Episode attributes without reading any arrays (task, outcome, seed, length, ...)."""
        g = self._group(key)
        a = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in g.attrs.items()}
        a["info"] = json.loads(a.get("info", "{}"))
        a["length"] = int(g["actions"].shape[0])
        a["cameras"] = sorted(g["frames"].keys())
        return a

    def read(self, key: str, cameras: list[str] | None = None, frames: bool = True) -> Episode:
        """Read one episode; ``frames=False`` skips the image arrays (cheap metadata/proprio read)."""
        g = self._group(key)
        where = f"{self.path}:{key}"
        for field in ("frames", "actions", "proprio", "success"):
            if field not in g:
                raise EpisodeStoreError(f"{where}: missing field {field!r}")
        cams = sorted(g["frames"].keys()) if cameras is None else cameras
        for c in cams:
            if c not in g["frames"]:
                raise EpisodeStoreError(f"{where}: no camera {c!r} (has {sorted(g['frames'].keys())})")
        fr = {c: (g["frames"][c][()] if frames else np.zeros((0,), np.uint8)) for c in cams}
        a = g.attrs
        return Episode(
            frames=fr,
            actions=g["actions"][()],
            proprio=g["proprio"][()],
            success=g["success"][()],
            state=g["state"][()] if "state" in g else None,
            extra={k: v[()] for k, v in g["extra"].items()} if "extra" in g else {},
            task=_s(a["task"]),
            instruction=_s(a.get("instruction", "")),
            instruction_id=int(a.get("instruction_id", 0)),
            seed=int(a.get("seed", -1)),
            outcome=_s(a.get("outcome", "demo")),
            info=json.loads(a.get("info", "{}")),
        )

    def __iter__(self) -> Iterator[tuple[str, Episode]]:
        for k in self.keys():
            yield k, self.read(k)

    def select(self, task: str | None = None, outcome: str | None = None) -> list[str]:
        """Keys whose task / outcome match (None matches anything)."""
        out = []
        for k in self.keys():
            a = self._group(k).attrs
            if task is not None and _s(a["task"]) != task:
                continue
            if outcome is not None and _s(a.get("outcome", "")) != outcome:
                continue
            out.append(k)
        return out

    def _group(self, key: str) -> h5py.Group:
        ek = _encode_key(key)
        if ek not in self._f["episodes"]:
            raise KeyError(f"{self.path}: no episode {key!r}")
        return self._f["episodes"][ek]


def _encode_key(key: str) -> str:
    # HDF5 treats '/' as a path separator; keep keys flat.
    return key.replace("/", "|")


def _decode_key(key: str) -> str:
    return key.replace("|", "/")


def _s(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")
