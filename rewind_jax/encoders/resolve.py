"""Which encoders reproduce a model's inputs: the frame encoder a reward model / policy was trained on, and
the embedding of an instruction (from the text encoder, or read from an encoded store).

    fe = frame_encoder_for("state", "state-pad-64", 64)        # checked by name and width
    text, z = instruction_embedding("window-close")            # canonical instruction, MiniLM (384,)
    text, z = instruction_embedding("window-close", store="data/metaworld/eval_demos.emb.h5")

Used by the online loop (rl/online), the population (rl/population) and policy evaluation
(eval/policy_eval.py). Encoders are kept per (kind, weights, dtype) so a process that runs several
online phases loads and compiles each one once.
"""

from __future__ import annotations

import functools
import os
import re

import numpy as np

from rewind_jax.data.metaworld import load_instructions
from rewind_jax.data.store import TrajectoryStore
from rewind_jax.encoders import HUB_POS_SUFFIX, FrameEncoder, load_frame_encoder, load_text_encoder

_STATE_NAME = re.compile(r"^state-(pad)-(\d+)$|^state-(linear)-(\d+)-seed(\d+)$")


def _weights_stamp(path: str | None):
    """(name, size, mtime) of a checkpoint folder's files (or of one file); None for a Hub id or no path."""
    if not path or not os.path.exists(path):
        return None
    files = sorted(os.path.join(path, n) for n in os.listdir(path)) if os.path.isdir(path) else [path]
    return tuple((f, st.st_size, st.st_mtime_ns) for f in files for st in [os.stat(f)])


@functools.lru_cache(maxsize=4)
def _frame_encoder(kind: str, path: str | None = None, dtype: str = "float32", stamp=None, **kw):
    """load_frame_encoder, kept for the next call with the same arguments and weight files (``stamp``, from
    _weights_stamp), so a process that runs several online phases (seeds, tasks, a resumed run) loads and
    compiles the encoder once."""
    return load_frame_encoder(kind, path, dtype, **kw)


def frame_encoder_for(kind: str, trained_on: str | None, frame_dim: int, path: str | None = None,
                      dtype: str = "float32", where: str = "reward model") -> FrameEncoder:
    """The frame encoder ``kind`` ('state' | 'dinov2') that reproduces ``trained_on`` (an encoder name).

    Raises ValueError when ``kind`` cannot make embeddings like the ones ``where`` was trained on.
    """
    if kind == "state":
        m = _STATE_NAME.match(trained_on or "")
        if trained_on and not m:
            raise ValueError(f"frame_encoder='state', but the {where} was trained on {trained_on!r} frames; "
                             "use --online.frame-encoder dinov2 (or a reward model trained on state embeddings)")
        if m and m.group(1):
            fe = _frame_encoder("state", width=int(m.group(2)), mode="pad")
        elif m:
            fe = _frame_encoder("state", width=int(m.group(4)), mode="linear", seed=int(m.group(5)))
        else:
            fe = _frame_encoder("state", width=frame_dim, mode="pad")
    elif kind == "dinov2":
        if trained_on and trained_on.startswith("state-"):
            raise ValueError(f"frame_encoder='dinov2', but the {where} was trained on {trained_on!r} "
                             "(state) embeddings; use frame_encoder='state'")
        pos = "release" if (trained_on or "").endswith(HUB_POS_SUFFIX) else "transformers"  # as they were made
        fe = _frame_encoder("dinov2", path, dtype, _weights_stamp(path), pos_interpolation=pos)
    else:
        raise ValueError(f"frame_encoder: found {kind!r}, expected 'state' or 'dinov2'")
    if trained_on and fe.name != trained_on:
        raise ValueError(f"frame encoder {fe.name!r} does not match the {trained_on!r} embeddings the {where} "
                         "was trained on")
    if fe.dim != frame_dim:
        raise ValueError(f"frame encoder {fe.name!r} gives {fe.dim}-D embeddings; the {where} expects {frame_dim}")
    return fe


@functools.lru_cache(maxsize=4)
def _text_encoder(path: str | None):
    return load_text_encoder(path)


def instruction_embedding(task: str, instruction: str | None = None, text_encoder_path: str | None = None,
                          trained_on: str | None = None, store: str | None = None) -> tuple[str, np.ndarray]:
    """(instruction, (E,) float32 MiniLM embedding); default instruction = the task's canonical one.

    With ``store`` (a TrajectoryStore path) the embedding is read from its instruction table instead of
    running the text encoder; the store's recorded text encoder must be ``trained_on``.
    """
    if instruction is None:
        tasks = load_instructions()["tasks"]
        if task not in tasks:
            raise ValueError(f"task {task!r} has no shipped instruction; pass OnlineConfig.instruction")
        instruction = tasks[task]["canonical"]
    if store is not None:
        return instruction, _stored_instruction(store, instruction, trained_on)
    te = _text_encoder(text_encoder_path)
    if trained_on and te.name != trained_on:
        raise ValueError(f"text encoder {te.name!r} does not match the {trained_on!r} instruction embeddings "
                         "the reward model was trained on")
    return instruction, np.asarray(te([instruction])[0], np.float32)


def _stored_instruction(path: str, instruction: str, trained_on: str | None) -> np.ndarray:
    st = TrajectoryStore.load(path)
    name = st.metadata.get("text_encoder")
    if trained_on and name != trained_on:
        raise ValueError(f"{path}: instruction embeddings made by text encoder {name!r}; the reward model was "
                         f"trained on {trained_on!r}")
    rows = [i for i, t in enumerate(st.instruction_texts) if t == instruction]
    if not rows:
        raise ValueError(f"{path}: instruction_texts has no {instruction!r} (it holds {len(st.instruction_texts)} "
                         "instructions); encode it with the text encoder (instruction_store=None)")
    return np.asarray(st.instructions[rows[0]], np.float32)
