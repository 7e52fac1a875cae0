"""TrajectoryStore: every frame embedding of every trajectory packed in one array, plus task and
instruction tables. This is what the reward model trains on and what the offline phase labels.

HDF5 layout (format ``rewind-trajectories``, version 1)::

    frames            (N, D) float32 or float16   all frame embeddings, trajectory after trajectory
                                      (the store's frame dtype, see FRAME_DTYPES)
    offsets, lengths  (K,) int64        trajectory k is frames[offsets[k] : offsets[k] + lengths[k]]
    traj_task         (K,) int32        index into task_names
    outcomes          (K,) str          "demo", "success", "near-success", "failure", "oxe", ...
    task_names        (n_tasks,) str
    instructions      (M, E) float32    instruction embeddings
    instruction_texts (M,) str
    instr_start, instr_count      (n_tasks,) int32  training instructions of task j (first = canonical)
    heldout_start, heldout_count  (n_tasks,) int32  held-out instructions (robustness metric only)
    proprio           (N, P) float32    optional, aligned with frames
    actions           (N, A) float32    optional; row t = action taken at frame t (last row of a traj is 0)
    attrs: format, version, metadata (JSON: frame_encoder, frame_dim, frame_dtype, text_encoder, text_dim, ...)

Frame dtype: a property of the store, recorded as metadata "frame_dtype". By default (``"auto"``) frames
narrower than ``FLOAT16_MIN_WIDTH`` (state features, e.g. MetaWorld's 39-D state) are float32, so they are
stored losslessly (float16 rounds a state coordinate by up to 2.4e-4, ~16% of a typical frame-to-frame
change); wider ones (DINOv2's 768-D embeddings) are float16. Stores written before the field existed read
as whatever dtype their frames dataset has.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Mapping, Sequence

import h5py
import numpy as np

from rewind_jax.files import atomic_path

FORMAT = "rewind-trajectories"
VERSION = 1
MIN_LENGTH = 3  # the clip sampler needs end - start >= 3
FRAME_DTYPES = ("float16", "float32")
"""Frame storage dtypes a store may have."""
FLOAT16_MIN_WIDTH = 256
"""``frame_dtype="auto"``: frames at least this wide are float16, narrower ones float32."""
_FLOAT16_MAX = float(np.finfo(np.float16).max)

_REQUIRED = ("frames", "offsets", "lengths", "traj_task", "outcomes", "task_names", "instructions",
             "instruction_texts", "instr_start", "instr_count", "heldout_start", "heldout_count")


class StoreError(ValueError):
    """A malformed TrajectoryStore; the message names the file and the field."""


def resolve_frame_dtype(frame_dtype, width: int) -> np.dtype:
    """The storage dtype of ``width``-D frames: ``"auto"`` / None (float32 below FLOAT16_MIN_WIDTH, else
    float16), or ``"float16"`` / ``"float32"`` (names or numpy dtypes)."""
    if frame_dtype is None or (isinstance(frame_dtype, str) and frame_dtype == "auto"):
        return np.dtype(np.float32 if width < FLOAT16_MIN_WIDTH else np.float16)
    try:
        dt = np.dtype(frame_dtype)
    except TypeError:
        dt = None
    if dt is None or dt.name not in FRAME_DTYPES:
        raise StoreError(f"frame_dtype: found {frame_dtype!r}, expected 'auto' or one of {list(FRAME_DTYPES)}")
    return dt


def cast_frames(frames: np.ndarray, dtype, where: str = "frames") -> np.ndarray:
    """``frames`` in ``dtype``; a value float16 cannot hold is an error naming ``where``, not an inf."""
    dt = np.dtype(dtype)
    frames = np.asarray(frames)
    if dt == np.float16 and frames.dtype != np.float16 and frames.size:
        big = np.abs(frames) > _FLOAT16_MAX
        if big.any():
            raise StoreError(f"{where}: value {float(frames[big][0]):.6g} at index {np.argwhere(big)[0].tolist()} "
                             f"overflows float16 frame storage (max {_FLOAT16_MAX:g}); use frame_dtype float32 "
                             "(--data.frame-dtype float32)")
    return frames.astype(dt, copy=False)


def unknown_encoder(name) -> bool:
    """A recorded encoder name that says the encoder is not known (e.g. a release file without metadata)."""
    return isinstance(name, str) and name.startswith("unknown")


@dataclasses.dataclass(frozen=True, eq=False)
class TrajectoryStore:
    frames: np.ndarray
    offsets: np.ndarray
    lengths: np.ndarray
    traj_task: np.ndarray
    outcomes: tuple[str, ...]
    task_names: tuple[str, ...]
    instructions: np.ndarray
    instruction_texts: tuple[str, ...]
    instr_start: np.ndarray
    instr_count: np.ndarray
    heldout_start: np.ndarray
    heldout_count: np.ndarray
    proprio: np.ndarray | None = None
    actions: np.ndarray | None = None
    metadata: dict = dataclasses.field(default_factory=dict)

    # -- construction -----------------------------------------------------------------------------
    @classmethod
    def build(
        cls,
        trajectories: Sequence[np.ndarray],
        traj_tasks: Sequence[str],
        instructions: Mapping[str, np.ndarray],
        instruction_texts: Mapping[str, Sequence[str]] | None = None,
        heldout: Mapping[str, np.ndarray] | None = None,
        heldout_texts: Mapping[str, Sequence[str]] | None = None,
        outcomes: Sequence[str] | None = None,
        proprio: Sequence[np.ndarray] | None = None,
        actions: Sequence[np.ndarray] | None = None,
        metadata: dict | None = None,
        task_order: Sequence[str] | None = None,
        frame_dtype="auto",
    ) -> "TrajectoryStore":
        """Pack per-trajectory arrays.

        trajectories: K arrays (T_k, D). traj_tasks: K task names. instructions: task -> (n_j, E)
        training-instruction embeddings (row 0 = canonical). heldout: task -> (h_j, E) (may be absent).
        proprio / actions: K arrays (T_k, P) / (T_k, A) aligned with the frames (actions[-1] unused).
        task_order: the order of task_names (default: first appearance in traj_tasks, then the
        remaining instruction keys). frame_dtype: "auto" (float32 for frames narrower than
        FLOAT16_MIN_WIDTH, else float16), "float16" or "float32"; recorded in metadata["frame_dtype"].
        """
        if len(trajectories) != len(traj_tasks):
            raise StoreError(f"trajectories: {len(trajectories)} arrays but {len(traj_tasks)} task names")
        if not trajectories:
            raise StoreError("trajectories: empty (expected at least one trajectory)")
        names = list(task_order) if task_order is not None else list(dict.fromkeys(
            list(traj_tasks) + list(instructions.keys())))
        index = {n: i for i, n in enumerate(names)}
        for t in traj_tasks:
            if t not in index:
                raise StoreError(f"traj_tasks: task {t!r} is not in task_order {names}")
        lengths = np.array([len(x) for x in trajectories], np.int64)
        offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        train_rows, train_txt, ho_rows, ho_txt = [], [], [], []
        for n in names:
            emb = np.asarray(instructions.get(n, np.zeros((0, 0), np.float32)), np.float32)
            if emb.ndim != 2:
                raise StoreError(f"instructions[{n!r}]: expected (n, E), got shape {emb.shape}")
            txt = list((instruction_texts or {}).get(n, [""] * len(emb)))
            if len(txt) != len(emb):
                raise StoreError(f"instruction_texts[{n!r}]: {len(txt)} texts for {len(emb)} embeddings")
            h = np.asarray((heldout or {}).get(n, np.zeros((0, 0), np.float32)), np.float32)
            htxt = list((heldout_texts or {}).get(n, [""] * len(h)))
            if len(htxt) != len(h):
                raise StoreError(f"heldout_texts[{n!r}]: {len(htxt)} texts for {len(h)} embeddings")
            train_rows.append(emb), train_txt.extend(txt), ho_rows.append(h), ho_txt.extend(htxt)
        dims = {r.shape[1] for r in train_rows + ho_rows if len(r)}
        if len(dims) != 1:
            raise StoreError(f"instructions: expected one embedding width across tasks, got {sorted(dims)}")
        emb_dim = dims.pop()
        count = np.array([len(r) for r in train_rows], np.int32)
        hcount = np.array([len(r) for r in ho_rows], np.int32)
        # Held-out rows come after all training rows so the training rows stay contiguous.
        start = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int32)
        hstart = (count.sum() + np.concatenate([[0], np.cumsum(hcount)[:-1]])).astype(np.int32)
        instr_all = np.concatenate([r.reshape(-1, emb_dim) for r in train_rows + ho_rows], 0)
        packed = np.concatenate([np.asarray(x) for x in trajectories], 0)
        if packed.ndim != 2:
            raise StoreError(f"trajectories: expected (T, D) arrays, got a packed shape {packed.shape}")
        dtype = resolve_frame_dtype(frame_dtype, packed.shape[1])
        store = cls(
            frames=cast_frames(packed, dtype),
            offsets=offsets,
            lengths=lengths,
            traj_task=np.array([index[t] for t in traj_tasks], np.int32),
            outcomes=tuple(outcomes) if outcomes is not None else ("demo",) * len(trajectories),
            task_names=tuple(names),
            instructions=instr_all,
            instruction_texts=tuple(train_txt + ho_txt),
            instr_start=start,
            instr_count=count,
            heldout_start=hstart,
            heldout_count=hcount,
            proprio=None if proprio is None else np.concatenate(proprio, 0).astype(np.float32),
            actions=None if actions is None else np.concatenate(actions, 0).astype(np.float32),
            metadata={**dict(metadata or {}), "frame_dtype": dtype.name},
        )
        store.validate()
        return store

    def subset(self, indices: Sequence[int]) -> "TrajectoryStore":
        """A store of the trajectories ``indices`` (in that order) with the same frames (dtype kept), the
        instruction tables of the tasks that still have a trajectory, proprio / actions and metadata."""
        idx = [int(k) for k in indices]
        if not idx:
            raise StoreError("subset: no trajectory indices given")
        bad = [k for k in idx if not 0 <= k < self.num_trajectories]
        if bad:
            raise StoreError(f"subset: trajectory indices {bad[:5]} outside [0, {self.num_trajectories})")
        used = sorted({int(self.traj_task[k]) for k in idx})
        names = [self.task_names[j] for j in used]

        def rows(start, count, j):
            s, c = int(start[j]), int(count[j])
            return self.instructions[s:s + c], list(self.instruction_texts[s:s + c])

        tr = {self.task_names[j]: rows(self.instr_start, self.instr_count, j) for j in used}
        ho = {self.task_names[j]: rows(self.heldout_start, self.heldout_count, j) for j in used}
        sl = lambda a, k: a[int(self.offsets[k]):int(self.offsets[k] + self.lengths[k])]  # noqa: E731
        return TrajectoryStore.build(
            [sl(self.frames, k) for k in idx], [self.task_names[int(self.traj_task[k])] for k in idx],
            {n: v[0] for n, v in tr.items()}, {n: v[1] for n, v in tr.items()},
            heldout={n: v[0] for n, v in ho.items()}, heldout_texts={n: v[1] for n, v in ho.items()},
            outcomes=[self.outcomes[k] for k in idx],
            proprio=None if self.proprio is None else [sl(self.proprio, k) for k in idx],
            actions=None if self.actions is None else [sl(self.actions, k) for k in idx],
            metadata=dict(self.metadata), task_order=names, frame_dtype=self.frames.dtype)

    def with_frame_dtype(self, frame_dtype, where: str = "TrajectoryStore") -> "TrajectoryStore":
        """The same store with frames in ``frame_dtype`` ("auto" keeps the store's own dtype); ``where``
        names the store in errors (a value float16 cannot hold)."""
        if isinstance(frame_dtype, str) and frame_dtype == "auto":
            return self
        dt = resolve_frame_dtype(frame_dtype, self.frame_dim)
        if dt == self.frames.dtype and self.metadata.get("frame_dtype") == dt.name:
            return self
        return dataclasses.replace(self, frames=cast_frames(self.frames, dt, f"{where}: field 'frames'"),
                                   metadata={**self.metadata, "frame_dtype": dt.name})

    # -- basic properties -------------------------------------------------------------------------
    @property
    def num_trajectories(self) -> int:
        return int(self.lengths.shape[0])

    @property
    def num_tasks(self) -> int:
        return len(self.task_names)

    @property
    def frame_dim(self) -> int:
        return int(self.frames.shape[1])

    @property
    def text_dim(self) -> int:
        return int(self.instructions.shape[1])

    @property
    def frame_dtype(self) -> str:
        """The frames' storage dtype, "float16" or "float32"."""
        return self.frames.dtype.name

    def trajectory(self, k: int) -> np.ndarray:
        """(T_k, D) frames of trajectory k, as float32."""
        o, n = int(self.offsets[k]), int(self.lengths[k])
        return self.frames[o:o + n].astype(np.float32)

    def task_instructions(self, task: int | str, heldout: bool = False) -> np.ndarray:
        """(n, E) training (or held-out) instruction embeddings of a task."""
        j = self.task_names.index(task) if isinstance(task, str) else int(task)
        s, c = (self.heldout_start, self.heldout_count) if heldout else (self.instr_start, self.instr_count)
        return self.instructions[int(s[j]):int(s[j]) + int(c[j])]

    def trajectories_of(self, task: int | str, outcome: str | None = None) -> np.ndarray:
        """Indices of the trajectories of a task (optionally with a given outcome)."""
        j = self.task_names.index(task) if isinstance(task, str) else int(task)
        idx = np.nonzero(self.traj_task == j)[0]
        if outcome is not None:
            idx = np.array([k for k in idx if self.outcomes[k] == outcome], np.int64)
        return idx

    def padded(self, max_len: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """All trajectories as (K, T_max, D) float32 zero-padded, and lengths (K,)."""
        t = int(self.lengths.max()) if max_len is None else max_len
        out = np.zeros((self.num_trajectories, t, self.frame_dim), np.float32)
        for k in range(self.num_trajectories):
            x = self.trajectory(k)[:t]
            out[k, :len(x)] = x
        return out, np.minimum(self.lengths, t).astype(np.int32)

    def device_arrays(self) -> dict[str, np.ndarray]:
        """The arrays the on-device clip sampler needs (frames keep their storage dtype)."""
        return {
            "frames": self.frames,
            "offsets": self.offsets.astype(np.int32),
            "lengths": self.lengths.astype(np.int32),
            "traj_task": self.traj_task,
            "instructions": self.instructions.astype(np.float32),
            "instr_start": self.instr_start,
            "instr_count": self.instr_count,
        }

    # -- validation -------------------------------------------------------------------------------
    def validate(self, where: str = "TrajectoryStore") -> None:
        """Raise StoreError naming the field on any inconsistency."""
        def err(field, msg):
            raise StoreError(f"{where}: field '{field}': {msg}")

        if self.frames.ndim != 2:
            err("frames", f"expected (N, D), got shape {self.frames.shape}")
        if self.frames.dtype.name not in FRAME_DTYPES:
            err("frames", f"dtype {self.frames.dtype} (expected one of {list(FRAME_DTYPES)})")
        n, k = self.frames.shape[0], self.lengths.shape[0]
        if k == 0:
            err("lengths", "no trajectories")
        for f in ("offsets", "traj_task"):
            if getattr(self, f).shape != (k,):
                err(f, f"expected shape ({k},), got {getattr(self, f).shape}")
        if len(self.outcomes) != k:
            err("outcomes", f"expected {k} entries, got {len(self.outcomes)}")
        short = np.nonzero(self.lengths < MIN_LENGTH)[0]
        if short.size:
            err("lengths", f"trajectory {int(short[0])} has {int(self.lengths[short[0]])} frames, "
                           f"expected at least {MIN_LENGTH} ({short.size} such trajectories)")
        if np.any(self.offsets + self.lengths > n) or np.any(self.offsets < 0):
            err("offsets", f"trajectory ranges exceed the {n} packed frames")
        nt = len(self.task_names)
        for f in ("instr_start", "instr_count", "heldout_start", "heldout_count"):
            if getattr(self, f).shape != (nt,):
                err(f, f"expected shape ({nt},) for {nt} tasks, got {getattr(self, f).shape}")
        if np.any(self.traj_task < 0) or np.any(self.traj_task >= nt):
            err("traj_task", f"task index outside [0, {nt})")
        m = self.instructions.shape[0]
        if self.instructions.ndim != 2:
            err("instructions", f"expected (M, E), got shape {self.instructions.shape}")
        if len(self.instruction_texts) != m:
            err("instruction_texts", f"expected {m} texts, got {len(self.instruction_texts)}")
        used = np.unique(self.traj_task)
        empty = [self.task_names[j] for j in used if self.instr_count[j] <= 0]
        if empty:
            err("instr_count", f"tasks with trajectories but no training instruction: {empty}")
        no_traj = [self.task_names[j] for j in range(nt) if j not in set(used.tolist())]
        if no_traj:
            err("traj_task", f"tasks without any trajectory: {no_traj}")
        for f in ("instr", "heldout"):
            s, c = getattr(self, f + "_start"), getattr(self, f + "_count")
            if np.any(s < 0) or np.any(s + c > m) or np.any(c < 0):
                err(f + "_start", f"instruction ranges exceed the {m} instruction rows")
        for f, arr in (("frames", self.frames), ("instructions", self.instructions),
                       ("proprio", self.proprio), ("actions", self.actions)):
            if arr is not None and not np.all(np.isfinite(arr)):
                bad = np.argwhere(~np.isfinite(arr))[0].tolist()
                err(f, f"non-finite value (NaN or inf) at index {bad}")
        for f in ("proprio", "actions"):
            arr = getattr(self, f)
            if arr is not None and (arr.ndim != 2 or arr.shape[0] != n):
                err(f, f"expected ({n}, ·) aligned with frames, got {arr.shape}")
        md = self.metadata
        for key, val in (("frame_dim", self.frame_dim), ("text_dim", self.text_dim)):
            if key in md and int(md[key]) != val:
                err("metadata", f"{key}={md[key]} but the arrays have {val}")
        if "frame_dtype" in md and md["frame_dtype"] != self.frames.dtype.name:
            err("metadata", f"frame_dtype={md['frame_dtype']!r} but the frames are {self.frames.dtype.name}")

    def check_compatible(self, other: "TrajectoryStore", where: str = "stores") -> None:
        """Two stores mixed in one run must share frame/text dims and encoders (an encoder recorded as
        unknown, e.g. a release file's, cannot be checked and passes)."""
        for name, a, b in (("frame_dim", self.frame_dim, other.frame_dim),
                           ("text_dim", self.text_dim, other.text_dim)):
            if a != b:
                raise StoreError(f"{where}: {name} differs ({a} vs {b})")
        for key in ("frame_encoder", "text_encoder"):
            a, b = self.metadata.get(key), other.metadata.get(key)
            if a and b and a != b and not (unknown_encoder(a) or unknown_encoder(b)):
                raise StoreError(f"{where}: metadata '{key}' differs ({a!r} vs {b!r})")

    # -- I/O --------------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> None:
        """Write atomically (temp file in the same folder, then rename)."""
        md = {**self.metadata, "frame_dim": self.frame_dim, "text_dim": self.text_dim,
              "frame_dtype": self.frames.dtype.name}
        with atomic_path(path, ".h5") as tmp, h5py.File(tmp, "w") as f:
            f.attrs["format"] = FORMAT
            f.attrs["version"] = VERSION
            f.attrs["metadata"] = json.dumps(md, sort_keys=True)
            f.create_dataset("frames", data=self.frames, chunks=True)  # in the store's own frame dtype
            for name in ("offsets", "lengths", "traj_task", "instructions", "instr_start",
                         "instr_count", "heldout_start", "heldout_count"):
                f.create_dataset(name, data=getattr(self, name))
            str_dt = h5py.string_dtype()
            for name in ("outcomes", "task_names", "instruction_texts"):
                f.create_dataset(name, data=np.array(getattr(self, name), dtype=object), dtype=str_dt)
            for name in ("proprio", "actions"):
                if getattr(self, name) is not None:
                    f.create_dataset(name, data=getattr(self, name))

    @classmethod
    def load(cls, path: str | os.PathLike) -> "TrajectoryStore":
        path = os.fspath(path)
        if not os.path.exists(path):
            raise FileNotFoundError(f"{path}: trajectory store not found")
        try:
            f = h5py.File(path, "r")
        except OSError as e:
            raise StoreError(f"{path}: not a readable HDF5 file ({e})") from e
        with f:
            fmt = f.attrs.get("format")
            if fmt != FORMAT:
                raise StoreError(f"{path}: attribute 'format' is {fmt!r}, expected {FORMAT!r} "
                                 "(release files are imported with rewind_jax.data.release)")
            if int(f.attrs.get("version", -1)) > VERSION:
                raise StoreError(f"{path}: format version {f.attrs['version']} newer than supported {VERSION}")
            missing = [k for k in _REQUIRED if k not in f]
            if missing:
                raise StoreError(f"{path}: missing field(s) {missing}")
            try:
                md = json.loads(f.attrs.get("metadata", "{}"))
            except json.JSONDecodeError as e:
                raise StoreError(f"{path}: attribute 'metadata' is not JSON ({e})") from e

            def strs(k):
                return tuple(s.decode() if isinstance(s, bytes) else str(s) for s in f[k][()])

            frames = f["frames"][()]
            if frames.dtype.name not in FRAME_DTYPES:
                raise StoreError(f"{path}: field 'frames': dtype {frames.dtype} (expected one of {list(FRAME_DTYPES)})")
            md.setdefault("frame_dtype", frames.dtype.name)  # stores written before the field: the dataset's dtype

            store = cls(
                frames=frames,
                offsets=f["offsets"][()].astype(np.int64),
                lengths=f["lengths"][()].astype(np.int64),
                traj_task=f["traj_task"][()].astype(np.int32),
                outcomes=strs("outcomes"),
                task_names=strs("task_names"),
                instructions=f["instructions"][()].astype(np.float32),
                instruction_texts=strs("instruction_texts"),
                instr_start=f["instr_start"][()].astype(np.int32),
                instr_count=f["instr_count"][()].astype(np.int32),
                heldout_start=f["heldout_start"][()].astype(np.int32),
                heldout_count=f["heldout_count"][()].astype(np.int32),
                proprio=f["proprio"][()] if "proprio" in f else None,
                actions=f["actions"][()] if "actions" in f else None,
                metadata=md,
            )
        store.validate(where=path)
        return store
