"""Open-X (RLDS) episodes from raw TFRecord shards into the raw episode store, TensorFlow-free.

An OXE shard (``<dataset>-<split>.tfrecord-NNNNN-of-MMMMM``) holds one ``tf.train.Example`` per
episode whose per-step features are flattened over time under ``steps/...``: e.g.
``steps/observation/image`` is a bytes list of L JPEGs, ``steps/action`` a float list of L*A values,
``steps/is_first`` / ``steps/is_last`` int64 lists of L flags. ``KEY_MAPS`` says where each dataset
of the paper's subset keeps its camera, instruction, action and proprio fields.

Conventions of the stored episode (shared with the LeRobot reader):
- An episode of L recorded steps has L observations; the store holds T+1 = k kept observations and
  T = k-1 actions. With all frames kept (k = L) the action of the last step is dropped (nothing
  follows it) and ``actions[t]`` is the action taken at observation t.
- With ``num_frames`` set, k = min(num_frames, L) observations are kept evenly (indices
  ``round(linspace(0, L-1, k))``, first and last always kept; the paper keeps 16 for OXE). Then
  ``actions[i]`` is the *recorded* action at kept observation i, not the (unrecorded) action that
  leads to kept observation i+1; only the frames matter for reward training.
- ``info["frame_indices"]`` lists the kept step indices, ``info["num_steps"]`` is L.
- ``success[i]`` is ``reward > 0`` at the kept step when the dataset has ``steps/reward``, else
  ``steps/is_terminal``, else False.
- ``task`` and ``instruction`` are both the (whitespace-normalised) language instruction: OXE has
  no task names, and the reward model's task table is per instruction.
"""

from __future__ import annotations

import dataclasses
import os
import re
from typing import Any, Callable, Iterator

import cv2
import numpy as np

from rewind_jax.data.episodes import Episode, EpisodeStore, EpisodeStoreError
from rewind_jax.data.tfrecord import TFRecordError, iter_records, parse_example

STEP_INSTRUCTION_KEYS = ("steps/language_instruction", "steps/observation/natural_language_instruction")


class RLDSError(ValueError):
    """An RLDS episode that cannot be read (missing field, bad shape, undecodable image)."""


