"""Export a trained reward model as a portable folder (Hugging Face layout) or as the release's ``.pth``.

    python -m rewind_jax.export --ckpt runs/r1 [--which best] --out models/rewind-mw
    python -m rewind_jax.export --ckpt runs/r1 --format release --out models/rewind-mw.pth

``--format hf`` (default) writes ``config.json`` + ``model.safetensors`` (+ ``instructions.safetensors``)
+ a generated ``README.md`` model card; the layout is documented in rewind_jax/reward/model_folder.py, and
``RewardModel.from_pretrained`` reads it back with the same rewards as the run folder, bit for bit.
The folder is written beside ``--out`` under a temporary name and renamed into place when complete, so
a killed export leaves no half folder.

``--format release`` writes the dict the original PyTorch release saves (``args`` an
``argparse.Namespace`` with ``max_length`` etc., ``model_state_dict`` with its names and (out, in)
Linear weights, ``epoch``), the inverse of rewind_jax/data/release.py's importer. The release's own
loader builds the paper architecture (768 -> 512, 8 heads, 4 layers, 384-D text), so only a model of
those sizes loads there; any size loads into a module built to the same layout. ``torch.load`` with
``weights_only=True`` needs ``argparse.Namespace`` allow-listed (``torch.serialization.safe_globals``).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import sys
import tempfile
import time
from importlib.metadata import version
from typing import Sequence

import numpy as np
from safetensors.numpy import save_file

from rewind_jax.checkpoint import config_to_json
from rewind_jax.files import default_mode, write_atomic
from rewind_jax.reward.handle import RewardModel
from rewind_jax.reward.model_folder import (CARD_FILE, CONFIG_FILE, FORMAT, FORMAT_VERSION, INSTRUCTIONS_FILE,
                                            WEIGHTS_FILE, WEIGHTS_FORMAT, ModelFolderError, flatten_params, sha256_file)
from rewind_jax.reward.release_weights import export_release_state_dict


def _version() -> str:
    try:
        return version("rewind-jax")
    except Exception:  # noqa: BLE001 - not installed as a distribution
        return "unknown"


def run_metrics(run_dir: str | None) -> dict | None:
    """Headline numbers of ``<run>/eval/metrics.json`` (eval.py reward), per split, or None."""
    if not run_dir:
        return None
    path = os.path.join(run_dir, "eval", "metrics.json")
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            m = json.load(f)
    except (OSError, json.JSONDecodeError):
        return None

    def pick(d, *keys):
        for k in keys:
            d = d.get(k) if isinstance(d, dict) else None
        return d if isinstance(d, (int, float)) else None

    out = {}
    for split, s in (m.get("splits") or {}).items():
        vals = {
            "demo_alignment_pearson": pick(s, "demo_alignment", "pearson"),
            "demo_alignment_spearman": pick(s, "demo_alignment", "spearman"),
            "rollout_order_spearman": pick(s, "rollout_ranking", "order_spearman"),
            "rollout_reward_diff": pick(s, "rollout_ranking", "reward_diff"),
            "input_robustness_mean_spearman": pick(s, "input_robustness", "mean_spearman"),
            "input_robustness_variance": pick(s, "input_robustness", "variance"),
            "confusion_margin": pick(s, "confusion", "summary", "margin"),
            "confusion_video_to_instruction_accuracy": pick(s, "confusion", "summary", "video_to_instruction_accuracy"),
            "num_tasks": pick(s, "confusion", "summary", "n_tasks"),
        }
        out[split] = {k: v for k, v in vals.items() if v is not None}
    return {"file": os.path.abspath(path), "data": m.get("data"), "splits": out} if out else None


def folder_config(model: RewardModel, *, command: str | None = None, metrics: dict | None = None) -> dict:
    """The config.json of a model folder for ``model`` (weights fields filled in by the writer)."""
    training = dict(model.info.get("training") or {})
    src = model.info.get("source") or {}
    if src.get("kind") == "run":
        training.update(run_dir=src.get("run_dir"), checkpoint=src.get("which"), step=src.get("step"))
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model_type": "rewind-reward",
        "model": config_to_json(model.config),
        "num_frames": model.num_frames,
        "frame_encoder": _jsonable(model.frame_encoder),
        "text_encoder": _jsonable(model.text_encoder),
        "instructions": {"tasks": {t: list(v) for t, v in model.instructions.items()},
                         "embeddings_file": INSTRUCTIONS_FILE if model.instruction_embeddings else None},
        "weights": {"file": WEIGHTS_FILE, "dtype": "float32", "format": WEIGHTS_FORMAT,
                    "names": "tensor 'a.b.c' = Flax params[a][b][c]; Dense kernels are (in, out)",
                    "num_parameters": int(sum(int(np.prod(v.shape)) for v in flatten_params(model.params).values()))},
        "training": _jsonable(training),
        "metrics": metrics if metrics is not None else model.info.get("metrics"),
        "created_by": {"command": command, "rewind_jax": _version(), "time": time.strftime("%Y-%m-%dT%H:%M:%SZ",
                                                                                            time.gmtime())},
    }


def _jsonable(x):
    return json.loads(json.dumps(x, default=lambda o: o.item() if isinstance(o, np.generic) else str(o)))


def model_card(conf: dict, tensor_names: dict[str, tuple[int, ...]]) -> str:
    """README.md of a model folder: what it is, its data, metrics, how to use it, how it was made."""
    m, fe, te = conf["model"], conf["frame_encoder"], conf["text_encoder"]
    tr = conf.get("training") or {}
    data = tr.get("data") or {}
    tasks = conf["instructions"]["tasks"]
    lines = ["---", "library_name: rewind-jax", "license: mit",
             "tags: [reward-model, robotics, progress-reward, rewind, jax, flax]", "---", "",
             "# ReWiND reward model", "",
             "A language-conditioned progress reward model (ReWiND, CoRL 2025) trained with "
             "rewind-jax. Given an instruction embedding and up to "
             f"{conf['num_frames']} frame embeddings it predicts the task progress (0..1) at every frame; the reward "
             "of a prefix of a longer video is the output at its last frame after resampling it to "
             f"{conf['num_frames']} frames.", "",
             "## Model", "",
             f"- causal post-LN transformer: {m['num_layers']} layers, width {m['d_model']}, {m['num_heads']} heads, "
             f"feed-forward {m['ff_dim']}, progress head {m['head_dim']}, positional embedding `{m['pos_embedding']}`",
             f"- {conf['weights']['num_parameters']:,} float32 parameters",
             f"- frames per clip: {conf['num_frames']}",
             f"- frame encoder: `{fe.get('name')}` ({fe.get('dim')}-D)"
             + (f", kind `{fe.get('kind')}`" if fe.get("kind") else "")
             + (f" from `{fe.get('source')}`" if fe.get("source") else ""),
             f"- text encoder: `{te.get('name')}` ({te.get('dim')}-D)"
             + (f" from `{te.get('source')}`" if te.get('source') else ""), "",
             "## Training data", ""]
    if data:
        for k in ("store", "source", "num_trajectories", "num_tasks", "num_frames", "camera"):
            if data.get(k) is not None:
                lines.append(f"- {k.replace('_', ' ')}: `{data[k]}`")
    else:
        lines.append("- not recorded")
    if tr:
        lines += ["", f"Checkpoint: `{tr.get('checkpoint')}` at step {tr.get('step')} of {tr.get('steps')}"
                  + (f" ({tr.get('best_metric')} = {tr['best_value']:.4f})" if tr.get("best_value") is not None else "")
                  + "."]
    lines += ["", f"Instruction set ({len(tasks)} tasks, {sum(len(v) for v in tasks.values())} instructions; the "
              "first of each task is its canonical one):", ""]
    for t, v in list(tasks.items())[:50]:
        lines.append(f"- `{t}`: " + "; ".join(f'"{s}"' for s in v[:3]) + (" ..." if len(v) > 3 else ""))
    if len(tasks) > 50:
        lines.append(f"- ... {len(tasks) - 50} more in config.json")
    lines += ["", "## Metrics", ""]
    met = conf.get("metrics")
    if met and met.get("splits"):
        names = sorted({k for s in met["splits"].values() for k in s})
        splits = list(met["splits"])
        lines.append("| metric | " + " | ".join(splits) + " |")
        lines.append("|---|" + "---|" * len(splits))
        for n in names:
            vals = [met["splits"][s].get(n) for s in splits]
            lines.append(f"| {n} | " + " | ".join("-" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)
                                                  for v in vals) + " |")
        lines += ["", f"From `eval.py reward` ({met.get('file')})."]
    else:
        lines.append("No evaluation was found in the run folder (`eval.py reward --ckpt RUN` writes one).")
    lines += ["", "## Use", "", "```python",
              "from rewind_jax.reward.handle import RewardModel",
              "rm = RewardModel.from_pretrained('PATH_OR_HUB_ID')",
              "rewards = rm.prefix_rewards(frame_emb[None], [len(frame_emb)], text_emb[None])[0]",
              "```", "",
              "```", "python -m rewind_jax.serve --model PATH      # HTTP reward server",
              "python -m rewind_jax.annotate --lerobot DATASET --model PATH --instruction \"...\"", "```", "",
              "## Files", "",
              f"- `{CONFIG_FILE}`: format `{FORMAT}` v{FORMAT_VERSION}, the model config, encoders, instruction set",
              f"- `{WEIGHTS_FILE}`: float32; tensor `a.b.c` is the Flax parameter `params[a][b][c]` (Dense kernels "
              "(in, out)); metadata `format` = `" + WEIGHTS_FORMAT + "`. Tensors:", ""]
    lines += [f"  - `{k}` {list(v)}" for k, v in tensor_names.items()]
    if conf["instructions"].get("embeddings_file"):
        lines += ["", f"- `{INSTRUCTIONS_FILE}`: tensor `<task>` = its training instructions' embeddings "
                  f"(n, {te.get('dim')}), in the order of config.json"]
    made = conf.get("created_by") or {}
    lines += ["", "## Provenance", "", f"Made by `{made.get('command')}` (rewind-jax {made.get('rewind_jax')}, "
              f"{made.get('time')})."]
    if tr.get("run_dir"):
        lines.append(f"Source run folder: `{tr['run_dir']}`.")
    return "\n".join(lines) + "\n"


def write_model_folder(model: RewardModel, out: str, *, command: str | None = None, metrics: dict | None = None,
                       overwrite: bool = False) -> str:
    """Write ``model`` as a model folder at ``out`` atomically (a sibling temp folder renamed into place)."""
    out = os.path.abspath(out)
    if os.path.exists(out) and (not os.path.isdir(out) or os.listdir(out)) and not overwrite:
        raise ModelFolderError(f"{out}: already exists (pass --overwrite to replace it)")
    parent = os.path.dirname(out)
    os.makedirs(parent, exist_ok=True)
    conf = folder_config(model, command=command, metrics=metrics)
    flat = flatten_params(model.params)
    tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(out)}.tmp-", dir=parent)
    try:
        os.chmod(tmp, default_mode(directory=True))  # a folder as mkdir makes it, not mkdtemp's private 0o700
        wpath = os.path.join(tmp, WEIGHTS_FILE)
        save_file(flat, wpath, metadata={"format": WEIGHTS_FORMAT, "format_version": str(FORMAT_VERSION)})
        conf["weights"]["sha256"] = sha256_file(wpath)
        if model.instruction_embeddings:
            save_file({t: np.ascontiguousarray(np.asarray(e, np.float32)) for t, e in model.instruction_embeddings.items()},
                      os.path.join(tmp, INSTRUCTIONS_FILE), metadata={"format": "rewind-jax-instructions"})
        with open(os.path.join(tmp, CONFIG_FILE), "w") as f:
            json.dump(conf, f, indent=2)
            f.write("\n")
        with open(os.path.join(tmp, CARD_FILE), "w") as f:
            f.write(model_card(conf, {k: tuple(v.shape) for k, v in flat.items()}))
        for name in os.listdir(tmp):  # safetensors writes its files 0o600
            os.chmod(os.path.join(tmp, name), default_mode())
        _swap_into_place(tmp, out)
    finally:
        if os.path.exists(tmp):
            shutil.rmtree(tmp, ignore_errors=True)
    return out


def _swap_into_place(tmp: str, out: str) -> None:
    if os.path.exists(out):
        old = tempfile.mkdtemp(prefix=f".{os.path.basename(out)}.old-", dir=os.path.dirname(out))
        os.rmdir(old)
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)


def release_checkpoint(model: RewardModel) -> dict:
    """The dict the release's train_reward.py saves, for this model."""
    import torch

    c = model.config
    if c.pos_embedding != "first":
        raise ModelFolderError(f"model.pos_embedding is {c.pos_embedding!r}: the release layout has only "
                               "'first_pos_embed' (pos_embedding='first')")
    sd = export_release_state_dict(model.params, c)
    src = model.info.get("source") or {}
    args = argparse.Namespace(max_length=c.num_frames, num_heads=c.num_heads, num_layers=c.num_layers,
                              hidden_dim=c.d_model, video_dim=c.frame_dim, text_dim=c.text_dim, ff_dim=c.ff_dim,
                              head_dim=c.head_dim, dropout=c.dropout,
                              # the release's reward wrapper (ReWiNDRewardModel._calculate_reward_batch) and its
                              # utils (compute_rewind_reward, generate_rewind_data) read this flag to pad or
                              # subsample a clip to max_length frames; rewind-jax's model reads clips that way
                              subsample_video=True,
                              frame_encoder=model.frame_encoder_name, text_encoder=model.text_encoder_name,
                              exported_by="rewind-jax", source=str(src.get("run_dir") or src.get("path")),
                              step=src.get("step"))
    return {"args": args, "model_state_dict": {k: torch.from_numpy(v) for k, v in sd.items()},
            "optimizer_state_dict": None, "scheduler_state_dict": None, "epoch": None}


