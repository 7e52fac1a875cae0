"""Phase 2 of an annotation: the new LeRobot dataset, assembled from the input and the per-episode results
(``DatasetWriter``, mixed into rewind_jax.annotate.annotator.Annotator): every file copied except those
rewritten, the data files with the two float32 columns, their statistics (v2.1: meta/episodes_stats.jsonl;
v3.0: the stats columns of meta/episodes/*.parquet) and meta/info.json last."""

from __future__ import annotations

import json
import os
import shutil
from typing import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from rewind_jax.annotate.files import (PROGRESS_KEY, QUANTILES, REWARD_KEY, SCALAR_FEATURE, WORK_DIR, AnnotateError,
                                       _glob, _read_json, _write_json)
from rewind_jax.data import lerobot as lr
from rewind_jax.files import write_atomic


QUANTILE_BINS = 5000  # LeRobot's RunningQuantileStats default


def histogram_quantile(x: np.ndarray, q: float, bins: int = QUANTILE_BINS) -> float:
    """LeRobot's quantile estimate (lerobot.datasets.compute_stats, v3.0 statistics): ``bins`` equal bins from
    min - 1e-10 to max + 1e-10, the first bin whose cumulative count reaches q * n, and a linear
    interpolation inside it (the lower edge below the first bin, the upper edge past the last). For a
    few frames it differs much from ``np.quantile`` (7 values, six 0 and one 5: q90 is 4.9993, not 2.0)."""
    lo, hi = x.min(), x.max()
    edges = np.linspace(lo - 1e-10, hi + 1e-10, bins + 1)
    cum = np.cumsum(np.histogram(x, bins=edges)[0])
    target = q * len(x)
    i = int(np.searchsorted(cum, target))
    if i == 0:
        return float(edges[0])
    if i >= len(cum):
        return float(edges[-1])
    before = cum[i - 1]
    inside = cum[i] - before
    if inside == 0:
        return float(edges[i])
    return float(edges[i] + (target - before) / inside * (edges[i + 1] - edges[i]))


def feature_stats(x: np.ndarray, quantiles: bool) -> dict[str, list]:
    """One episode's statistics of a float32 scalar feature (lists of shape (1,)), computed as LeRobot
    computes them when it records the episode, so an annotated dataset holds what LeRobot would have
    written: with quantiles (the v3.0 writers, ``RunningQuantileStats``) the moments in float32 with the std
    from E[x^2] - E[x]^2 and the quantiles from ``histogram_quantile``; without (v2.1's writers) numpy's
    min / max / mean / std of the float32 values. Under 2 frames the quantiles are the mean, as LeRobot's."""
    x = np.asarray(x, np.float32).reshape(-1)
    mean = np.mean(x)
    out = {"min": [float(x.min())], "max": [float(x.max())], "mean": [float(mean)]}
    if quantiles and len(x) >= 2:
        out["std"] = [float(np.sqrt(np.maximum(np.float32(0), np.mean(x * x) - mean * mean)))]
    else:
        out["std"] = [float(np.std(x))]
    out["count"] = [int(len(x))]
    if quantiles:
        for q in QUANTILES:
            key = f"q{int(round(q * 100)):02d}"
            out[key] = [histogram_quantile(x, q)] if len(x) >= 2 else list(out["mean"])
    return out


def aggregate_stats(episodes: Sequence[dict[str, list]]) -> dict[str, list]:
    """The dataset's statistics of a feature from its episodes', as LeRobot aggregates them (meta/stats.json):
    min of the minima, max of the maxima, the count-weighted mean, the pooled std (each episode's variance
    plus its mean's squared distance to the total mean, count-weighted) and count-weighted means of the
    episodes' quantiles (not the quantiles of all frames)."""
    n = np.array([e["count"][0] for e in episodes], np.float64)
    means = np.array([e["mean"][0] for e in episodes], np.float64)
    var = np.array([e["std"][0] for e in episodes], np.float64) ** 2
    total = n.sum()
    mean = float((means * n).sum() / total)
    out = {"min": [min(e["min"][0] for e in episodes)], "max": [max(e["max"][0] for e in episodes)],
           "mean": [mean], "std": [float(np.sqrt(((var + (means - mean) ** 2) * n).sum() / total))],
           "count": [int(total)]}
    for key in [k for k in episodes[0] if k[0] == "q" and k[1:].isdigit()]:
        out[key] = [float((np.array([e[key][0] for e in episodes], np.float64) * n).sum() / total)]
    return out