class EpisodeSkipped(Exception):
    """An episode dropped on purpose (too short, no instruction); ``reason`` is a short tag."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


@dataclasses.dataclass(frozen=True)
class RLDSKeys:
    """Where one RLDS dataset keeps its per-step fields (flattened Example feature names).

    cameras: camera name -> bytes feature of encoded images, primary camera first.
    instruction: candidate string features, the first non-empty one wins.
    action / proprio: float features concatenated per step; ``(key, n)`` keeps the first n values
        of a step (e.g. BC-Z's 10-step future residuals).
    reward: per-step reward feature, used for the success flags when present.
    fps: control rate of the dataset in Hz (0 = unknown), recorded in ``info``.
    """

    cameras: dict[str, str]
    instruction: tuple[str, ...] = STEP_INSTRUCTION_KEYS
    action: tuple[str | tuple[str, int], ...] = ("steps/action",)
    proprio: tuple[str | tuple[str, int], ...] = ("steps/observation/state",)
    reward: str = "steps/reward"
    fps: float = 0.0


def _obs(*names: str) -> tuple[str, ...]:
    return tuple(f"steps/observation/{n}" for n in names)


def _act(*names: str) -> tuple[str, ...]:
    return tuple(f"steps/action/{n}" for n in names)


def _cams(*names: str) -> dict[str, str]:
    return {n: f"steps/observation/{n}" for n in names}


_NL = ("steps/observation/natural_language_instruction",)
_RT1_ACTION = _act("world_vector", "rotation_delta", "gripper_closedness_action")

# TFDS dataset names as published in the Open-X bucket; fps = control rate from the OXE dataset sheet.
KEY_MAPS: dict[str, RLDSKeys] = {
    # Bridge V2 as in the OXE bucket ("bridge") and as released by Berkeley ("bridge_dataset").
    "bridge": RLDSKeys(_cams("image"), _NL, _act("world_vector", "rotation_delta", "open_gripper"),
                       _obs("state"), fps=5),
    "bridge_dataset": RLDSKeys(_cams("image_0", "image_1", "image_2", "image_3"), fps=5),
    "fractal20220817_data": RLDSKeys(_cams("image"), _NL, _RT1_ACTION,
                                     _obs("base_pose_tool_reached", "gripper_closed"), fps=3),
    "bc_z": RLDSKeys(_cams("image"), _NL,
                     (("steps/action/future/xyz_residual", 3), ("steps/action/future/axis_angle_residual", 3),
                      ("steps/action/future/target_close", 1)),
                     _obs("present/xyz", "present/axis_angle", "present/sensed_close"), fps=10),
    "jaco_play": RLDSKeys(_cams("image", "image_wrist"), _NL, _act("world_vector", "gripper_closedness_action"),
                          _obs("end_effector_cartesian_pos"), fps=10),
    "berkeley_autolab_ur5": RLDSKeys(_cams("image", "hand_image"), _NL, _RT1_ACTION, _obs("robot_state"), fps=5),
    "berkeley_fanuc_manipulation": RLDSKeys(_cams("image", "wrist_image"), fps=10),
    "cmu_stretch": RLDSKeys(_cams("image"), fps=10),
    "stanford_hydra_dataset_converted_externally_to_rlds": RLDSKeys(_cams("image", "wrist_image"), fps=10),
    "ucsd_kitchen_dataset_converted_externally_to_rlds": RLDSKeys(_cams("image"), fps=2),
    "austin_buds_dataset_converted_externally_to_rlds": RLDSKeys(_cams("image", "wrist_image"), fps=20),
    "austin_sirius_dataset_converted_externally_to_rlds": RLDSKeys(_cams("image", "wrist_image"), fps=20),
    "droid": RLDSKeys(_cams("exterior_image_1_left", "exterior_image_2_left", "wrist_image_left"),
                      ("steps/language_instruction", "steps/language_instruction_2", "steps/language_instruction_3"),
                      ("steps/action",), _obs("cartesian_position", "gripper_position"), fps=15),
}

# The paper's OXE subset (appendix "Open-X Dataset"), by TFDS name.
PAPER_SUBSET = (
    "bridge", "bc_z", "fractal20220817_data", "jaco_play", "berkeley_autolab_ur5", "berkeley_fanuc_manipulation",
    "cmu_stretch", "stanford_hydra_dataset_converted_externally_to_rlds",
    "ucsd_kitchen_dataset_converted_externally_to_rlds", "austin_buds_dataset_converted_externally_to_rlds",
    "austin_sirius_dataset_converted_externally_to_rlds", "droid",
)


@dataclasses.dataclass
class ImportReport:
    """What an import did: episodes written, already present (resume), dropped by rule, failed.

    skipped: reason tag -> count of episodes dropped on purpose ("short", "no-instruction").
    errors: one named message per episode or file that could not be read (the rest still imported).
    unfinished: files that could not be read to their end (missing, truncated, broken framing).
    """

    written: int = 0
    existing: int = 0
    skipped: dict[str, int] = dataclasses.field(default_factory=dict)
    errors: list[str] = dataclasses.field(default_factory=list)
    unfinished: list[str] = dataclasses.field(default_factory=list)

    def skip(self, reason: str) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1

    def merge(self, other: "ImportReport") -> "ImportReport":
        self.written += other.written
        self.existing += other.existing
        for k, v in other.skipped.items():
            self.skipped[k] = self.skipped.get(k, 0) + v
        self.errors.extend(other.errors)
        self.unfinished.extend(other.unfinished)
        return self

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# -- shared episode conventions ------------------------------------------------------------------
def select_frames(length: int, num_frames: int | None) -> np.ndarray:
    """Step indices to keep, (k,) int64: all L when num_frames is None or >= L, else num_frames
    evenly spaced ``round(linspace(0, L-1, num_frames))`` (first and last included, no repeats)."""
    if length < 1:
        raise ValueError(f"select_frames: episode length must be >= 1, got {length}")
    if num_frames is None or num_frames >= length:
        return np.arange(length, dtype=np.int64)
    if num_frames < 2:
        raise ValueError(f"select_frames: num_frames must be >= 2 (first and last frame), got {num_frames}")
    return np.round(np.linspace(0, length - 1, num_frames)).astype(np.int64)


def assemble_episode(frames: dict[str, np.ndarray], actions: np.ndarray, proprio: np.ndarray,
                     success: np.ndarray, kept: np.ndarray, *, task: str, instruction: str,
                     info: dict[str, Any], outcome: str = "demo") -> Episode:
    """Build a stored Episode from full-length per-step arrays and the kept step indices.

    frames: camera -> (k, H, W, 3) uint8, already at the kept steps. actions: (L, A) recorded per
    step. proprio: (L, P). success: (L,) bool. kept: (k,) increasing step indices, k >= 2.
    Stores actions[kept[:-1]] (T = k-1), proprio[kept], success[kept].
    """
    kept = np.asarray(kept, np.int64)
    return Episode(
        frames=frames,
        actions=np.asarray(actions, np.float32)[kept[:-1]].reshape(len(kept) - 1, -1),
        proprio=np.asarray(proprio, np.float32)[kept].reshape(len(kept), -1),
        success=np.asarray(success, bool)[kept],
        task=task,
        instruction=instruction,
        outcome=outcome,
        info={**info, "frame_indices": kept.tolist(), "num_steps": int(len(actions)),
              "action_convention": "recorded action at each kept observation; last step's action dropped"},
    )


def decode_image(data: bytes, where: str, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """Decode JPEG/PNG bytes to (H, W, 3) uint8 RGB; ``image_size`` = (H, W) resizes (area filter)."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if img is None:
        raise RLDSError(f"{where}: not a decodable JPEG/PNG image ({len(data)} bytes)")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if image_size is not None and img.shape[:2] != tuple(image_size):
        img = cv2.resize(img, (image_size[1], image_size[0]), interpolation=cv2.INTER_AREA)
    return img


def normalize_instruction(text: str) -> str:
    """Strip and collapse whitespace (OXE strings often end in newlines or padding)."""
    return re.sub(r"\s+", " ", text.replace("\x00", " ")).strip()


# -- RLDS ----------------------------------------------------------------------------------------
def dataset_name_of(shard_path: str | os.PathLike) -> tuple[str, str]:
    """(dataset, split) from a TFDS shard file name ``<dataset>-<split>.tfrecord-NNNNN-of-MMMMM``."""
    base = os.path.basename(os.fspath(shard_path))
    m = re.match(r"^(?P<name>.+)-(?P<split>[A-Za-z0-9_\[\]:%]+)\.tfrecord", base)
    if not m:
        raise RLDSError(f"{shard_path}: not a TFDS shard name (expected <dataset>-<split>.tfrecord-NNNNN-of-MMMMM)")
    return m.group("name"), m.group("split")


def infer_keys(example: dict[str, Any]) -> RLDSKeys:
    """Key map for a dataset not in KEY_MAPS: every steps/observation/* bytes feature holding
    JPEG/PNG images is a camera; action = steps/action (or all steps/action/* floats); proprio =
    steps/observation/state when present."""
    cams = {}
    for k, v in sorted(example.items()):
        if k.startswith("steps/observation/") and isinstance(v, list) and v and v[0][:3] in (b"\xff\xd8\xff", b"\x89PN"):
            cams[k[len("steps/observation/"):]] = k
    if not cams:
        raise RLDSError(f"no steps/observation/* image feature found (features: {sorted(example)[:40]})")
    if "steps/action" in example:
        action: tuple = ("steps/action",)
    else:
        action = tuple(k for k in sorted(example) if k.startswith("steps/action/") and isinstance(example[k], np.ndarray))
    proprio = ("steps/observation/state",) if "steps/observation/state" in example else ()
    return RLDSKeys(cams, STEP_INSTRUCTION_KEYS, action, proprio)


def keys_for(dataset: str) -> RLDSKeys | None:
    """The key map of a known dataset name, else None (then ``infer_keys`` is used per shard)."""
    return KEY_MAPS.get(dataset)


def _per_step(ex: dict, spec: str | tuple[str, int], length: int, where: str) -> np.ndarray:
    key, take = (spec, None) if isinstance(spec, str) else spec
    if key not in ex:
        have = sorted(k for k in ex if k.startswith("steps/"))
        raise RLDSError(f"{where}: missing feature {key!r} (has {have})")
    v = ex[key]
    if isinstance(v, list):
        raise RLDSError(f"{where}/{key}: expected numbers, found a bytes list")
    if v.size % length:
        raise RLDSError(f"{where}/{key}: {v.size} values do not split into {length} steps")
    arr = v.reshape(length, -1).astype(np.float32)
    return arr[:, :take] if take is not None else arr


def _concat(ex: dict, specs: tuple, length: int, where: str) -> np.ndarray:
    if not specs:
        return np.zeros((length, 0), np.float32)
    return np.concatenate([_per_step(ex, s, length, where) for s in specs], axis=1)


def _flags(ex: dict, key: str, length: int) -> np.ndarray | None:
    v = ex.get(key)
    if v is None or isinstance(v, list) or v.size != length:
        return None
    return v.astype(bool)


def _num_steps(ex: dict, keys: RLDSKeys, where: str) -> int:
    for k in ("steps/is_first", "steps/is_last"):
        v = ex.get(k)
        if isinstance(v, np.ndarray) and v.size:
            return int(v.size)
    cam_key = next(iter(keys.cameras.values()))
    if isinstance(ex.get(cam_key), list):
        return len(ex[cam_key])
    raise RLDSError(f"{where}: cannot tell the number of steps (no steps/is_first and no {cam_key!r})")


def _segments(ex: dict, length: int) -> list[tuple[int, int]]:
    """Episode boundaries [start, end) within one Example: split at is_first (RLDS stores one
    episode per Example, but a merged record would carry several is_first flags)."""
    first = _flags(ex, "steps/is_first", length)
    if first is None or not first.any():
        return [(0, length)]
    starts = np.flatnonzero(first).tolist()
    if starts[0] != 0:
        starts = [0] + starts
    return list(zip(starts, starts[1:] + [length]))


def episodes_from_example(ex: dict[str, Any], *, dataset: str, keys: RLDSKeys | None = None,
                          cameras: list[str] | str | None = None, num_frames: int | None = 16,
                          min_steps: int = 5, image_size: tuple[int, int] | None = None,
                          where: str = "example", info: dict[str, Any] | None = None
                          ) -> Iterator[tuple[int, Episode | EpisodeSkipped]]:
    """Yield (segment index, Episode or EpisodeSkipped) for each episode of one parsed RLDS Example.

    cameras: names from the key map to keep, "all", or None for the primary camera. Episodes shorter
    than ``min_steps`` steps or with an empty instruction are yielded as EpisodeSkipped.
    Raises RLDSError when a field is missing or malformed.
    """
    keys = keys or KEY_MAPS.get(dataset) or infer_keys(ex)
    if cameras == "all":
        cams = list(keys.cameras)
    else:
        cams = list(cameras) if cameras is not None else [next(iter(keys.cameras))]
    for c in cams:
        if c not in keys.cameras:
            raise RLDSError(f"{where}: camera {c!r} is not in the key map of {dataset!r} (has {list(keys.cameras)})")
        if keys.cameras[c] not in ex:
            raise RLDSError(f"{where}: missing image feature {keys.cameras[c]!r} for camera {c!r}")
    length = _num_steps(ex, keys, where)
    for c in cams:
        n = len(ex[keys.cameras[c]])
        if n != length:
            raise RLDSError(f"{where}/{keys.cameras[c]}: {n} images for {length} steps")
    actions = _concat(ex, keys.action, length, where)
    proprio = _concat(ex, keys.proprio, length, where)
    reward = ex.get(keys.reward)
    if isinstance(reward, np.ndarray) and reward.size == length:
        success = reward > 0
    else:
        term = _flags(ex, "steps/is_terminal", length)
        success = term if term is not None else np.zeros(length, bool)
    instr_lists = [ex[k] for k in keys.instruction if isinstance(ex.get(k), list)]
    for j, (s, e) in enumerate(_segments(ex, length)):
        text = ""
        for lst in instr_lists:
            for b in lst[s:e]:
                text = normalize_instruction(b.decode("utf-8", "replace"))
                if text:
                    break
            if text:
                break
        if e - s < min_steps:
            yield j, EpisodeSkipped("short", f"{where}: {e - s} steps < {min_steps}")
            continue
        if not text:
            yield j, EpisodeSkipped("no-instruction", f"{where}: no instruction in {list(keys.instruction)}")
            continue
        kept = select_frames(e - s, num_frames)
        frames = {c: np.stack([decode_image(ex[keys.cameras[c]][s + int(t)], f"{where}/{keys.cameras[c]}[{s + int(t)}]",
                                            image_size) for t in kept]) for c in cams}
        ep_info = {"source": "rlds", "dataset": dataset, "fps": keys.fps, "segment": j, **(info or {})}
        yield j, assemble_episode(frames, actions[s:e], proprio[s:e], success[s:e], kept,
                                  task=text, instruction=text, info=ep_info)


def episode_key(dataset: str, shard_path: str | os.PathLike, record: int, segment: int = 0) -> str:
    """Stable store key ``<dataset>/<shard file>/<record>`` (``-<segment>`` after a merged record's first)."""
    base = f"{dataset}/{os.path.basename(os.fspath(shard_path))}/{record:06d}"
    return base if segment == 0 else f"{base}-{segment}"


def iter_shard(path: str | os.PathLike, *, dataset: str | None = None, keys: RLDSKeys | None = None,
               cameras: list[str] | str | None = None, num_frames: int | None = 16, min_steps: int = 5,
               image_size: tuple[int, int] | None = None, skip_key: Callable[[str], bool] | None = None,
               report: ImportReport | None = None) -> Iterator[tuple[str, Episode]]:
    """Stream (key, Episode) from one RLDS TFRecord shard, one record in memory at a time.

    Records whose first key satisfies ``skip_key`` (e.g. already in the output store) are not
    decoded and count as ``existing``. Corrupt records, unreadable episodes and a corrupt or
    truncated file tail are recorded in ``report.errors`` (named by file and byte offset) and the
    rest of the shard is still read; dropped episodes are counted in ``report.skipped``.
    """
    path = os.fspath(path)
    report = report if report is not None else ImportReport()
    if dataset is None:
        dataset = dataset_name_of(path)[0]
    try:
        split = dataset_name_of(path)[1]
    except RLDSError:
        split = ""
    keys = keys or KEY_MAPS.get(dataset)
    if keys is not None and cameras != "all":
        for c in cameras or []:
            if c not in keys.cameras:  # a config mistake, not a bad episode: fail before reading
                raise RLDSError(f"{path}: camera {c!r} is not in the key map of {dataset!r} (has {list(keys.cameras)})")
    n_corrupt = 0

    def on_corrupt(err: TFRecordError) -> None:
        nonlocal n_corrupt
        n_corrupt += 1  # corrupt records keep their index, so later keys stay stable
        report.errors.append(str(err))

    try:
        for i, (offset, payload) in enumerate(iter_records(path, on_corrupt=on_corrupt)):
            record = i + n_corrupt
            key0 = episode_key(dataset, path, record)
            if skip_key is not None and skip_key(key0):
                report.existing += 1
                continue
            where = f"{path}@{offset}"
            try:
                ex = parse_example(payload, where)
                rec_keys = keys or infer_keys(ex)
                for seg, ep in episodes_from_example(
                        ex, dataset=dataset, keys=rec_keys, cameras=cameras, num_frames=num_frames,
                        min_steps=min_steps, image_size=image_size, where=where,
                        info={"shard": os.path.basename(path), "record": record, "split": split}):
                    if isinstance(ep, EpisodeSkipped):
                        report.skip(ep.reason)
                        continue
                    key = episode_key(dataset, path, record, seg)
                    if seg and skip_key is not None and skip_key(key):
                        report.existing += 1
                        continue
                    yield key, ep
            except (RLDSError, TFRecordError) as err:
                report.errors.append(str(err))
    except (TFRecordError, OSError) as err:
        report.errors.append(f"{path}: {err}" if isinstance(err, OSError) else str(err))
        report.unfinished.append(path)


def import_shard(path: str | os.PathLike, out_path: str | os.PathLike, *, dataset: str | None = None,
                 keys: RLDSKeys | None = None, cameras: list[str] | str | None = None, num_frames: int | None = 16,
                 min_steps: int = 5, image_size: tuple[int, int] | None = None,
                 compression: str | None = "gzip") -> ImportReport:
    """Import one RLDS shard into the episode store at ``out_path`` (created or resumed).

    Episodes whose key is already in the store are skipped, so an interrupted import resumes.
    On a clean pass the store's metadata gets ``complete: true``; a shard with a file-level error
    stays incomplete so the next run retries it (existing episodes are still skipped).
    """
    path = os.fspath(path)
    dataset = dataset or dataset_name_of(path)[0]
    report = ImportReport()
    meta = {"source": "rlds", "dataset": dataset, "shard": os.path.basename(path), "num_frames": num_frames,
            "cameras": cameras, "min_steps": min_steps, "image_size": image_size}
    os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
    with EpisodeStore(out_path, "a", metadata={**meta, "complete": False}) as store:
        for key, ep in iter_shard(path, dataset=dataset, keys=keys, cameras=cameras, num_frames=num_frames,
                                  min_steps=min_steps, image_size=image_size, skip_key=store.__contains__,
                                  report=report):
            try:
                store.append(key, ep, compression=compression)
                report.written += 1
            except EpisodeStoreError as e:  # an episode that fails validation; the rest still imports
                report.errors.append(f"{key}: {e}")
    if not report.unfinished:
        EpisodeStore(out_path, "a", metadata={"complete": True}).close()
    return report
