"""The annotation's names (the two columns, its work folder), its error, and the file writes every part
of it makes (each file written under a temporary name and renamed into place)."""

from __future__ import annotations

import hashlib
import os
from typing import Any

import numpy as np

from rewind_jax.data import lerobot as lr
from rewind_jax.files import write_json_atomic

REWARD_KEY = "next.reward"
PROGRESS_KEY = "observation.progress"
WORK_DIR = ".annotate"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
SCALAR_FEATURE = {"dtype": "float32", "shape": [1], "names": None}


class AnnotateError(ValueError):
    """Inputs that cannot be annotated as asked; the message names the file, flag or field."""


def _write_json(path: str, obj: Any, indent: int | None = 4) -> None:
    write_json_atomic(path, obj, indent=indent, sort_keys=False, ensure_ascii=False)


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _save_npy(path: str, arr: np.ndarray) -> None:
    with open(path, "wb") as f:
        np.save(f, np.asarray(arr, np.float32))


def _glob(folder: str, suffix: str) -> list[str]:
    out = []
    for dirpath, _, files in os.walk(folder):
        out += [os.path.join(dirpath, f) for f in files if f.endswith(suffix)]
    return out


def _read_json(path: str, missing_ok: bool = False):
    if missing_ok and not os.path.exists(path):
        return None
    return lr._json(path)