class DatasetWriter:
    """Phase 2 of an Annotator (it provides ``ds``, ``root``, ``out``, ``version``, ``work`` and
    ``load_episode``)."""

    # -- phase 2: the new dataset ---------------------------------------------------------------------
    def assemble(self) -> None:
        labels = {}
        for i, ep in self.ds.episodes.items():
            prog, rew, success = self.load_episode(i, ep.length)
            labels[i] = (prog, rew, success)
        rewritten = {os.path.join("meta", "info.json"), os.path.join("meta", "stats.json"),
                     os.path.join("meta", "episodes_stats.jsonl")}
        data_files = sorted({os.path.relpath(ep.data_file, self.root) for ep in self.ds.episodes.values()})
        rewritten |= set(data_files)
        if self.version.startswith("v3"):
            ep_files = sorted(os.path.relpath(p, self.root) for p in
                              _glob(os.path.join(self.root, "meta", "episodes"), ".parquet"))
            rewritten |= set(ep_files)
        self._copy_tree(rewritten)
        for rel in data_files:
            self._write_data_file(rel, labels)
        quantiles = self._input_has_quantiles()
        per_ep = {i: {PROGRESS_KEY: feature_stats(p, quantiles), REWARD_KEY: feature_stats(r, quantiles)}
                  for i, (p, r, _) in labels.items()}
        total = {k: aggregate_stats([per_ep[i][k] for i in sorted(per_ep)]) for k in (PROGRESS_KEY, REWARD_KEY)}
        if self.version.startswith("v3"):
            for rel in ep_files:
                self._write_episode_meta(rel, per_ep)
            self._write_stats(total, required=True)
        else:
            self._write_episodes_stats(per_ep)
            self._write_stats(total, required=False)
        info = dict(_read_json(os.path.join(self.root, "meta", "info.json")))
        # a feature the input already declares keeps its place (its column keeps its place in the parquet)
        info["features"] = {**info["features"], REWARD_KEY: dict(SCALAR_FEATURE), PROGRESS_KEY: dict(SCALAR_FEATURE)}
        _write_json(os.path.join(self.out, "meta", "info.json"), info)
        shutil.rmtree(self.work, ignore_errors=True)

    def _copy_tree(self, skip: set[str]) -> None:
        for dirpath, dirnames, filenames in os.walk(self.root):
            rel_dir = os.path.relpath(dirpath, self.root)
            dirnames[:] = [d for d in dirnames if not (rel_dir == "." and d in (WORK_DIR, ".cache", ".git"))]
            for name in filenames:
                rel = os.path.normpath(os.path.join(rel_dir, name))
                if rel in skip:
                    continue
                src, dst = os.path.join(self.root, rel), os.path.join(self.out, rel)
                if os.path.exists(dst) and os.path.getsize(dst) == os.path.getsize(src) \
                        and os.path.getmtime(dst) == os.path.getmtime(src):
                    continue  # copied by an earlier, interrupted assembly
                write_atomic(dst, lambda tmp, s=src: shutil.copy2(s, tmp))

    def _write_data_file(self, rel: str, labels: dict) -> None:
        src = os.path.join(self.root, rel)
        t = lr._read_parquet(src)
        for c in ("episode_index", "frame_index"):
            if c not in t.column_names:
                raise AnnotateError(f"{src}: missing column {c!r}")
        ep = t.column("episode_index").to_numpy(zero_copy_only=False).astype(np.int64)
        fr = t.column("frame_index").to_numpy(zero_copy_only=False).astype(np.int64)
        prog = np.zeros(len(t), np.float32)
        rew = np.zeros(len(t), np.float32)
        for i in np.unique(ep):
            if int(i) not in labels:
                raise AnnotateError(f"{src}: rows of episode {int(i)}, which meta/ does not list")
            rows = np.flatnonzero(ep == i)
            p, r, _ = labels[int(i)]
            if fr[rows].max() >= len(p) or fr[rows].min() < 0:
                raise AnnotateError(f"{src}: episode {int(i)} has frame_index {fr[rows].max()} >= its length {len(p)}")
            prog[rows], rew[rows] = p[fr[rows]], r[fr[rows]]
        for name, col in ((REWARD_KEY, rew), (PROGRESS_KEY, prog)):
            if name in t.column_names:
                t = t.set_column(t.column_names.index(name), name, pa.array(col, pa.float32()))
            else:
                t = t.append_column(name, pa.array(col, pa.float32()))
        t = t.replace_schema_metadata(_hf_metadata(t.schema.metadata, (REWARD_KEY, PROGRESS_KEY)))
        dst = os.path.join(self.out, rel)
        if self.version.startswith("v3"):
            write_atomic(dst, lambda tmp: _write_row_group_per_episode(t, tmp))
        else:
            write_atomic(dst, lambda tmp: pq.write_table(t, tmp))

    def _input_has_quantiles(self) -> bool:
        stats = _read_json(os.path.join(self.root, "meta", "stats.json"), missing_ok=True) or {}
        return any(isinstance(v, dict) and "q01" in v for v in stats.values())

    def _write_episodes_stats(self, per_ep: dict) -> None:
        path = os.path.join(self.root, "meta", "episodes_stats.jsonl")
        rows = lr._jsonl(path) if os.path.exists(path) else []
        by = {int(r["episode_index"]): r for r in rows}
        out = []
        for i in sorted(per_ep):
            r = by.get(i, {"episode_index": i, "stats": {}})
            r = {**r, "stats": {**{k: v for k, v in (r.get("stats") or {}).items()
                                  if k not in per_ep[i]}, **per_ep[i]}}
            out.append(r)
        text = "".join(json.dumps(r, ensure_ascii=False) + "\n" for r in out)

        def w(tmp):
            with open(tmp, "w") as f:
                f.write(text)

        write_atomic(os.path.join(self.out, "meta", "episodes_stats.jsonl"), w)

    def _write_stats(self, total: dict, required: bool) -> None:
        src = os.path.join(self.root, "meta", "stats.json")
        stats = _read_json(src, missing_ok=True)
        if stats is None and not required:
            return
        stats = {k: v for k, v in (stats or {}).items() if k not in total}
        stats.update(total)
        _write_json(os.path.join(self.out, "meta", "stats.json"), stats)

    def _write_episode_meta(self, rel: str, per_ep: dict) -> None:
        src = os.path.join(self.root, rel)
        t = lr._read_parquet(src)
        if "episode_index" not in t.column_names:
            raise AnnotateError(f"{src}: missing column 'episode_index'")
        eps = [int(i) for i in t.column("episode_index").to_pylist()]
        drop = [c for c in t.column_names if any(c.startswith(f"stats/{k}/") for k in (REWARD_KEY, PROGRESS_KEY))]
        # where LeRobot keeps stats columns: in place of the old ones, else after the other features' stats
        # and before meta/episodes/chunk_index, file_index
        names = t.column_names
        at = names.index(drop[0]) if drop else next(
            (j for j, c in enumerate(names) if c.startswith("meta/episodes/")), len(names))
        t = t.drop_columns(drop)
        for feat in (REWARD_KEY, PROGRESS_KEY):
            for stat in per_ep[eps[0]][feat]:
                vals = [per_ep[i][feat][stat] for i in eps]
                typ = pa.list_(pa.int64()) if stat == "count" else pa.list_(pa.float64())
                t = t.add_column(at, f"stats/{feat}/{stat}", pa.array(vals, typ))
                at += 1
        t = t.replace_schema_metadata(_hf_metadata(t.schema.metadata, (), drop=drop,
                                                   sequences=[c for c in t.column_names if c.startswith("stats/")
                                                              and c.split("/")[1] in (REWARD_KEY, PROGRESS_KEY)]))
        write_atomic(os.path.join(self.out, rel), lambda tmp: pq.write_table(t, tmp))


