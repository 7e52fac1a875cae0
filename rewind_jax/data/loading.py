"""Open whatever trajectory file a user points at: our TrajectoryStore, or a release embedding HDF5."""

from __future__ import annotations

import os

import h5py

from rewind_jax.data import store as store_mod
from rewind_jax.data.release import import_release_h5
from rewind_jax.data.store import StoreError, TrajectoryStore


def open_store(path: str, role: str = "data", frame_dtype: str = "auto") -> TrajectoryStore:
    """Load ``path`` as a TrajectoryStore; release-format files (no 'format' attribute, one group per
    task with 'minilm_lang_embedding') are imported on the fly. ``role`` names the flag in errors.

    frame_dtype: the frames' dtype in memory (and so on the device): "auto" keeps a store's own dtype and
    imports a release file by frame width (float32 below 256, else float16); "float16" / "float32"
    converts (recorded in the store's metadata "frame_dtype")."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"--{role}: {path} does not exist")
    try:
        with h5py.File(path, "r") as f:
            fmt = f.attrs.get("format")
            is_release = fmt is None and any(
                isinstance(g, h5py.Group) and "minilm_lang_embedding" in g for g in f.values())
    except OSError as e:
        raise StoreError(f"--{role}: {path} is not a readable HDF5 file ({e})") from e
    if fmt == store_mod.FORMAT:
        return TrajectoryStore.load(path).with_frame_dtype(frame_dtype, where=f"--{role} {path}")
    if is_release:
        return import_release_h5(path, frame_dtype=frame_dtype)
    raise StoreError(f"--{role}: {path} is neither a rewind-jax TrajectoryStore (format attribute "
                     f"{fmt!r}) nor a release embedding file (groups with 'minilm_lang_embedding')")
