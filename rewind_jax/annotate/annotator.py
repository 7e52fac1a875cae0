"""Phase 1 of an annotation and the job itself: ``Annotator`` checks the inputs, computes every episode's
progress (one compiled call per episode, each result saved under <out>/.annotate/ as it is made, so a killed
run continues) and, through DatasetWriter (rewind_jax/annotate/dataset.py), writes the new dataset;
``annotate`` runs one."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pyarrow as pa

from rewind_jax.annotate.dataset import DatasetWriter
from rewind_jax.annotate.files import WORK_DIR, AnnotateError, _save_npy, _sha, _write_json
from rewind_jax.data import lerobot as lr
from rewind_jax.files import write_atomic
from rewind_jax.reward.handle import ModelFolderError, RewardModel


def episode_labels(progress: np.ndarray, success: bool, bonus: float) -> tuple[np.ndarray, np.ndarray]:
    """(observation.progress, next.reward) of one episode's L rows from its prefix progress (L,)."""
    p = np.asarray(progress, np.float32)
    r = np.concatenate([p[1:], p[-1:]]).astype(np.float32)
    if success:
        r[-1] += np.float32(bonus)
    return p, r


# -- the run -----------------------------------------------------------------------------------------
class Annotator(DatasetWriter):
    """One annotation job; ``run()`` does the work (and continues a killed one)."""

    def __init__(self, source: str, model: RewardModel | str, out: str | None = None, *,
                 instruction: str | None = None, instruction_embedding: np.ndarray | None = None,
                 instruction_from_task: bool = False, camera: str | None = None, state_key: str = "observation.state",
                 success_bonus: float = 0.0, frame_weights: str | None = None, text_weights: str | None = None,
                 overwrite: bool = False, progress: bool = True):
        self.root = os.path.abspath(lr.resolve_source(source))
        self.ds = lr.open_lerobot(self.root)
        self.version = self.ds.version
        if not (self.version.startswith("v2.1") or self.version.startswith("v3")):
            raise AnnotateError(f"{self.root}/meta/info.json: codebase_version {self.version!r}; annotate writes v2.1 "
                                "and v3.0 datasets (convert a v2.0 dataset with LeRobot first)")
        self.model_src = model if isinstance(model, str) else None
        self.model = RewardModel.from_pretrained(model) if isinstance(model, str) else model
        self.out = os.path.abspath(out or self.root.rstrip(os.sep) + "_rewind")
        real_in, real_out = os.path.realpath(self.root), os.path.realpath(self.out)
        if real_out == real_in or real_out.startswith(real_in + os.sep) or real_in.startswith(real_out + os.sep):
            raise AnnotateError(f"--out {self.out}: must be outside the input dataset {self.root} (the input is never "
                                "written)")
        self.success_bonus = float(success_bonus)
        self.progress = progress
        self.overwrite = overwrite
        self._frame_weights, self._text_weights = frame_weights, text_weights
        self._fe = self._te = None
        fe = self.model.frame_encoder
        if fe.get("kind") == "state":
            if state_key not in self.ds.features:
                raise AnnotateError(f"{self.root}/meta/info.json: no feature {state_key!r}; the model reads states "
                                    f"({fe.get('name')!r}), pass --state-key")
            want = int((fe.get("preprocessing") or {}).get("state_dim") or 0)
            shape = list(self.ds.features[state_key].get("shape") or [])
            if want and shape and int(np.prod(shape)) != want:
                raise AnnotateError(f"{self.root}/meta/info.json: feature {state_key!r} has shape {shape}, but the "
                                    f"model's frame encoder {fe.get('name')!r} takes {want}-D states")
            self.input_key, self.input_kind = state_key, "state"
        else:
            cams = self.ds.camera_keys
            if camera is None:
                if len(cams) != 1:
                    raise AnnotateError(f"{self.root}: {len(cams)} cameras {[lr.camera_name(c) for c in cams]}; choose "
                                        "one with --camera")
                camera = cams[0]
            self.input_key, self.input_kind = lr._resolve_cameras(self.ds, [camera])[0], "frames"
        given = sum(x is not None for x in (instruction, instruction_embedding)) + bool(instruction_from_task)
        if given != 1:
            raise AnnotateError("give exactly one of --instruction, --instruction-embedding or --instruction-from-task")
        self.instruction, self.instruction_from_task = instruction, instruction_from_task
        self._fixed_text = None
        if instruction_embedding is not None:
            e = np.asarray(instruction_embedding, np.float32).reshape(-1)
            if e.shape != (self.model.text_dim,) or not np.all(np.isfinite(e)):
                raise AnnotateError(f"--instruction-embedding: expected {self.model.text_dim} finite values, got shape "
                                    f"{np.asarray(instruction_embedding).shape}")
            self._fixed_text = e
        self._text_cache: dict[str, np.ndarray] = {}
        self.work = os.path.join(self.out, WORK_DIR)
        self.report = {"computed": 0, "reused": 0, "episodes": len(self.ds.episodes)}

    # -- inputs ----------------------------------------------------------------------------------
    def text_embedding(self, text: str) -> np.ndarray:
        if text not in self._text_cache:
            e = self.model.instruction_embedding(text)
            if e is None:
                if self._te is None:
                    try:
                        self._te = self.model.build_text_encoder(self._text_weights)
                    except (ModelFolderError, ValueError, OSError) as err:
                        raise AnnotateError(f"instruction {text!r} is not in the model's instruction set and the text "
                                            f"encoder is not available ({err}); pass --instruction-embedding") from err
                e = np.asarray(self._te([text]), np.float32)[0]
            self._text_cache[text] = e
        return self._text_cache[text]

    def episode_text(self, index: int) -> tuple[str | None, np.ndarray]:
        if self._fixed_text is not None:
            return None, self._fixed_text
        if self.instruction_from_task:
            ep = self.ds.episodes[index]
            text = ep.tasks[0] if ep.tasks else None
            if not text:
                raise AnnotateError(f"{self.root}: episode {index} has no task string (--instruction-from-task)")
            return text, self.text_embedding(text)
        return self.instruction, self.text_embedding(self.instruction)

    def frame_encoder(self):
        if self._fe is None:
            self._fe = self.model.build_frame_encoder(self._frame_weights)
        return self._fe

    def episode_embeddings(self, index: int, table: pa.Table) -> np.ndarray:
        if self.input_kind == "state":
            x = lr.episode_column(self.ds, index, self.input_key, table)
        else:
            x = lr.episode_frames(self.ds, index, self.input_key, table)
        return np.asarray(self.frame_encoder()(x), np.float32)

    # -- bookkeeping -----------------------------------------------------------------------------
    def manifest(self) -> dict:
        m = self.model
        return {"input": self.root, "version": self.version, "input_key": self.input_key,
                "model": {"frame_encoder": m.frame_encoder_name, "text_encoder": m.text_encoder_name,
                          "source": (m.info.get("source") or {}).get("path") or self.model_src,
                          "weights_sha256": _sha(b"".join(np.asarray(v).tobytes() for v in
                                                          _leaves(m.params)))},
                "instruction": "from-task" if self.instruction_from_task else self.instruction,
                "instruction_embedding_sha256": None if self._fixed_text is None else _sha(self._fixed_text.tobytes())}

    def _episode_path(self, index: int) -> str:
        return os.path.join(self.work, "episodes", f"episode_{index:06d}.npy")

    def _prepare_output(self) -> None:
        done_info = os.path.join(self.out, "meta", "info.json")
        mpath = os.path.join(self.work, "manifest.json")
        if os.path.exists(self.out) and not os.path.isdir(self.out):
            raise AnnotateError(f"--out {self.out}: exists and is not a folder")
        if os.path.isdir(self.out) and os.listdir(self.out):
            if self.overwrite:
                shutil.rmtree(self.out)
            elif os.path.exists(mpath):
                with open(mpath) as f:
                    old = json.load(f)
                new = self.manifest()
                diffs = [k for k in new if old.get(k) != new[k]]
                if diffs:
                    raise AnnotateError(f"{mpath}: this unfinished annotation was started with other {diffs} "
                                        f"({ {k: old.get(k) for k in diffs} }); rerun it as it was, or pass --overwrite")
                return
            elif os.path.exists(done_info):
                raise AnnotateError(f"--out {self.out}: already an annotated dataset (pass --overwrite to redo it)")
            else:
                raise AnnotateError(f"--out {self.out}: exists and is not empty (pass --overwrite to replace it)")
        os.makedirs(os.path.join(self.work, "episodes"), exist_ok=True)
        _write_json(mpath, self.manifest())

    # -- phase 1: progress of every episode ---------------------------------------------------------
    def compute(self, stop_after: int | None = None) -> None:
        todo = sorted(self.ds.episodes)
        bar = None
        if self.progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(todo), unit="episode", desc=f"annotate {os.path.basename(self.root)}")
        for n, i in enumerate(todo):
            path = self._episode_path(i)
            if os.path.exists(path):
                self.report["reused"] += 1
            else:
                if stop_after is not None and self.report["computed"] >= stop_after:
                    raise KeyboardInterrupt(f"stopped after {stop_after} episodes (stop_after)")
                table = lr.episode_table(self.ds, i)
                emb = self.episode_embeddings(i, table)
                _, text = self.episode_text(i)
                prog = self.model.progress(emb, text)
                write_atomic(path, lambda tmp, p=prog: _save_npy(tmp, p))
                self.report["computed"] += 1
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()

    def load_episode(self, index: int, length: int) -> tuple[np.ndarray, np.ndarray, bool]:
        prog = np.load(self._episode_path(index))
        if prog.shape != (length,):
            raise AnnotateError(f"{self._episode_path(index)}: {prog.shape} values for an episode of {length} rows "
                                "(the input changed since the run started? pass --overwrite)")
        return prog, *self._labels(index, prog)

    def _labels(self, index: int, prog: np.ndarray):
        success = self._success(index)
        p, r = episode_labels(prog, success, self.success_bonus)
        return r, success

    def _success(self, index: int) -> bool:
        t = lr.episode_table(self.ds, index)
        if "next.success" not in t.column_names:
            return True
        return bool(lr.episode_column(self.ds, index, "next.success", t)[-1, 0] > 0)

    def run(self, stop_after: int | None = None) -> dict:
        self._prepare_output()
        self.compute(stop_after)
        self.assemble()
        return {**self.report, "out": self.out, "version": self.version}


def _leaves(tree):
    import jax

    return jax.tree_util.tree_leaves(tree)


def annotate(source: str, model: RewardModel | str, out: str | None = None, *, stop_after: int | None = None,
             **kw) -> dict:
    """Annotate a LeRobot dataset (see the module docstring); returns a report (computed / reused
    episodes, the output folder). ``stop_after`` interrupts after that many newly computed episodes
    (tests of resuming)."""
    return Annotator(source, model, out, **kw).run(stop_after)