def _hf_metadata(meta: dict | None, scalars: Sequence[str], drop: Sequence[str] = (),
                 sequences: Sequence[str] = ()) -> dict | None:
    """Keep the Hugging Face ``datasets`` schema record (b'huggingface') in step with the columns."""
    if not meta:
        return meta
    meta = dict(meta)
    raw = meta.get(b"huggingface")
    if raw is None:
        return meta
    try:
        hf = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return meta
    feats = (hf.get("info") or {}).get("features")
    if isinstance(feats, dict):
        for k in drop:
            feats.pop(k, None)
        for k in scalars:
            feats[k] = {"dtype": "float32", "_type": "Value"}
        for k in sequences:
            feats[k] = {"feature": {"dtype": "int64" if k.endswith("/count") else "float64", "_type": "Value"},
                        "_type": "List"}
        meta[b"huggingface"] = json.dumps(hf).encode()
    return meta


def _write_row_group_per_episode(t: pa.Table, path: str) -> None:
    """As LeRobot's v3.0 writer: one parquet row group per episode, in order."""
    ep = t.column("episode_index").to_numpy(zero_copy_only=False)
    starts = np.concatenate([[0], np.flatnonzero(np.diff(ep)) + 1]) if len(ep) else np.zeros(0, int)
    with pq.ParquetWriter(path, t.schema, compression="snappy") as w:
        for s, e in zip(starts, list(starts[1:]) + [len(ep)]):
            w.write_table(t.slice(int(s), int(e - s)))