def write_release(model: RewardModel, out: str, *, overwrite: bool = False) -> str:
    """Write the release-layout ``.pth`` atomically; ``out`` ending in .pth is the file, else a folder that
    gets ``reward_model.pth``."""
    import torch

    out = os.path.abspath(out)
    path = out if out.endswith(".pth") else os.path.join(out, "reward_model.pth")
    if os.path.exists(path) and not overwrite:
        raise ModelFolderError(f"{path}: already exists (pass --overwrite to replace it)")
    write_atomic(path, lambda tmp: torch.save(release_checkpoint(model), tmp))
    return path


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="python -m rewind_jax.export",
                                description="Export a reward run folder as a portable model folder or a release .pth.")
    p.add_argument("--ckpt", required=True, help="reward run folder (train.py --phase reward --out)")
    p.add_argument("--which", choices=["best", "last"], default="best",
                   help="checkpoint ('best' falls back to 'last' when the run kept none)")
    p.add_argument("--out", required=True, help="model folder to write (release: a .pth file or a folder)")
    p.add_argument("--format", choices=["hf", "release"], default="hf", help="hf: config.json + model.safetensors + "
                   "README.md; release: the original PyTorch release's .pth")
    p.add_argument("--data", default=None, help="TrajectoryStore describing the encoders and instruction set "
                   "(default: the run's data.train, when the file is still there)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    a = p.parse_args(argv)
    try:
        model = RewardModel.load(a.ckpt, a.which, data=a.data)
        if a.format == "release":
            path = write_release(model, a.out, overwrite=a.overwrite)
        else:
            cmd = "python -m rewind_jax.export " + shlex.join(argv)
            path = write_model_folder(model, a.out, command=cmd, metrics=run_metrics(a.ckpt), overwrite=a.overwrite)
    except (ModelFolderError, ValueError, FileNotFoundError, ImportError) as e:
        print(f"export: error: {e}", file=sys.stderr)
        return 2
    src = model.info["source"]
    print(f"export: {a.ckpt} ({src['which']} step {src['step']}) -> {path} ({a.format})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
