"""Build an Open-X (OXE) episode store from raw RLDS shards, shard by shard, in parallel, resumable.

    python -m rewind_jax.data.oxe --source /data/oxe/fractal20220817_data/0.1.0 /data/oxe/droid \\
        --out data/oxe --workers 8

Every input shard ``<dataset>-<split>.tfrecord-NNNNN-of-MMMMM`` becomes one episode store
``<out>/<dataset>/<shard file>.h5`` (``rewind_jax.data.episodes`` format) holding its episodes
downsampled to ``--num-frames`` observations (16, as in the paper; see ``rlds`` for what the stored
actions mean then). A worker holds one decoded episode at a time, so memory is bounded whatever the
set's size. ``<out>/manifest.json`` lists every shard store with its counts and errors; the encode
step reads the complete stores from it (``oxe_stores``).

Resuming: a shard store marked complete with the same settings is skipped; an incomplete one is
reopened and only episodes whose key is missing are decoded. Re-running with different settings
into the same ``--out`` is refused (the stores would mix frame counts).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from typing import Any, Sequence

from rewind_jax.data.episodes import EpisodeStore
from rewind_jax.data.rlds import KEY_MAPS, PAPER_SUBSET, ImportReport, RLDSError, dataset_name_of, import_shard

MANIFEST = "manifest.json"
_SETTINGS = ("num_frames", "cameras", "min_steps", "image_size")


class OXEError(ValueError):
    """Bad sources or an output folder built with other settings; the message names the path."""


def find_shards(sources: Sequence[str | os.PathLike], datasets: Sequence[str] | None = None,
                splits: Sequence[str] | None = None) -> list[tuple[str, str, str]]:
    """(path, dataset, split) of every TFDS shard under the source folders (searched recursively),
    sorted; ``datasets`` / ``splits`` keep only those names."""
    found = []
    for src in sources:
        src = os.fspath(src)
        if not os.path.exists(src):
            raise OXEError(f"{src}: source folder not found")
        walk = [(os.path.dirname(src), [], [os.path.basename(src)])] if os.path.isfile(src) else os.walk(src)
        for root, _, files in walk:
            for name in files:
                if ".tfrecord" not in name:
                    continue
                try:
                    ds, split = dataset_name_of(name)
                except RLDSError:
                    continue
                if (datasets and ds not in datasets) or (splits and split not in splits):
                    continue
                found.append((os.path.join(root, name), ds, split))
    return sorted(set(found))


def shard_store_path(out: str | os.PathLike, dataset: str, shard: str) -> str:
    """Where the episode store of one input shard goes: ``<out>/<dataset>/<shard file>.h5``."""
    return os.path.join(os.fspath(out), dataset, os.path.basename(shard) + ".h5")


def _settings_of(store_path: str) -> tuple[dict, bool] | None:
    if not os.path.exists(store_path):
        return None
    with EpisodeStore(store_path) as st:
        meta = st.metadata
    return {k: meta.get(k) for k in _SETTINGS}, bool(meta.get("complete"))


def _norm(settings: dict) -> dict:
    return json.loads(json.dumps(settings))  # tuples -> lists, as stored in the file's JSON metadata


def _run_shard(job: dict) -> dict:
    t0 = time.time()
    try:
        rep = import_shard(job["path"], job["store"], dataset=job["dataset"], cameras=job["cameras"],
                           num_frames=job["num_frames"], min_steps=job["min_steps"], image_size=job["image_size"])
    except Exception as err:  # one broken shard must not stop the others; reported in the manifest
        rep = ImportReport(errors=[f"{job['path']}: {type(err).__name__}: {err}"], unfinished=[job["path"]])
    return {**job, "report": rep.to_json(), "complete": not rep.unfinished, "seconds": round(time.time() - t0, 2)}


def build_oxe(sources: Sequence[str | os.PathLike], out: str | os.PathLike, *, datasets: Sequence[str] | None = None,
              splits: Sequence[str] | None = None, cameras: list[str] | str | None = None, num_frames: int | None = 16,
              min_steps: int = 5, image_size: tuple[int, int] | None = None, workers: int = 1,
              progress: bool = True) -> dict[str, Any]:
    """Import every shard under ``sources`` into per-shard episode stores under ``out``; returns the
    manifest (also written to ``<out>/manifest.json`` after each shard).

    cameras: None = each dataset's primary camera, "all", or a list of camera names.
    workers: processes (1 = in this process). image_size: (H, W) to resize frames, None keeps them.
    """
    out = os.fspath(out)
    shards = find_shards(sources, datasets, splits)
    if not shards:
        raise OXEError(f"no TFDS shards (<dataset>-<split>.tfrecord-*) under {[os.fspath(s) for s in sources]}"
                       + (f" for datasets {list(datasets)}" if datasets else ""))
    os.makedirs(out, exist_ok=True)
    settings = _norm({"num_frames": num_frames, "cameras": cameras, "min_steps": min_steps, "image_size": image_size})
    mpath = os.path.join(out, MANIFEST)
    manifest: dict[str, Any] = {"format": "rewind-oxe", "version": 1, "settings": settings, "shards": {}}
    if os.path.exists(mpath):
        with open(mpath) as f:
            old = json.load(f)
        if old.get("settings") != settings:
            raise OXEError(f"{mpath}: built with settings {old.get('settings')}, asked for {settings}; "
                           f"use another --out")
        manifest["shards"] = old.get("shards", {})
    jobs, done = [], 0
    for path, ds, split in shards:
        store = shard_store_path(out, ds, path)
        prev = _settings_of(store)
        if prev is not None:
            if _norm(prev[0]) != settings:
                raise OXEError(f"{store}: built with settings {prev[0]}, asked for {settings}; use another --out")
            if prev[1]:
                done += 1
                continue
        jobs.append({"path": path, "dataset": ds, "split": split, "store": store, **settings,
                     "image_size": tuple(image_size) if image_size else None})
    unknown = sorted({j["dataset"] for j in jobs if j["dataset"] not in KEY_MAPS})
    if unknown and progress:
        print(f"oxe: no key map for {unknown}; cameras and fields are inferred from the features", file=sys.stderr)

    def record(res: dict) -> None:
        rel = os.path.relpath(res["store"], out)
        manifest["shards"][rel] = {k: res[k] for k in ("path", "dataset", "split", "complete", "seconds")} | res["report"]
        tmp = mpath + ".tmp"
        with open(tmp, "w") as f:
            json.dump(manifest, f, indent=1, sort_keys=True)
        os.replace(tmp, mpath)  # a crash never leaves a half-written manifest

    bar = _progress(len(shards), done, progress)
    written = 0
    try:
        if workers <= 1 or len(jobs) <= 1:
            results = map(_run_shard, jobs)
            pool = None
        else:
            # spawn: children start clean (no inherited HDF5 handles or codec threads)
            pool = mp.get_context("spawn").Pool(min(workers, len(jobs)))
            results = pool.imap_unordered(_run_shard, jobs)
        for res in results:
            record(res)
            written += res["report"]["written"]
            if bar is not None:
                bar.update(1)
                bar.set_postfix(episodes=written, errors=sum(len(s["errors"]) for s in manifest["shards"].values()))
        if pool is not None:
            pool.close()
            pool.join()
    finally:
        if bar is not None:
            bar.close()
    manifest["totals"] = _totals(manifest)
    record_totals = manifest["totals"]
    with open(mpath, "w") as f:
        json.dump(manifest, f, indent=1, sort_keys=True)
    if progress:
        print(f"oxe: {record_totals['written']} episodes written, {record_totals['existing']} already present, "
              f"skipped {record_totals['skipped']}, {record_totals['errors']} errors "
              f"({record_totals['complete_shards']}/{record_totals['shards']} shards complete) -> {out}", file=sys.stderr)
    return manifest


def _totals(manifest: dict) -> dict[str, Any]:
    tot: dict[str, Any] = {"shards": len(manifest["shards"]), "complete_shards": 0, "written": 0, "existing": 0,
                           "skipped": {}, "errors": 0}
    for s in manifest["shards"].values():
        tot["complete_shards"] += bool(s["complete"])
        tot["written"] += s["written"]
        tot["existing"] += s["existing"]
        tot["errors"] += len(s["errors"])
        for k, v in s["skipped"].items():
            tot["skipped"][k] = tot["skipped"].get(k, 0) + v
    return tot


def _progress(total: int, initial: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, unit="shard", desc="oxe")


def oxe_stores(out: str | os.PathLike, complete_only: bool = True) -> list[str]:
    """Paths of the shard episode stores listed in ``<out>/manifest.json`` (for the encode step)."""
    mpath = os.path.join(os.fspath(out), MANIFEST)
    if not os.path.exists(mpath):
        raise OXEError(f"{mpath}: no OXE manifest (build one with python -m rewind_jax.data.oxe)")
    with open(mpath) as f:
        shards = json.load(f)["shards"]
    return sorted(os.path.join(os.fspath(out), rel) for rel, s in shards.items() if s["complete"] or not complete_only)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rewind_jax.data.oxe", description=__doc__.split("\n\n")[0],
                                epilog="exit status: 0 every shard complete; 1 some shards unreadable or incomplete "
                                       "(named in <out>/manifest.json; re-run to retry them); 2 bad arguments")
    p.add_argument("--source", nargs="+", required=True, help="folders (or shard files) holding TFDS RLDS shards")
    p.add_argument("--out", required=True, help="output folder: one episode store per shard + manifest.json")
    p.add_argument("--datasets", nargs="*", default=None,
                   help="TFDS dataset names to keep (default: all found); 'paper' = the paper's subset")
    p.add_argument("--splits", nargs="*", default=None, help="splits to keep, e.g. train (default: all)")
    p.add_argument("--cameras", nargs="*", default=None,
                   help="camera names to keep, or 'all' (default: each dataset's primary camera)")
    p.add_argument("--num-frames", type=int, default=16,
                   help="observations kept per episode, evenly spaced; 0 keeps all (default 16, as the paper)")
    p.add_argument("--min-steps", type=int, default=5, help="drop episodes with fewer steps (default 5, as the paper)")
    p.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help="resize frames to H W (default: keep the recorded size)")
    p.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) - 1), help="parallel processes")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    a = p.parse_args(argv)
    datasets = a.datasets
    if datasets and "paper" in datasets:
        datasets = sorted(set(datasets) - {"paper"} | set(PAPER_SUBSET) | {"bridge_dataset"})
    cameras: list[str] | str | None = a.cameras or None
    if cameras == ["all"]:
        cameras = "all"
    try:
        manifest = build_oxe(a.source, a.out, datasets=datasets, splits=a.splits, cameras=cameras,
                             num_frames=a.num_frames or None, min_steps=a.min_steps,
                             image_size=tuple(a.image_size) if a.image_size else None, workers=a.workers,
                             progress=not a.quiet)
    except OXEError as err:
        print(f"oxe: error: {err}", file=sys.stderr)
        return 2
    return 0 if manifest["totals"]["complete_shards"] == manifest["totals"]["shards"] else 1


if __name__ == "__main__":
    sys.exit(main())
