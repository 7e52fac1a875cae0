"""MetricsLogger: JSONL lines, resume truncation, one writer per multi-process run."""

import json

import jax
import pytest

from rewind_jax import logging as rlog


def _lines(path):
    with open(path) as f:
        return [json.loads(l) for l in f]


def test_log_and_resume_drops_later_and_cut_lines(tmp_path):
    lg = rlog.MetricsLogger(str(tmp_path))
    for s in (1, 2, 3, 4):
        lg.log(s, {"loss": 1.0 / s}, phase="reward")
    assert [r["step"] for r in _lines(lg.path)] == [1, 2, 3, 4]
    assert _lines(lg.path)[1] == {"step": 2, "phase": "reward", "loss": 0.5}
    with open(lg.path, "a") as f:
        f.write('{"step": 5, "lo')  # a line cut by a kill
    lg2 = rlog.MetricsLogger(str(tmp_path), resume_step=2)
    assert [r["step"] for r in _lines(lg2.path)] == [1, 2]
    lg2.log(3, {"loss": 0.1})
    assert [r["step"] for r in rlog.read_metrics(str(tmp_path))] == [1, 2, 3]
    rlog.MetricsLogger(str(tmp_path))  # a fresh (non-resumed) run starts the file again
    assert rlog.read_metrics(str(tmp_path)) == []
    with pytest.raises(ValueError, match="log backend must be"):
        rlog.MetricsLogger(str(tmp_path), backend="mlflow")


def test_only_process_zero_writes(tmp_path, monkeypatch):
    rlog.MetricsLogger(str(tmp_path)).log(1, {"loss": 1.0})
    monkeypatch.setattr(jax, "process_index", lambda: 1)
    other = rlog.MetricsLogger(str(tmp_path))  # neither truncates nor appends
    assert not other.primary
    other.log(2, {"loss": 0.5})
    rlog.MetricsLogger(str(tmp_path / "never"), resume_step=3).log(1, {"x": 1.0})
    assert rlog.read_metrics(str(tmp_path)) == [{"step": 1, "loss": 1.0}]
    assert not (tmp_path / "never").exists()
    monkeypatch.setattr(jax, "process_index", lambda: 0)
    assert rlog.MetricsLogger(str(tmp_path), resume_step=1).primary
